"""Latency benchmark of the planner, ``riskmap.planner.plan``, before and after side by side.

Times one planning cycle (lattice + measurements + cost + hard constraints + selection) for
num_samples 100 / 400 / 900 x agents 0 / 8 / 32 / 64, every agent with a 6-mode SeqMVN
prediction, in up to three variants timed in the same run, call by call in turn (so that the
machine's load weighs on all alike):

- ``numpy``: ``plan`` with the numpy kernels (``RISKMAP_KERNELS=numpy``: the code before #19);
- ``compiled``: ``plan`` with the compiled kernels (every sample evaluated, as for ``summary``
  and ``full`` answers);
- ``lazy``: ``plan_trajectory``, the exact lazy selection (``return: "trajectory"``), compiled.

The numpy variant is slow: it runs every ``--baseline-every``-th round only. Every variant's
choice is checked against the first's (same selected sample, same trajectory). Request parsing
and context building (``DrivingContext.from_request``) are not part of the planner and are
timed separately, as one extra row (32 agents). Building the prediction is not timed (it stands
in for the network's inference).

Usage::

    python bench/planner.py [--runs 200] [--variants numpy compiled lazy] [--quick]
                            [--out bench/results/planner.json]

Scenes: :mod:`riskmap.urban` (seeded urban approaches to a red light with traffic in every lane,
oncoming and crossing traffic, parked cars and pedestrians, and a six-mode prediction per
agent; the kernel parity tests plan on the same scenes).

Threads: ``OMP_NUM_THREADS``, ``OPENBLAS_NUM_THREADS`` and ``MKL_NUM_THREADS`` are set to 1 in
``os.environ`` below, before numpy is imported (the BLAS / OpenMP pools read them when they
load), so every number is single-threaded; the output records whether threadpoolctl (if
installed) sees one thread per pool. The garbage collector stays enabled (as in the service);
it is run once before each configuration's timed loop. glibc's malloc thresholds are set as the
service sets them (:func:`riskmap.allocator.tune_malloc`; ``RISKMAP_MALLOC_TUNE=0`` keeps the
defaults, under which the agent-free rows, run first, page-fault their arrays in every plan).
"""

from __future__ import annotations

import os

# Pin the BLAS / OpenMP thread pools to one thread. This has to happen before numpy (or anything
# importing it) is imported, which is why the imports below follow it.
THREAD_VARS = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")
for _var in THREAD_VARS:
    os.environ[_var] = "1"

import argparse  # noqa: E402
import gc  # noqa: E402
import json  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from collections.abc import Callable  # noqa: E402
from pathlib import Path  # noqa: E402
from typing import Any  # noqa: E402

import numpy as np  # noqa: E402

from riskmap import _kernels  # noqa: E402
from riskmap.allocator import tune_malloc  # noqa: E402
from riskmap.context import DrivingContext  # noqa: E402
from riskmap.machine import latency_summary as summarize  # noqa: E402
from riskmap.machine import machine_info  # noqa: E402
from riskmap.planner import PlanResult, plan, plan_trajectory  # noqa: E402
from riskmap.urban import MODE_NAMES, MODE_PROBS, Scene, build_scenes  # noqa: E402

# --- benchmark grid and targets ---------------------------------------------------------------
SAMPLES = (100, 400, 900)
AGENTS = (0, 8, 32, 64)
CONTEXT_AGENTS = 32  # agent count of the extra "context" row
DEFAULT_RUNS, QUICK_RUNS, WARMUP = 200, 20, 5
SCENES_PER_CONFIG = 5
DEFAULT_OUT = Path("bench/results/planner.json")
QUICK_OUT = Path("bench/results/planner-quick.json")
TARGETS = (  # (num_samples, agents, variant, statistic, limit ms): issue #19
    (400, 32, "compiled", "p50", 12.0),
    (400, 32, "lazy", "p50", 5.0),
    (900, 32, "compiled", "p50", 25.0),
    (900, 32, "lazy", "p50", 10.0),
)
# variant -> (RISKMAP_KERNELS choice, planner function, selection)
VARIANTS: dict[str, tuple[str, Callable[..., PlanResult], str]] = {
    "numpy": ("numpy", plan, "full"),
    "compiled": ("auto", plan, "full"),
    "lazy": ("auto", plan_trajectory, "lazy"),
    "numpy-lazy": ("numpy", plan_trajectory, "lazy"),
}
DEFAULT_VARIANTS = ("numpy", "compiled", "lazy")
BASELINE_EVERY = 5  # the numpy variant runs every 5th round


