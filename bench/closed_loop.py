"""Closed-loop report: SUMO episodes driven through the planning service (``clients.sumo_loop``).

    .venv/bin/python bench/closed_loop.py                  # 30 episodes x 3 drivers (~15-25 min)
    .venv/bin/python bench/closed_loop.py --episodes 3     # a smoke run

On the same episodes (network seeds of the test split, ``s % 10 == 9``, never trained on):

(a) ``learned``: a service with the learned default model (``models/default``);
(b) ``hand-set``: a second service with ``RISKMAP_MODEL=handset`` (the
    hand-set cost with the constant-velocity predictor);
(c) ``sumo``: SUMO's own driver on the same ego (the reference for progress).

SUMO's driver runs first over ``--episodes + --spare`` candidate seeds; the first ``--episodes``
that set up (a network, traffic and an ego approaching a light) are the episodes of all three.
The script starts both services itself (``python -m service`` on free loopback ports, default
settings otherwise: 1 worker, 1 thread, the 100 ms budget) and stops them at the end. It prints
the table, writes every episode and the summaries to ``bench/results/closed_loop.json`` and the
table with the command, the machine and the date into ``docs/closed_loop.md`` (between the
``<!-- results:begin -->`` / ``<!-- results:end -->`` markers). Goals are reported as MET/MISSED;
the script never fails on them.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import sys
import tempfile
import time
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from clients import sumo_loop as sl  # noqa: E402
from clients.local_service import LocalService  # noqa: E402

GOALS = {
    "red_light_violations": 0,  # none
    "collision_episodes_pct": 5.0,  # at most
    "progress_vs_sumo_pct": 80.0,  # at least
}
BEGIN, END = "<!-- results:begin -->", "<!-- results:end -->"


# ---------------------------------------------------------------------------------------------
# Services
# ---------------------------------------------------------------------------------------------
READY_TIMEOUT_S = 180.0  # s to wait for /readyz of each service (clients.local_service)
STOP_TIMEOUT_S = 15.0  # s from terminate to kill


# ---------------------------------------------------------------------------------------------
# Report
# ---------------------------------------------------------------------------------------------
def goals(summary: dict[str, Any], ratio: dict[str, Any] | None) -> dict[str, dict[str, Any]]:
    """MET / MISSED for each goal of issue #8."""
    red = summary.get("red_light_violations")
    coll = summary.get("collision_episodes_pct")
    prog = (ratio or {}).get("progress_vs_reference_pct")
    return {
        "no red-light violations": {
            "value": red,
            "met": red is not None and red <= GOALS["red_light_violations"],
        },
        "collisions in <= 5 % of episodes": {
            "value": coll,
            "met": coll is not None and coll <= GOALS["collision_episodes_pct"],
        },
        "progress >= 80 % of SUMO's driver": {
            "value": prog,
            "met": prog is not None and prog >= GOALS["progress_vs_sumo_pct"],
        },
    }


def render_table(rows: list[tuple[str, dict[str, Any], dict[str, Any] | None]]) -> str:
    return "\n".join([sl.TABLE_HEADER, *(sl.table_row(n, s, r) for n, s, r in rows)])


def render_doc_section(doc: dict[str, Any], table: str) -> str:
    m, cfg = doc["machine"], doc["config"]
    lines = [
        BEGIN,
        "",
        f"Run on {doc['created']} with `{doc['command']}` ({doc['wall_s'] / 60:.0f} min).",
        "",
        f"Machine: {m['cpus']} cores ({m['processor']}), no GPU, {m['platform']}, Python "
        f"{m['python']}; load average {m.get('load_average', '?')} at the end (1, 5, 15 min: "
        "above 1 means other jobs shared the machine and inflated the latencies).",
        "",
        f"Episodes: {cfg['episodes']} network seeds of the test split "
        f"({', '.join(str(s) for s in doc['seeds'])}), {cfg['duration']:.0f} s controlled each "
        f"after {cfg['warmup']:.0f} s of SUMO warm-up, {cfg['samples']} samples per plan.",
        "",
    ]
    for name in ("learned", "hand-set"):
        info = doc["drivers"][name].get("model") or {}
        train = (info.get("manifest") or {}).get("training") or {}
        step = f", training step {train['step']}" if "step" in train else ""
        lines.append(f"- `{name}`: model `{info.get('name', '?')}` ({info.get('kind', '?')}{step})")
    lines += ["", "```", table, "```", "", "Goals (issue #8):", ""]
    for name in ("learned", "hand-set"):
        g = doc["drivers"][name]["goals"]
        parts = []
        for goal, v in g.items():
            val = v["value"]
            shown = "-" if val is None else (f"{val:.1f}" if isinstance(val, float) else val)
            parts.append(f"{goal}: {shown} **{'MET' if v['met'] else 'MISSED'}**")
        lines.append(f"- `{name}`: " + "; ".join(parts))
    lines += ["", END]
    return "\n".join(lines)


def write_doc(path: Path, section: str) -> None:
    """Replace the results section of ``path`` (append it where the markers are missing)."""
    text = path.read_text() if path.exists() else "# Closed-loop driving in SUMO\n"
    if BEGIN in text and END in text:
        head, rest = text.split(BEGIN, 1)
        tail = rest.split(END, 1)[1]
        text = head + section + tail
    else:
        text = text.rstrip("\n") + "\n\n## Results\n\n" + section + "\n"
    path.write_text(text)


