"""Closed-loop matrix: scenario kinds x state estimation x drivers, with the acceptance goals.

    .venv/bin/python bench/closed_loop.py                  # 30 episodes per kind (~2 h here)
    .venv/bin/python bench/closed_loop.py --quick          # 3 per kind, a smoke run (~12 min)
    .venv/bin/python bench/closed_loop.py --kinds turns,city --episodes 10

For every scenario kind (``clients.closed_loop``: ``generated``, ``random``, ``grid``,
``turns``, ``city``) the same episodes are driven by

(a) ``learned``: a service with the learned default model (``models/default``);
(b) ``hand-set``: a second service with ``RISKMAP_MODEL=handset`` (the
    hand-set cost with the constant-velocity predictor);
(c) ``sumo``: SUMO's own driver on the same ego and route (the reference for progress),

(a) and (b) each twice: told the exact executed state (``exact``) and told what a lagging
estimator gives (``lag``: speed from differenced positions, 0.1 m position noise, 0.2 m/s speed
noise; ``clients.closed_loop.estimation.LAG``). SUMO's driver runs first over ``--episodes +
--spare`` candidate seeds per kind; the first ``--episodes`` that set up are that kind's
episodes for everyone. Service episodes run ``--processes`` at once (2: each waits on its
service most of the time). The script starts both services itself (``python -m service`` on
free loopback ports: 1 worker, 1 thread, the 100 ms budget) and stops them at the end.

Per kind it prints a table and the acceptance goals of issue #18 for each model and estimation
(:data:`GOALS`: no red-light violation, collision episodes <= 3 %, progress >= 90 % of SUMO's
driver, no episode stuck > 10 s at standstill with a free path) marked MET / MISSED, writes
every episode and summary to ``bench/results/closed_loop.json``, draws every failure into
``bench/results/closed_loop_failures/<kind>/<model>-<estimation>/`` and writes the tables with
the command, the machine and the date into ``docs/closed_loop.md`` (between the
``<!-- results:begin -->`` / ``<!-- results:end -->`` markers). It never fails on a goal.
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
from clients.closed_loop.estimation import LAG  # noqa: E402
from clients.local_service import LocalService  # noqa: E402
from riskmap.sim.kinds import KINDS  # noqa: E402

GOALS = {
    "red_light_violations": 0,  # at most, in all
    "collision_episodes_pct": 3.0,  # at most
    "progress_vs_sumo_pct": 90.0,  # at least
    "stuck_episodes": 0,  # at most
}
MODELS = ("learned", "hand-set")
ESTIMATIONS = ("exact", "lag")
QUICK_EPISODES = 3
BEGIN, END = "<!-- results:begin -->", "<!-- results:end -->"
READY_TIMEOUT_S = 180.0  # s to wait for /readyz of each service (clients.local_service)
STOP_TIMEOUT_S = 15.0  # s from terminate to kill


# ---------------------------------------------------------------------------------------------
# Report
# ---------------------------------------------------------------------------------------------
def goals(summary: dict[str, Any], ratio: dict[str, Any] | None) -> dict[str, dict[str, Any]]:
    """MET / MISSED for each acceptance goal of issue #18."""
    red = summary.get("red_light_violations")
    coll = summary.get("collision_episodes_pct")
    prog = (ratio or {}).get("progress_vs_reference_pct")
    stuck = summary.get("stuck_episodes")
    return {
        "no red-light violation": {
            "value": red,
            "met": red is not None and red <= GOALS["red_light_violations"],
        },
        "collision episodes <= 3 %": {
            "value": coll,
            "met": coll is not None and coll <= GOALS["collision_episodes_pct"],
        },
        "progress >= 90 % of SUMO's driver": {
            "value": prog,
            "met": prog is not None and prog >= GOALS["progress_vs_sumo_pct"],
        },
        "no episode stuck > 10 s with a free path": {
            "value": stuck,
            "met": stuck is not None and stuck <= GOALS["stuck_episodes"],
        },
    }


