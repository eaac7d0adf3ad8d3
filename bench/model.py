"""Latency of the exported predictor: onnxruntime (fp32 and dynamic int8) beside torch eager.

One call = one driving context (B = 1) with the training feature spec: 32 agent rows and 128
map polylines (padded where the window has fewer), 16 history steps, 20 points per polyline.
Inputs are real windows of the synthetic test split (``--data``, default ``data/sumo``) where it
exists, random feature sets of the same sizes otherwise (recorded in the output).

Rows: torch eager and onnxruntime fp32 with 1 and 2 intra-op threads, and the dynamically
quantised int8 graph (``onnxruntime.quantization.quantize_dynamic``, weights int8, MatMul and
Gemm) with 1 and 2 threads. Accuracy of int8 against fp32: minADE6 / NLL / coverage on
``--eval-windows`` test windows through :func:`model_export.evaluate_predictor.evaluate_split`.

Usage::

    python bench/model.py [--model models/default] [--runs 300] [--out bench/results/model.json]
"""

from __future__ import annotations

import argparse
import gc
import json
import tempfile
import time
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np
import torch

from model_export.evaluate_predictor import DatasetSpec, evaluate_split
from model_export.export import (
    ONNX_NAME,
    WEIGHTS_NAME,
    dataset_feeds,
    load_checkpoint,
    make_session,
    onnx_outputs,
    random_feeds,
)
from model_export.networks import INPUT_KEYS, OUTPUT_KEYS
from riskmap.machine import latency_summary as summarize
from riskmap.machine import machine_info


def time_fn(
    fn: Any, feeds: list[dict[str, np.ndarray]], runs: int, warmup: int = 20
) -> list[float]:
    for i in range(warmup):
        fn(feeds[i % len(feeds)])
    gc.collect()
    out = []
    for i in range(runs):
        f = feeds[i % len(feeds)]
        t0 = time.perf_counter()
        fn(f)
        out.append((time.perf_counter() - t0) * 1e3)
    return out


def quantize(src: Path, dst: Path) -> None:
    from onnxruntime.quantization import QuantType, quantize_dynamic
    from onnxruntime.quantization.shape_inference import quant_pre_process

    pre = dst.with_suffix(".pre.onnx")
    quant_pre_process(str(src), str(pre), skip_symbolic_shape=True)
    quantize_dynamic(
        str(pre), str(dst), weight_type=QuantType.QInt8, op_types_to_quantize=["MatMul", "Gemm"]
    )


def session_predictor(session: Any) -> Any:
    """An evaluate_split predictor running an onnxruntime session on a torch batch."""

    def fn(batch: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        feeds = {k: batch[k].numpy() for k in INPUT_KEYS}
        feeds = {k: v.astype(np.float32) if v.dtype == np.float64 else v for k, v in feeds.items()}
        out = onnx_outputs(session, feeds)
        return {k: torch.from_numpy(out[k]) for k in ("mu", "sigma", "rho", "probs")}

    return fn


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--model", default="models/default")
    ap.add_argument("--data", default="data/sumo")
    ap.add_argument("--runs", type=int, default=300)
    ap.add_argument("--eval-windows", type=int, default=2048)
    ap.add_argument("--out", default="bench/results/model.json")
    args = ap.parse_args()

    folder = Path(args.model)
    model, _ = load_checkpoint(folder / WEIGHTS_NAME)
    data = Path(args.data)
    feeds = dataset_feeds(data, "test", limit=64) if (data / "manifest.json").exists() else []
    source = f"{data} test windows" if feeds else "random feature sets"
    if not feeds:
        rng = np.random.default_rng(0)
        feeds = [random_feeds(rng, 1, 32, 128) for _ in range(64)]
    shapes = {k: list(v.shape) for k, v in feeds[0].items()}

    rows: list[dict[str, Any]] = []
    with tempfile.TemporaryDirectory() as tmp:
        q_path = Path(tmp) / "predictor.int8.onnx"
        quantize(folder / ONNX_NAME, q_path)
        q_bytes = q_path.stat().st_size
        for threads in (1, 2):
            torch.set_num_threads(threads)

            def eager(f: dict[str, np.ndarray]) -> Any:
                with torch.inference_mode():
                    return model({k: torch.from_numpy(v) for k, v in f.items()})

            rows.append({"runtime": "torch eager fp32", "threads": threads,
                         **summarize(time_fn(eager, feeds, args.runs))})  # fmt: skip
            for name, path in (
                ("onnxruntime fp32", folder / ONNX_NAME),
                ("onnxruntime int8", q_path),
            ):
                sess = make_session(path, threads)
                rows.append({"runtime": name, "threads": threads,
                             **summarize(time_fn(lambda f, s=sess: s.run(list(OUTPUT_KEYS), f),
                                                 feeds, args.runs))})  # fmt: skip
        accuracy = None
        if (data / "manifest.json").exists():
            torch.set_num_threads(2)
            res = evaluate_split(
                {
                    "onnxruntime fp32": session_predictor(make_session(folder / ONNX_NAME, 2)),
                    "onnxruntime int8": session_predictor(make_session(q_path, 2)),
                },
                DatasetSpec("sumo-test", data, "test"),
                max_windows=args.eval_windows,
                progress=False,
            )
            accuracy = res

    doc = {
        "benchmark": "model",
        "created": datetime.now(UTC).replace(microsecond=0).isoformat(),
        "machine": {
            **machine_info(),
            "torch": torch.__version__,
            "onnxruntime": __import__("onnxruntime").__version__,
        },
        "model": str(folder),
        "inputs": {"source": source, "shapes": shapes},
        "int8_file_bytes": q_bytes,
        "fp32_file_bytes": (folder / ONNX_NAME).stat().st_size,
        "rows": rows,
        "int8_accuracy": accuracy,
    }
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(doc, indent=2) + "\n")

    print(f"inputs: {source}; agents {shapes['agents']}, map {shapes['map']}")
    head = f"{'runtime':<20}{'threads':>8}{'p50 ms':>9}{'p90 ms':>9}{'p99 ms':>9}{'max ms':>9}"
    print(head + "\n" + "-" * len(head))
    for r in rows:
        print(
            f"{r['runtime']:<20}{r['threads']:>8}{r['p50_ms']:>9.2f}{r['p90_ms']:>9.2f}"
            f"{r['p99_ms']:>9.2f}{r['max_ms']:>9.2f}"
        )
    if accuracy:
        print("\nint8 vs fp32 on the synthetic test split:")
        for name, m in accuracy.items():
            print(
                f"  {name:<18} minADE6 {m['min_ade']:.4f}  minFDE6 {m['min_fde']:.4f}"
                f"  NLL {m['nll']:.4f}  coverage {m['coverage_2sigma']:.4f}"
            )
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
