"""The planner's kernels one by one: numpy against the compiled scalar and AVX2 paths.

For the scenes of ``bench/planner.py`` (32 agents, 6 modes; 400 and 900 samples) and the AV2
frames of ``../shared/data`` (the six-mode prediction of bench/planner.py, 400 samples), times
the lattice (``sample_lattice``), d_ref, d_sdf and P_col of the feasible samples with each
backend (``RISKMAP_KERNELS`` numpy / scalar / auto), one call of each in turn per round, and
checks that the compiled results equal numpy's (max |diff|). Wall-clock medians (ms) and CPU
medians (``time.process_time``, less sensitive to other processes on the machine).

Usage::

    python bench/kernels.py [--rounds 30] [--out bench/results/kernels.json]
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ[_var] = "1"

import argparse  # noqa: E402
import json  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from collections.abc import Callable  # noqa: E402
from pathlib import Path  # noqa: E402
from typing import Any  # noqa: E402

import numpy as np  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from riskmap import _kernels, urban  # noqa: E402
from riskmap import measurements as meas  # noqa: E402
from riskmap.context import DrivingContext  # noqa: E402
from riskmap.lattice import sample_lattice  # noqa: E402
from riskmap.machine import cpu_model, machine_info  # noqa: E402

AV2_DIR = ROOT.parent / "shared" / "data" / "av2" / "motion_forecasting"
BACKENDS = ("numpy", "scalar", "auto")
KERNELS = ("lattice", "d_ref", "d_sdf", "p_col")


def bench_planner() -> Any:
    """The scenes of bench/planner.py (:mod:`riskmap.urban`)."""
    return urban


def cases(bp: Any) -> dict[str, list[tuple[DrivingContext, Any, int]]]:
    """Scene sets: bench 400 x 32, bench 900 x 32, AV2 frames x 400."""
    scenes = bp.build_scenes(0, 32, 5)
    out = {
        "bench 400 x 32": [(s.ctx, s.pred, 400) for s in scenes],
        "bench 900 x 32": [(s.ctx, s.pred, 900) for s in scenes],
    }
    from riskmap.extract import extract_request, frames_with_history
    from riskmap.io.av2 import read_av2_scenario

    av2 = []
    for d in sorted(p for p in AV2_DIR.glob("*") if p.is_dir()) if AV2_DIR.is_dir() else []:
        scene = read_av2_scenario(d)
        for k in frames_with_history(scene, history=16, horizon=None)[::4]:
            ctx = DrivingContext.from_request(extract_request(scene, k))
            av2.append((ctx, bp.six_mode_prediction(ctx), 400))
    if av2:
        out["AV2 frames x 400"] = av2
    return out


def calls(ctx: DrivingContext, pred: Any, samples: int) -> dict[str, Callable[[], Any]]:
    lat = sample_lattice(ctx, samples)
    xy, yaw, skip = lat.xy[:, 1:], lat.yaw[:, 1:], ~lat.feasible
    return {
        "lattice": lambda: sample_lattice(ctx, samples).xy,
        "d_ref": lambda: meas.reference_distance(ctx, lat),
        "d_sdf": lambda: meas.obstacle_distance(ctx, xy, yaw, skip=skip),
        "p_col": lambda: meas.collision_probability(ctx, pred, lat, skip=skip),
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rounds", type=int, default=30, help="rounds over each scene set")
    ap.add_argument("--out", type=Path, default=ROOT / "bench" / "results" / "kernels.json")
    args = ap.parse_args(argv)
    if _kernels.compiled() is None:
        raise SystemExit(f"no compiled kernels: {_kernels.status()['reason']}")
    load_start = os.getloadavg()
    rows = []
    for name, items in cases(bench_planner()).items():
        fns = [calls(*item) for item in items]
        wall: dict[tuple[str, str], list[float]] = {}
        cpu: dict[tuple[str, str], list[float]] = {}
        diff: dict[tuple[str, str], float] = {}
        backend_of = {}
        for r in range(args.rounds):
            fn = fns[r % len(fns)]
            for kernel in KERNELS:
                ref = None
                for choice in BACKENDS:
                    with _kernels.use(choice) as backend:
                        backend_of[choice] = backend
                        t0, c0 = time.perf_counter(), time.process_time()
                        value = fn[kernel]()
                        dt, dc = time.perf_counter() - t0, time.process_time() - c0
                    key = (kernel, backend)
                    if r >= 2:  # two warm-up rounds
                        wall.setdefault(key, []).append(dt * 1e3)
                        cpu.setdefault(key, []).append(dc * 1e3)
                    if ref is None:
                        ref = value
                    else:
                        d = float(np.max(np.abs(value - ref))) if np.size(ref) else 0.0
                        diff[key] = max(diff.get(key, 0.0), d)
        for kernel in KERNELS:
            base = float(np.median(cpu[kernel, "numpy"]))
            for choice in BACKENDS:
                key = (kernel, backend_of[choice])
                rows.append(
                    {
                        "scenes": name,
                        "kernel": kernel,
                        "backend": key[1],
                        "wall_p50_ms": float(np.median(wall[key])),
                        "cpu_p50_ms": float(np.median(cpu[key])),
                        "speedup_cpu": base / float(np.median(cpu[key])),
                        "max_abs_diff_vs_numpy": diff.get(key, 0.0),
                    }
                )
        print(f"  {name}: {len(items)} scenes, {args.rounds} rounds", file=sys.stderr)
    print(f"{'scenes':<17} {'kernel':<8} {'backend':<9} {'wall':>7} {'cpu':>7} {'x':>6}  max|diff|")
    for r in rows:
        print(
            f"{r['scenes']:<17} {r['kernel']:<8} {r['backend']:<9} {r['wall_p50_ms']:>7.2f} "
            f"{r['cpu_p50_ms']:>7.2f} {r['speedup_cpu']:>6.1f}  {r['max_abs_diff_vs_numpy']:.1e}"
        )
    load_end = os.getloadavg()
    print(
        f"p50 ms per call; x: CPU speed-up over numpy; load average (1 min) "
        f"{load_start[0]:.2f} -> {load_end[0]:.2f}; {cpu_model()}"
    )
    doc = {
        "benchmark": "planner kernels: numpy vs compiled scalar vs compiled AVX2",
        "machine": {
            **machine_info(),
            "load_avg_1min_start_end": [round(load_start[0], 2), round(load_end[0], 2)],
        },
        "rounds": args.rounds,
        "rows": rows,
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(doc, indent=2) + "\n")
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