# ==============================================================================================
# Timing
# ==============================================================================================
def time_calls(fn: Callable[[int], Any], runs: int, warmup: int) -> tuple[list[float], list[Any]]:
    """Call ``fn(i)`` ``warmup`` times untimed, then ``runs`` times timed (ms) with results."""
    for i in range(warmup):
        fn(i)
    gc.collect()
    times, results = [], []
    for i in range(runs):
        t0 = time.perf_counter()
        r = fn(i)
        times.append((time.perf_counter() - t0) * 1e3)
        results.append(r)
    return times, results


def bench_plan(
    scenes: list[Scene],
    num_samples: int,
    runs: int,
    warmup: int,
    variants: tuple[str, ...],
    baseline_every: int,
) -> list[dict[str, Any]]:
    """One row per variant: ``runs`` rounds cycling through the scenes, each round timing the
    variants one after the other (``numpy`` variants every ``baseline_every``-th round)."""
    times: dict[str, list[float]] = {v: [] for v in variants}
    results: dict[str, list[PlanResult]] = {v: [] for v in variants}
    mismatches = {v: 0 for v in variants}
    for i in range(warmup + runs):
        sc = scenes[i % len(scenes)]
        first: PlanResult | None = None
        for v in variants:
            choice, fn, _ = VARIANTS[v]
            if choice == "numpy" and len(variants) > 1 and i % baseline_every:
                continue
            with _kernels.use(choice):
                if i == warmup:
                    gc.collect()
                t0 = time.perf_counter()
                r = fn(sc.ctx, sc.pred, None, num_samples)
                dt = (time.perf_counter() - t0) * 1e3
            if first is None:
                first = r
            elif r.selected_index != first.selected_index or not np.array_equal(
                r.trajectory, first.trajectory
            ):
                mismatches[v] += 1
            if i >= warmup:
                times[v].append(dt)
                results[v].append(r)
    rows = []
    for v in variants:
        res = results[v]
        counts = sorted({r.lattice.count for r in res})
        stage_p50 = {
            k: float(np.median([r.timing_ms[k] for r in res]))
            for k in ("lattice", "measurements", "cost")
        }
        evaluated = [
            r.timing_ms["evaluated"] / r.lattice.count for r in res if "evaluated" in r.timing_ms
        ]
        rows.append(
            {
                "stage": "plan",
                "variant": v,
                "kernels": _kernels_backend(VARIANTS[v][0]),
                "selection": VARIANTS[v][2],
                "num_samples": num_samples,
                "actual_samples": counts[0] if len(counts) == 1 else counts,
                "agents": scenes[0].ctx.num_agents,
                "modes": scenes[0].pred.num_modes,
                "runs": len(times[v]),
                **summarize(times[v]),
                "stage_p50_ms": stage_p50,
                "evaluated_share_p50": float(np.median(evaluated)) if evaluated else 1.0,
                "fallback_share": float(np.mean([r.status == "fallback" for r in res])),
                "choice_differs_from_first": mismatches[v],
            }
        )
    return rows


def _kernels_backend(choice: str) -> str:
    with _kernels.use(choice) as backend:
        return backend


def bench_context(scenes: list[Scene], runs: int, warmup: int) -> dict[str, Any]:
    """The extra row: request validation + context building (``DrivingContext.from_request``)."""
    times, _ = time_calls(
        lambda i: DrivingContext.from_request(scenes[i % len(scenes)].doc), runs, warmup
    )
    return {
        "stage": "context",
        "variant": "-",
        "kernels": "-",
        "selection": "-",
        "num_samples": None,
        "actual_samples": None,
        "agents": scenes[0].ctx.num_agents,
        "modes": None,
        "runs": runs,
        **summarize(times),
        "stage_p50_ms": None,
        "evaluated_share_p50": None,
        "fallback_share": None,
        "choice_differs_from_first": None,
    }


# ==============================================================================================
# Reporting
# ==============================================================================================
def thread_report() -> dict[str, Any]:
    """The thread pinning as set, and what threadpoolctl (if installed) sees."""
    out: dict[str, Any] = {"env": {k: os.environ.get(k) for k in THREAD_VARS}}
    try:
        from threadpoolctl import threadpool_info  # type: ignore[import-not-found]
    except ImportError:
        out["threadpoolctl"] = {"installed": False, "agrees": None}
        return out
    pools = [
        {k: p.get(k) for k in ("user_api", "internal_api", "num_threads", "filepath")}
        for p in threadpool_info()
    ]
    agrees = all(p["num_threads"] == 1 for p in pools)
    out["threadpoolctl"] = {"installed": True, "agrees": agrees, "pools": pools}
    return out


