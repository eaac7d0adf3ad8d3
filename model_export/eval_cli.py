"""``riskmap-eval``: evaluation commands of the model package.

``riskmap-eval predictor --checkpoint CKPT --data NAME=DIR[:SPLIT] [--data ...] [--out DIR]``
evaluates a stage-1 checkpoint beside the constant-velocity Gaussian baseline
(:mod:`model_export.evaluate_predictor`), prints a table and writes ``predictor_eval.json`` and
``predictor_eval.csv`` into ``--out`` (default ``runs/eval``).
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="riskmap-eval", description=__doc__.split("\n")[0])
    sub = p.add_subparsers(dest="command", required=True)
    pr = sub.add_parser("predictor", help="evaluate a prediction checkpoint")
    pr.add_argument("--checkpoint", required=True, help="training checkpoint (best.pt)")
    pr.add_argument(
        "--data", action="append", required=True, metavar="NAME=DIR[:SPLIT]",
        help="a dataset directory to evaluate (split default test); repeatable",
    )  # fmt: skip
    pr.add_argument("--out", default="runs/eval", help="output directory (default runs/eval)")
    pr.add_argument("--batch-size", type=int, default=256)
    pr.add_argument("--max-windows", type=int, default=None, help="cap per dataset (even spread)")
    pr.add_argument("--no-progress", action="store_true")
    return p


def main(argv: Sequence[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    from model_export.evaluate_predictor import DatasetSpec, evaluate_datasets, format_table

    try:
        specs = [DatasetSpec.parse(t) for t in args.data]
    except ValueError as exc:
        print(f"riskmap-eval: {exc}", file=sys.stderr)
        return 2
    for spec in specs:
        if not (spec.root / "manifest.json").exists():
            print(f"riskmap-eval: {spec.root} is not a dataset (no manifest.json)", file=sys.stderr)
            return 2
    doc = evaluate_datasets(
        args.checkpoint, specs, args.out, args.batch_size, args.max_windows,
        progress=not args.no_progress,
    )  # fmt: skip
    print(format_table(doc))
    print(f"riskmap-eval: wrote {args.out}/predictor_eval.json and .csv ({doc['wall_time_s']} s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