# ---------------------------------------------------------------------------------------------
# Main
# ---------------------------------------------------------------------------------------------
def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--episodes", type=int, default=30, help="episodes per driver (30)")
    ap.add_argument("--spare", type=int, default=10, help="extra candidate seeds (10)")
    ap.add_argument("--seed", type=int, default=0, help="first network seed considered (0)")
    ap.add_argument("--duration", type=float, default=20.0, help="controlled seconds (20)")
    ap.add_argument("--samples", type=int, default=100, help="options.num_samples (100)")
    ap.add_argument("--warmup", type=float, default=60.0, help="SUMO warm-up seconds (60)")
    ap.add_argument("--processes", type=int, default=1, help="episodes at once (1)")
    ap.add_argument("--model-dir", default=None, help="the learned model (models/default)")
    ap.add_argument("--out", type=Path, default=ROOT / "bench" / "results" / "closed_loop.json")
    ap.add_argument("--doc", type=Path, default=ROOT / "docs" / "closed_loop.md")
    ap.add_argument("--no-doc", action="store_true", help="do not touch docs/closed_loop.md")
    args = ap.parse_args(argv)
    t0 = time.perf_counter()

    def ns(driver: str, url: str = sl.DEFAULT_URL, seeds: list[int] | None = None) -> Any:
        return argparse.Namespace(
            seeds=seeds,
            seed=args.seed,
            episodes=args.episodes + args.spare,
            driver=driver,
            duration=args.duration,
            url=url,
            encoding="msgpack",
            timeout=30.0,
            retries=2,
            api_key=None,
            samples=args.samples,
            warmup=args.warmup,
            radius=60.0,
            workdir=None,
        )

    def show(r: dict[str, Any]) -> None:
        print(sl.episode_line(r), flush=True)

    # (c) SUMO's driver first: it picks the episodes
    print(f"== sumo: {args.episodes + args.spare} candidate seeds", flush=True)
    candidates = sl.run_episodes(sl.configs_from_args(ns("sumo")), args.processes, show)
    ok = [r for r in candidates if "error" not in r][: args.episodes]
    seeds = [r["seed"] for r in ok]
    if len(seeds) < args.episodes:
        print(f"only {len(seeds)} of {args.episodes} episodes could start", file=sys.stderr)
    drivers: dict[str, dict[str, Any]] = {
        "sumo": {"episodes": ok, "summary": sl.summarize(ok), "model": None}
    }

    with tempfile.TemporaryDirectory(prefix="closed-loop-") as tmp:
        empty = Path(tmp) / "no-model"
        empty.mkdir()
        learned_env = {"RISKMAP_MODEL_DIR": args.model_dir} if args.model_dir else {}
        services: dict[str, LocalService] = {}
        try:
            # python -m service on free loopback ports, default settings otherwise
            services["learned"] = LocalService.start(learned_env, log=Path(tmp) / "learned.log")
            services["hand-set"] = LocalService.start(
                {"RISKMAP_MODEL": "handset", "RISKMAP_MODEL_DIR": str(empty)},
                log=Path(tmp) / "hand.log",
            )
            for svc in services.values():
                svc.wait_ready(READY_TIMEOUT_S, interval=0.3, request_timeout=2.0)
            for name, svc in services.items():
                url = svc.url
                model = sl.check_service(url)
                print(
                    f"== {name}: {url}, model {model.get('name')} ({model.get('kind')})", flush=True
                )
                res = sl.run_episodes(
                    sl.configs_from_args(ns("service", url, seeds)), args.processes, show
                )
                drivers[name] = {"episodes": res, "summary": sl.summarize(res), "model": model}
        finally:
            for svc in services.values():
                svc.stop(STOP_TIMEOUT_S)

    ref = drivers["sumo"]["episodes"]
    rows: list[tuple[str, dict[str, Any], dict[str, Any] | None]] = []
    for name in ("learned", "hand-set"):
        d = drivers[name]
        d["progress_vs_sumo"] = sl.progress_ratio(d["episodes"], ref)
        d["goals"] = goals(d["summary"], d["progress_vs_sumo"])
        rows.append((f"service, {name}", d["summary"], d["progress_vs_sumo"]))
    rows.append(("sumo driver (reference)", drivers["sumo"]["summary"], None))
    table = render_table(rows)

    machine = sl.machine()
    with contextlib.suppress(OSError):
        machine["load_average"] = " ".join(f"{x:.1f}" for x in os.getloadavg())
    doc = {
        "command": "python bench/closed_loop.py "
        + " ".join(argv if argv is not None else sys.argv[1:]),
        "created": datetime.now(UTC).strftime("%Y-%m-%d %H:%M UTC"),
        "wall_s": time.perf_counter() - t0,
        "machine": machine,
        "config": vars(args) | {"out": str(args.out), "doc": str(args.doc)},
        "seeds": seeds,
        "candidates": [{"seed": r["seed"], "error": r.get("error")} for r in candidates],
        "goals": GOALS,
        "drivers": drivers,
    }
    print(table)
    for name in ("learned", "hand-set"):
        verdict = ", ".join(
            f"{g}: {'MET' if v['met'] else 'MISSED'}" for g, v in drivers[name]["goals"].items()
        )
        print(f"{name}: {verdict}")
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(doc, indent=1, default=str) + "\n")
    print(f"wrote {args.out}")
    if not args.no_doc:
        write_doc(args.doc, render_doc_section(doc, table))
        print(f"wrote {args.doc}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