def thread_line(threads: dict[str, Any]) -> str:
    """One line on the thread pinning."""
    env = ", ".join(f"{k}={v}" for k, v in threads["env"].items())
    tpc = threads["threadpoolctl"]
    if not tpc["installed"]:
        return f"threads: {env}; threadpoolctl: not installed (cannot confirm)"
    seen = ", ".join(f"{p['internal_api']}={p['num_threads']}" for p in tpc["pools"])
    return f"threads: {env}; threadpoolctl {'agrees' if tpc['agrees'] else 'DISAGREES'}: {seen}"


def fmt_samples(row: dict[str, Any]) -> str:
    """The actual sample count(s) of a row."""
    s = row["actual_samples"]
    if s is None:
        return "-"
    return str(s) if isinstance(s, int) else f"{min(s)}-{max(s)}"


def table(rows: list[dict[str, Any]]) -> str:
    """An aligned text table of the rows."""
    head = (
        "stage",
        "variant",
        "req",
        "S",
        "agents",
        "runs",
        "p50",
        "p90",
        "p99",
        "max",
        "mean",
        "lattice",
        "meas.",
        "cost",
        "eval",
        "fallback",
        "same",
    )
    lines = []
    for r in rows:
        st = r["stage_p50_ms"] or {}
        fb = r["fallback_share"]
        ev, diff = r["evaluated_share_p50"], r["choice_differs_from_first"]
        lines.append(
            (
                r["stage"],
                r["variant"],
                "-" if r["num_samples"] is None else str(r["num_samples"]),
                fmt_samples(r),
                str(r["agents"]),
                str(r["runs"]),
                *(f"{r[k]:.2f}" for k in ("p50_ms", "p90_ms", "p99_ms", "max_ms", "mean_ms")),
                *(f"{st[k]:.2f}" if k in st else "-" for k in ("lattice", "measurements", "cost")),
                "-" if ev is None else f"{100 * ev:.0f}%",
                "-" if fb is None else f"{100 * fb:.0f}%",
                "-" if diff is None else ("yes" if diff == 0 else f"NO ({diff})"),
            )
        )
    widths = [max(len(h), *(len(line[i]) for line in lines)) for i, h in enumerate(head)]

    def join(cells: tuple[str, ...]) -> str:
        return "  ".join(
            c.ljust(w) if i == 0 else c.rjust(w)
            for i, (c, w) in enumerate(zip(cells, widths, strict=True))
        )

    rule = "-" * len(join(head))
    note = (
        "times in ms; p50 ... mean: whole plan() call; lattice / meas. / cost: per-stage p50 "
        "(lazy: meas. without P_col, cost includes the lazy P_col rounds); eval: share of the "
        "samples whose P_col was integrated; same: the choice equals the first variant's"
    )
    return "\n".join([join(head), rule, *(join(line) for line in lines), rule, note])


def find(
    rows: list[dict[str, Any]], num_samples: int, agents: int, variant: str | None = None
) -> dict[str, Any] | None:
    """The plan row of one configuration and variant (default: the first variant run)."""
    for r in rows:
        same = r["stage"] == "plan" and r["num_samples"] == num_samples and r["agents"] == agents
        if same and (variant is None or r["variant"] == variant):
            return r
    return None


def side_by_side(rows: list[dict[str, Any]], variants: tuple[str, ...]) -> list[str]:
    """p50 of every variant per configuration, with the speed-up over the first variant."""
    lines = [f"p50 ms side by side ({' / '.join(variants)}; x: speed-up over {variants[0]}):"]
    for n in AGENTS:
        for num_samples in SAMPLES:
            got = [find(rows, num_samples, n, v) for v in variants]
            if not all(got):
                continue
            base = got[0]["p50_ms"]  # type: ignore[index]
            cells = [
                f"{r['variant']} {r['p50_ms']:.2f}"  # type: ignore[index]
                + ("" if i == 0 else f" (x{base / r['p50_ms']:.1f})")  # type: ignore[index]
                for i, r in enumerate(got)
            ]
            lines.append(f"  S={num_samples:<4d} N={n:<3d} " + "  ".join(cells))
    return lines


