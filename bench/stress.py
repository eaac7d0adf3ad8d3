"""Worst-case requests within the documented limits: time and peak memory of one plan each.

Each case runs in its own subprocess (so that its peak RSS is its own): a four-lane road with
agents packed within 60 m of the ego, or round static obstacles of many vertices, at up to the
contract's 2500 samples, planned with the committed learned model (``models/default``) or the
hand-set cost. Reports the plan's wall time (one run after one warm-up run: these are seconds,
not a latency distribution) and the process's peak RSS before and after.

Usage::

    python bench/stress.py [--out bench/results/stress.json] [--quick]
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import time
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

# name, agents, samples, ego length (m), learned, obstacles, vertices per obstacle
CASES: list[tuple[str, int, int, float, bool, int, int]] = [
    ("dense 32 agents", 32, 400, 4.8, True, 0, 0),
    ("dense 128 agents", 128, 400, 4.8, True, 0, 0),
    ("dense 128 agents, 2500 samples", 128, 2500, 4.8, True, 0, 0),
    ("dense 128 agents, 2500 samples, 29 m ego", 128, 2500, 29.0, True, 0, 0),
    ("30 obstacles x 200 vertices", 0, 400, 4.8, False, 30, 200),
    ("250 obstacles x 2000 vertices, 2500 samples", 0, 2500, 4.8, False, 250, 2000),
]
QUICK = {0, 1, 4}


def one_case(agents: int, samples: int, length: float, learned: bool, obs: int, verts: int) -> dict:
    """Build the scene, plan it twice, and report (runs in the child process)."""
    import numpy as np

    from riskmap.context import DrivingContext
    from riskmap.planner import plan
    from riskmap.synthetic import straight_road

    rng = np.random.default_rng(0)
    placed = [
        {
            "id": f"a{j}",
            "x": float(rng.uniform(-20, 60)),
            "y": float(rng.uniform(-4, 11)),
            "vx": float(rng.uniform(-5, 15)),
            "vy": 0.0,
            "length": 4.5,
            "width": 1.9,
        }
        for j in range(agents)
    ]
    doc = straight_road(lanes=4, ego_lane=1, ego_speed=10.0, agents=placed, num_samples=samples)
    doc["ego"]["length"], doc["ego"]["width"] = length, 2.5
    ang = np.linspace(0.0, 2 * np.pi, max(verts, 3), endpoint=False)
    for j in range(obs):
        cx, cy = float(rng.uniform(5, 80)), float(rng.uniform(-6, 13))
        ring = np.column_stack((cx + np.cos(ang), cy + np.sin(ang)))
        doc["map"]["static_obstacles"].append({"id": f"o{j}", "polygon": ring.tolist()})
    ctx = DrivingContext.from_request(doc)
    pred = params = None
    if learned:
        from service.runtime import PlanningRuntime
        from service.settings import Settings

        runtime = PlanningRuntime(Settings(warmup_runs=1, threads=1))
        runtime.load()
        assert runtime.model is not None
        inference = runtime.model.infer(ctx)
        pred, params = inference.prediction, inference.params
    rss_before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    times = []
    for _ in range(2):
        t = time.perf_counter()
        result = plan(ctx, pred, params, samples)
        times.append((time.perf_counter() - t) * 1e3)
    return {
        "samples": result.lattice.count,
        "agents": agents,
        "obstacle_vertices": [len(p) for p in ctx.obstacles][:1],
        "plan_ms": round(times[-1], 1),
        "timing_ms": {k: round(v, 1) for k, v in result.timing_ms.items()},
        "rss_before_mb": round(rss_before, 1),
        "rss_peak_mb": round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, 1),
        "warnings": len(ctx.warnings),
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=ROOT / "bench" / "results" / "stress.json")
    ap.add_argument("--quick", action="store_true", help="the three cheapest cases")
    ap.add_argument("--case", type=int, help=argparse.SUPPRESS)  # child process
    args = ap.parse_args(argv)
    if args.case is not None:
        print(json.dumps(one_case(*CASES[args.case][1:])))
        return 0
    env = {**os.environ, "OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1"}
    rows = []
    for i, case in enumerate(CASES):
        if args.quick and i not in QUICK:
            continue
        print(f"  {case[0]} ...", file=sys.stderr, flush=True)
        out = subprocess.run(
            [sys.executable, __file__, "--case", str(i)], capture_output=True, text=True, env=env
        )
        if out.returncode != 0:  # e.g. a MemoryError under a ulimit: reported, not fatal
            last = (out.stderr.strip().splitlines() or ["?"])[-1]
            rows.append({"case": case[0], "error": f"exit {out.returncode}: {last[:120]}"})
            continue
        rows.append({"case": case[0], **json.loads(out.stdout.strip().splitlines()[-1])})
    head = f"{'case':46s} {'S':>5s} {'plan ms':>9s} {'meas. ms':>9s} {'RSS MB':>13s}"
    print(head)
    print("-" * len(head))
    for r in rows:
        if "error" in r:
            print(f"{r['case']:46s} {r['error']}")
            continue
        rss = f"{r['rss_before_mb']:.0f} -> {r['rss_peak_mb']:.0f}"
        print(
            f"{r['case']:46s} {r['samples']:5d} {r['plan_ms']:9.0f} "
            f"{r['timing_ms'].get('measurements', float('nan')):9.0f} {rss:>13s}"
        )
    from riskmap.machine import machine_info

    doc: dict[str, Any] = {
        "date": datetime.now(UTC).isoformat(timespec="seconds"),
        "machine": machine_info(),
        "rows": rows,
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(doc, indent=2) + "\n")
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