def goal_line(name: str, g: dict[str, dict[str, Any]]) -> str:
    parts = []
    for goal, v in g.items():
        val = v["value"]
        shown = "-" if val is None else (f"{val:.1f}" if isinstance(val, float) else val)
        parts.append(f"{goal}: {shown} **{'MET' if v['met'] else 'MISSED'}**")
    return f"- `{name}`: " + "; ".join(parts)


def kind_table(block: dict[str, Any]) -> str:
    """The table of one kind: each model and estimation, then SUMO's driver."""
    rows = [sl.TABLE_HEADER]
    for key, run in block["runs"].items():
        rows.append(sl.table_row(key, run["summary"], run["progress_vs_sumo"]))
    rows.append(sl.table_row("sumo driver (reference)", block["sumo"]["summary"], None))
    return "\n".join(rows)


def route_mix(summary: dict[str, Any]) -> str:
    turns = ", ".join(f"{k} {v}" for k, v in (summary.get("first_turns") or {}).items())
    sig = ", ".join(f"{k}: {v}" for k, v in (summary.get("signals") or {}).items())
    return (
        f"routes {summary.get('route_m_mean', 0.0):.0f} m on average, first turn: {turns}; "
        f"signalised crossings per route: {sig}; "
        f"{summary.get('route_tier0_pct', 0.0):.0f} % exactly as targeted"
    )


def acceptance_table(doc: dict[str, Any]) -> str:
    """The learned default model's goals per kind and estimation (the acceptance of #18)."""
    names = list(goals({}, None))
    short = ["red", "coll.", "progress", "stuck"]
    head = f"{'kind':<10} {'estimation':<10} " + " ".join(f"{s:>8}" for s in short)
    lines = [head]
    for kind, block in doc["kinds"].items():
        for est in ESTIMATIONS:
            run = block["runs"].get(f"learned, {est}")
            if run is None:
                continue
            cells = ["MET" if run["goals"][n]["met"] else "MISSED" for n in names]
            lines.append(f"{kind:<10} {est:<10} " + " ".join(f"{c:>8}" for c in cells))
    return "\n".join(lines)


def render_doc_section(doc: dict[str, Any]) -> str:
    m, cfg = doc["machine"], doc["config"]
    lines = [
        BEGIN,
        "",
        f"Run on {doc['created']} with `{doc['command']}` ({doc['wall_s'] / 60:.0f} min).",
        "",
        f"Machine: {m['cpu_count']} cores ({m['processor']}), no GPU, {m['platform']}, Python "
        f"{m['python']}; load average {m.get('load_average', '?')} at the end (1, 5, 15 min: "
        "above 2 means other jobs shared the machine and inflated the latencies).",
        "",
        f"Episodes: {cfg['episodes']} per kind, {cfg['duration']:.0f} s controlled each after "
        f"{cfg['warmup']:.0f} s of SUMO warm-up, {cfg['samples']} samples per plan; `lag` = "
        f"speed from positions, {LAG.position_noise_m} m position noise, "
        f"{LAG.speed_noise_mps} m/s speed noise.",
        "",
    ]
    for name in doc["models"]:
        info = doc["models"].get(name) or {}
        train = (info.get("manifest") or {}).get("training") or {}
        step = f", training step {train['step']}" if "step" in train else ""
        lines.append(f"- `{name}`: model `{info.get('name', '?')}` ({info.get('kind', '?')}{step})")
    lines += [
        "",
        "Acceptance (issue #18) for the learned default model:",
        "",
        "```",
        acceptance_table(doc),
        "```",
    ]
    for kind, block in doc["kinds"].items():
        seeds = ", ".join(str(s) for s in block["seeds"])
        lines += [
            "",
            f"### {kind}",
            "",
            f"Seeds {seeds}; {route_mix(block['sumo']['summary'])}.",
            "",
            "```",
            kind_table(block),
            "```",
            "",
        ]
        lines += [goal_line(key, run["goals"]) for key, run in block["runs"].items()]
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
def _kinds(text: str) -> list[str]:
    kinds = [k.strip() for k in text.split(",") if k.strip()]
    bad = [k for k in kinds if k not in KINDS]
    if bad or not kinds:
        raise argparse.ArgumentTypeError(f"--kinds takes some of {', '.join(KINDS)}: {text!r}")
    return kinds