def scaling(rows: list[dict[str, Any]], variant: str) -> dict[str, Any]:
    """p50 growth of one variant with samples (at 32 agents) and with agents (at 400 samples),
    as ratios."""
    by_s = [r for s in SAMPLES if (r := find(rows, s, 32, variant))]
    by_n = [r for n in AGENTS if (r := find(rows, 400, n, variant))]
    out: dict[str, Any] = {
        "variant": variant,
        "samples_at_32_agents": [],
        "agents_at_400_samples": [],
    }
    for r in by_s:
        s0 = by_s[0]
        out["samples_at_32_agents"].append(
            {
                "num_samples": r["num_samples"],
                "actual_samples": r["actual_samples"],
                "p50_ms": r["p50_ms"],
                "samples_ratio": _count(r) / _count(s0),
                "p50_ratio": r["p50_ms"] / s0["p50_ms"],
            }
        )
    for r in by_n:
        out["agents_at_400_samples"].append(
            {
                "agents": r["agents"],
                "p50_ms": r["p50_ms"],
                "p50_ratio": r["p50_ms"] / by_n[0]["p50_ms"],
            }
        )
    if len(by_n) >= 2 and by_n[-1]["agents"] > by_n[1]["agents"]:
        a, b = by_n[1], by_n[-1]
        out["ms_per_agent_at_400_samples"] = (b["p50_ms"] - a["p50_ms"]) / (
            b["agents"] - a["agents"]
        )
    return out


def _count(row: dict[str, Any]) -> float:
    s = row["actual_samples"]
    return float(s if isinstance(s, int) else np.mean(s))


def scaling_lines(sc: dict[str, Any]) -> list[str]:
    """The two sentences on how p50 scales."""
    lines = []
    s = sc["samples_at_32_agents"]
    if len(s) >= 2:
        counts = " -> ".join(str(int(_count(r))) for r in s)
        p50s = " -> ".join(f"{r['p50_ms']:.2f}" for r in s)
        ratios = "; ".join(
            f"S x{r['samples_ratio']:.1f} -> p50 x{r['p50_ratio']:.2f}" for r in s[1:]
        )
        lines.append(
            f"p50 vs samples ({sc['variant']}, 32 agents): S {counts}, p50 {p50s} ms ({ratios})"
        )
    n = sc["agents_at_400_samples"]
    if len(n) >= 2:
        agents = " -> ".join(str(r["agents"]) for r in n)
        p50s = " -> ".join(f"{r['p50_ms']:.2f}" for r in n)
        ratios = ", ".join(f"x{r['p50_ratio']:.2f}" for r in n[1:])
        per = sc.get("ms_per_agent_at_400_samples")
        tail = f"; +{per:.3f} ms per agent beyond {n[1]['agents']}" if per is not None else ""
        lines.append(
            f"p50 vs agents (400 samples): N {agents}, p50 {p50s} ms "
            f"({ratios} of the {n[0]['agents']}-agent p50{tail})"
        )
    return lines


