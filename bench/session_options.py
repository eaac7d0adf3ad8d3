"""onnxruntime session options of the service's predictor, timed side by side on AV2 frames.

The service's inference stage (``service.inference.adapters``) is the feature build plus one run
of the predictor graph and one of the risk heads. This script builds the predictor's feeds from
every AV2 frame with history (``../shared/data``; random frames of the same sizes where absent),
then times ``session.run`` for several session-option variants, one call of each in turn per
round (rotating which goes first, so that the machine's load weighs on all alike): the service's
options (``service.inference.predictor_session_options``), the options before #19 (threads and
the sequential mode only), the basic / extended graph optimisation levels, the memory arena or
memory patterns off, and 2 intra-op threads with and without spinning. Outputs are checked
against the first variant's (max |diff|).

Usage::

    python bench/session_options.py [--runs 300] [--model models/default]
                                    [--out bench/results/session_options.json]
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import onnxruntime as ort

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from riskmap.context import DrivingContext  # noqa: E402
from riskmap.features import FeatureSpec  # noqa: E402
from riskmap.machine import machine_info  # noqa: E402
from riskmap.model_io import predictor_feeds  # noqa: E402
from service.inference import predictor_session_options  # noqa: E402

AV2_DIR = ROOT.parent / "shared" / "data" / "av2" / "motion_forecasting"
OUTPUTS = ["mu", "sigma", "rho", "probs", "context"]


def before(threads: int) -> ort.SessionOptions:
    """The options of the service before #19."""
    o = ort.SessionOptions()
    o.intra_op_num_threads = threads
    o.inter_op_num_threads = 1
    o.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    return o


def no_spinning(threads: int) -> ort.SessionOptions:
    """The service's options with the intra-op pool's spinning off."""
    o = predictor_session_options(ort, threads)
    o.add_session_config_entry("session.intra_op.allow_spinning", "0")
    return o


def variant(threads: int, **changes: Any) -> Callable[[], ort.SessionOptions]:
    """The service's options with some attributes changed."""

    def make() -> ort.SessionOptions:
        o = predictor_session_options(ort, threads)
        for k, v in changes.items():
            setattr(o, k, v)
        return o

    return make


VARIANTS: dict[str, Callable[[], ort.SessionOptions]] = {
    "service (1 thread)": variant(1),
    "before #19": lambda: before(1),
    "basic graph opt.": variant(
        1, graph_optimization_level=ort.GraphOptimizationLevel.ORT_ENABLE_BASIC
    ),
    "extended graph opt.": variant(
        1, graph_optimization_level=ort.GraphOptimizationLevel.ORT_ENABLE_EXTENDED
    ),
    "no memory arena": variant(1, enable_cpu_mem_arena=False),
    "no memory patterns": variant(1, enable_mem_pattern=False),
    "2 threads": variant(2),
    "2 threads, no spinning": lambda: no_spinning(2),
}


def av2_feeds(spec: FeatureSpec) -> tuple[list[dict[str, np.ndarray]], str]:
    """Predictor feeds of the AV2 frames, or of random contexts where the data is absent."""
    from riskmap.extract import extract_request, frames_with_history
    from riskmap.io.av2 import read_av2_scenario

    feeds = []
    for d in sorted(p for p in AV2_DIR.glob("*") if p.is_dir()) if AV2_DIR.is_dir() else []:
        scene = read_av2_scenario(d)
        for k in frames_with_history(scene, history=16, horizon=None):
            ctx = DrivingContext.from_request(extract_request(scene, k))
            feeds.append(predictor_feeds(ctx, spec)[0])
    if feeds:
        return feeds, f"{len(feeds)} AV2 frames ({AV2_DIR})"
    from riskmap.synthetic import straight_road

    rng = np.random.default_rng(0)
    for _ in range(20):
        agents = [
            {"id": f"a{j}", "x": float(rng.uniform(-30, 80)), "y": float(rng.uniform(0, 7)),
             "vx": float(rng.uniform(0, 12))}
            for j in range(30)
        ]  # fmt: skip
        ctx = DrivingContext.from_request(straight_road(lanes=3, agents=agents))
        feeds.append(predictor_feeds(ctx, spec)[0])
    return feeds, "20 synthetic 3-lane scenes (no AV2 data found)"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--model", type=Path, default=ROOT / "models" / "default")
    ap.add_argument("--runs", type=int, default=300, help="timed rounds (one call per variant)")
    ap.add_argument("--warmup", type=int, default=20)
    ap.add_argument("--out", type=Path, default=ROOT / "bench" / "results" / "session_options.json")
    args = ap.parse_args(argv)
    manifest = json.loads((args.model / "manifest.json").read_text())
    spec = FeatureSpec(**manifest.get("feature_spec", {}))
    feeds, source = av2_feeds(spec)
    graph = str(args.model / manifest["entry"])
    sessions = {
        name: ort.InferenceSession(graph, make(), providers=["CPUExecutionProvider"])
        for name, make in VARIANTS.items()
    }
    times: dict[str, list[float]] = {name: [] for name in sessions}
    diff = dict.fromkeys(sessions, 0.0)
    load_start = os.getloadavg()
    names = list(sessions)
    for i in range(args.warmup + args.runs):
        f = feeds[i % len(feeds)]
        outs = {}
        for name in names[i % len(names) :] + names[: i % len(names)]:  # no favoured place
            t0 = time.perf_counter()
            outs[name] = sessions[name].run(OUTPUTS, f)
            if i >= args.warmup:
                times[name].append((time.perf_counter() - t0) * 1e3)
        ref = outs[names[0]]
        for name, out in outs.items():
            d = max(float(np.max(np.abs(a - b))) for a, b in zip(ref, out, strict=True))
            diff[name] = max(diff[name], d)
    rows = []
    for name, ts in times.items():
        a = np.asarray(ts)
        rows.append(
            {
                "variant": name,
                "p50_ms": float(np.percentile(a, 50)),
                "p90_ms": float(np.percentile(a, 90)),
                "p99_ms": float(np.percentile(a, 99)),
                "mean_ms": float(a.mean()),
                "max_abs_diff_vs_first": diff[name],
            }
        )
    width = max(len(r["variant"]) for r in rows)
    print(f"{'variant':<{width}}  {'p50':>6}  {'p90':>6}  {'p99':>6}  {'mean':>6}  max|diff|")
    for r in rows:
        print(
            f"{r['variant']:<{width}}  {r['p50_ms']:>6.2f}  {r['p90_ms']:>6.2f}  "
            f"{r['p99_ms']:>6.2f}  {r['mean_ms']:>6.2f}  {r['max_abs_diff_vs_first']:.1e}"
        )
    load_end = os.getloadavg()
    print(
        f"predictor {graph}, {source}, {args.runs} rounds; onnxruntime {ort.__version__}; "
        f"load average (1 min) {load_start[0]:.2f} -> {load_end[0]:.2f}"
    )
    doc = {
        "benchmark": "predictor session.run per onnxruntime session-option variant",
        "machine": {
            **machine_info(),
            "onnxruntime": ort.__version__,
            "load_avg_1min_start_end": [round(load_start[0], 2), round(load_end[0], 2)],
        },
        "inputs": source,
        "runs": args.runs,
        "rows": rows,
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(doc, indent=2) + "\n")
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