def _models(text: str) -> list[str]:
    names = [k.strip() for k in text.split(",") if k.strip()]
    bad = [k for k in names if k not in MODELS]
    if bad or not names:
        raise argparse.ArgumentTypeError(f"--models takes some of {', '.join(MODELS)}: {text!r}")
    return [m for m in MODELS if m in names]


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--kinds", type=_kinds, default=list(KINDS), help="comma-separated (all)")
    ap.add_argument(
        "--models",
        type=_models,
        default=list(MODELS),
        help="comma-separated models to run beside SUMO's driver (learned,hand-set)",
    )
    ap.add_argument("--episodes", type=int, default=30, help="episodes per kind (30)")
    ap.add_argument("--quick", action="store_true", help=f"{QUICK_EPISODES} episodes per kind")
    ap.add_argument("--spare", type=int, default=3, help="extra candidate seeds per kind (3)")
    ap.add_argument("--seed", type=int, default=0, help="first seed of each kind (0)")
    ap.add_argument("--duration", type=float, default=40.0, help="controlled seconds (40)")
    ap.add_argument("--samples", type=int, default=100, help="options.num_samples (100)")
    ap.add_argument("--warmup", type=float, default=60.0, help="SUMO warm-up seconds (60)")
    ap.add_argument("--processes", type=int, default=2, help="episodes at once (2)")
    ap.add_argument("--model-dir", default=None, help="the learned model (models/default)")
    ap.add_argument("--out", type=Path, default=ROOT / "bench" / "results" / "closed_loop.json")
    ap.add_argument(
        "--failures",
        type=Path,
        default=ROOT / "bench" / "results" / "closed_loop_failures",
        help="where failures are drawn (bench/results/closed_loop_failures)",
    )
    ap.add_argument("--doc", type=Path, default=ROOT / "docs" / "closed_loop.md")
    ap.add_argument("--no-doc", action="store_true", help="do not touch docs/closed_loop.md")
    return ap