def check_targets(rows: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """PASS / MISS per latency target (never raises)."""
    out = []
    for num_samples, agents, variant, stat, limit in TARGETS:
        r = find(rows, num_samples, agents, variant)
        value = None if r is None else r[f"{stat}_ms"]
        verdict = "n/a" if value is None else ("PASS" if value <= limit else "MISS")
        out.append(
            {
                "num_samples": num_samples,
                "agents": agents,
                "variant": variant,
                "statistic": stat,
                "limit_ms": limit,
                "value_ms": value,
                "verdict": verdict,
            }
        )
    return out


def target_lines(targets: list[dict[str, Any]]) -> list[str]:
    """One line per target."""
    lines = []
    for t in targets:
        v = "-" if t["value_ms"] is None else f"{t['value_ms']:.2f} ms"
        lines.append(
            f"target {t['num_samples']} samples / {t['agents']} agents, {t['variant']}: "
            f"{t['statistic']} {v} <= {t['limit_ms']:g} ms  {t['verdict']}"
        )
    return lines


# ==============================================================================================
# Main
# ==============================================================================================
def parse_args(argv: list[str] | None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--runs", type=int, default=None, help=f"timed runs per row ({DEFAULT_RUNS})")
    p.add_argument(
        "--out",
        type=Path,
        default=None,
        help=f"JSON output ({DEFAULT_OUT}; with --quick {QUICK_OUT})",
    )
    p.add_argument("--quick", action="store_true", help=f"smoke test: {QUICK_RUNS} runs per row")
    p.add_argument("--seed", type=int, default=0, help="scene seed (0)")
    p.add_argument("--scenes", type=int, default=SCENES_PER_CONFIG, help="scenes per row (5)")
    p.add_argument("--warmup", type=int, default=WARMUP, help="untimed runs per row (5)")
    p.add_argument(
        "--variants",
        nargs="+",
        choices=list(VARIANTS),
        default=list(DEFAULT_VARIANTS),
        help="variants timed side by side, the first is the reference (numpy compiled lazy)",
    )
    p.add_argument(
        "--baseline-every",
        type=int,
        default=BASELINE_EVERY,
        help="numpy variants run every N-th round only (5)",
    )
    p.add_argument("--samples", type=int, nargs="+", default=list(SAMPLES), help="(100 400 900)")
    p.add_argument("--agents", type=int, nargs="+", default=list(AGENTS), help="(0 8 32 64)")
    return p.parse_args(argv)


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    malloc = tune_malloc()  # as the service does at start-up (riskmap.allocator)
    print(f"malloc: {malloc}")
    runs = args.runs or (QUICK_RUNS if args.quick else DEFAULT_RUNS)
    out_path = args.out or (QUICK_OUT if args.quick else DEFAULT_OUT)
    threads = thread_report()
    print(thread_line(threads))
    rows: list[dict[str, Any]] = []
    start_load = [round(x, 2) for x in os.getloadavg()]
    ctx_row: dict[str, Any] | None = None
    scenes_info = []
    started = time.perf_counter()
    variants = tuple(args.variants)
    for n in args.agents:
        scenes = build_scenes(args.seed, n, args.scenes)
        scenes_info.append(
            {
                "agents": n,
                "scenes": [
                    {"scene": s.scene, "composition": s.composition, "parked_cars": s.parked}
                    for s in scenes
                ],
            }
        )
        for num_samples in args.samples:
            t0 = time.perf_counter()
            rows += bench_plan(
                scenes, num_samples, runs, args.warmup, variants, args.baseline_every
            )
            print(
                f"  plan  S={num_samples:<4d} N={n:<3d} {runs} rounds of {'/'.join(variants)} in "
                f"{time.perf_counter() - t0:.1f} s",
                file=sys.stderr,
            )
        if n == CONTEXT_AGENTS:
            ctx_row = bench_context(scenes, runs, args.warmup)
    if ctx_row is not None:
        rows.append(ctx_row)
    sc = scaling(rows, "compiled" if "compiled" in variants else variants[0])
    targets = check_targets(rows)
    machine = machine_info()
    print(table(rows))
    for line in [*side_by_side(rows, variants), *scaling_lines(sc), *target_lines(targets)]:
        print(line)
    print(
        f"machine: {machine['processor']}, {machine['usable_cpus']} usable CPUs; kernels "
        f"{machine['kernels']['backend']}; load average (1/5/15 min) at start "
        f"{start_load} and end {machine['load_avg_1_5_15']}"
    )
    if args.quick:
        print(f"(--quick: {runs} runs per row, the tail percentiles are rough)")
    doc = {
        "benchmark": "riskmap.planner.plan / plan_trajectory, variants side by side",
        "machine": {**machine, "load_avg_at_start": start_load},
        "settings": {
            "runs": runs,
            "warmup": args.warmup,
            "quick": args.quick,
            "seed": args.seed,
            "scenes_per_config": args.scenes,
            "samples": list(args.samples),
            "agents": list(args.agents),
            "variants": {v: list(VARIANTS[v][::2]) for v in variants},
            "baseline_every": args.baseline_every,
            "modes": len(MODE_PROBS),
            "mode_names": list(MODE_NAMES),
            "mode_probs": MODE_PROBS.tolist(),
            "threads": threads,
            "gc": "enabled; collected before each row's timed loop",
            "malloc": malloc,
            "timed": "plan / plan_trajectory(ctx, prediction, None, num_samples); context row: "
            "DrivingContext.from_request(doc) (validation + context building)",
            "scenes": scenes_info,
        },
        "rows": rows,
        "scaling": sc,
        "targets": targets,
        "elapsed_s": time.perf_counter() - started,
    }
    out_path.parent.mkdir(parents=True, exist_ok=True)
    out_path.write_text(json.dumps(doc, indent=2) + "\n")
    print(f"wrote {out_path}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