def _ns(args: argparse.Namespace, kind: str, driver: str, **kw: Any) -> argparse.Namespace:
    """The ``riskmap-client sumo`` arguments of one run of the matrix."""
    base = {
        "seeds": None,
        "seed": args.seed,
        "episodes": args.episodes + args.spare,
        "driver": driver,
        "kind": kind,
        "duration": args.duration,
        "url": sl.DEFAULT_URL,
        "encoding": "msgpack",
        "timeout": 30.0,
        "retries": 2,
        "api_key": None,
        "samples": args.samples,
        "warmup": args.warmup,
        "radius": 60.0,
        "workdir": args.workdir,
        "lag": False,
        "draw_failures": None,
    }
    base.update(kw)
    return argparse.Namespace(**base)


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    if args.quick:
        args.episodes, args.spare = QUICK_EPISODES, min(args.spare, 2)
    t0 = time.perf_counter()
    # every world (network and trips) is built once, by SUMO's driver, and reused by the others
    cache = tempfile.TemporaryDirectory(prefix="closed-loop-worlds-")
    args.workdir = cache.name

    def show(r: dict[str, Any]) -> None:
        print(sl.episode_line(r), flush=True)

    kinds: dict[str, dict[str, Any]] = {}
    # (c) SUMO's driver first: it picks each kind's episodes
    for kind in args.kinds:
        print(f"== {kind}: sumo, {args.episodes + args.spare} candidate seeds", flush=True)
        draw = str(args.failures / kind / "sumo")
        cands = sl.run_episodes(
            sl.configs_from_args(_ns(args, kind, "sumo", draw_failures=draw)), args.processes, show
        )
        ok = [r for r in cands if "error" not in r][: args.episodes]
        if len(ok) < args.episodes:
            print(
                f"{kind}: only {len(ok)} of {args.episodes} episodes could start", file=sys.stderr
            )
        kinds[kind] = {
            "seeds": [r["seed"] for r in ok],
            "candidates": [{"seed": r["seed"], "error": r.get("error")} for r in cands],
            "sumo": {"episodes": ok, "summary": sl.summarize(ok)},
            "runs": {},
        }

    models: dict[str, Any] = {}
    with tempfile.TemporaryDirectory(prefix="closed-loop-") as tmp:
        empty = Path(tmp) / "no-model"
        empty.mkdir()
        learned_env = {"RISKMAP_MODEL_DIR": args.model_dir} if args.model_dir else {}
        services: dict[str, LocalService] = {}
        try:
            if "learned" in args.models:
                services["learned"] = LocalService.start(learned_env, log=Path(tmp) / "learned.log")
            if "hand-set" in args.models:
                services["hand-set"] = LocalService.start(
                    {"RISKMAP_MODEL": "handset", "RISKMAP_MODEL_DIR": str(empty)},
                    log=Path(tmp) / "hand.log",
                )
            for svc in services.values():
                svc.wait_ready(READY_TIMEOUT_S, interval=0.3, request_timeout=2.0)
            for name, svc in services.items():
                models[name] = sl.check_service(svc.url)
                print(f"== {name}: {svc.url}, model {models[name].get('name')}", flush=True)
            # every service episode of the matrix in one pool, the two models alternating so
            # that both services stay busy
            jobs: list[tuple[str, str, Any]] = []
            for kind, block in kinds.items():
                for seed in block["seeds"]:
                    for est in ESTIMATIONS:
                        for name in args.models:
                            ns = _ns(
                                args,
                                kind,
                                "service",
                                url=services[name].url,
                                seeds=[seed],
                                lag=est == "lag",
                                draw_failures=str(args.failures / kind / f"{name}-{est}"),
                            )
                            jobs += [(kind, f"{name}, {est}", c) for c in sl.configs_from_args(ns)]
            print(f"== {len(jobs)} service episodes, {args.processes} at once", flush=True)
            results = sl.run_episodes([c for _, _, c in jobs], args.processes, show)
        finally:
            for svc in services.values():
                svc.stop(STOP_TIMEOUT_S)

    cache.cleanup()
    for block in kinds.values():  # rows in a fixed order: learned exact, lag, hand-set ...
        for name in args.models:
            for est in ESTIMATIONS:
                block["runs"][f"{name}, {est}"] = {"episodes": []}
    for (kind, key, _), res in zip(jobs, results, strict=True):
        kinds[kind]["runs"][key]["episodes"].append(res)
    for block in kinds.values():
        ref = block["sumo"]["episodes"]
        for run in block["runs"].values():
            run["summary"] = sl.summarize(run["episodes"])
            run["progress_vs_sumo"] = sl.progress_ratio(run["episodes"], ref)
            run["goals"] = goals(run["summary"], run["progress_vs_sumo"])

    machine = sl.machine()
    with contextlib.suppress(OSError):
        machine["load_average"] = " ".join(f"{x:.1f}" for x in os.getloadavg())
    doc = {
        "command": "python bench/closed_loop.py "
        + " ".join(argv if argv is not None else sys.argv[1:]),
        "created": datetime.now(UTC).strftime("%Y-%m-%d %H:%M UTC"),
        "wall_s": time.perf_counter() - t0,
        "machine": machine,
        "config": {k: (str(v) if isinstance(v, Path) else v) for k, v in vars(args).items()},
        "goals": GOALS,
        "lag": {"position_noise_m": LAG.position_noise_m, "speed_noise_mps": LAG.speed_noise_mps},
        "models": models,
        "kinds": kinds,
    }
    for kind, block in kinds.items():
        print(f"\n{kind}: {route_mix(block['sumo']['summary'])}")
        print(kind_table(block))
        for key, run in block["runs"].items():
            verdict = ", ".join(
                f"{g}: {'MET' if v['met'] else 'MISSED'}" for g, v in run["goals"].items()
            )
            print(f"  {key}: {verdict}")
    print("\nacceptance (learned):\n" + acceptance_table(doc))
    print(f"\n{doc['wall_s'] / 60:.1f} min")
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(doc, indent=1, default=str) + "\n")
    print(f"wrote {args.out}")
    if not args.no_doc:
        write_doc(args.doc, render_doc_section(doc))
        print(f"wrote {args.doc}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
