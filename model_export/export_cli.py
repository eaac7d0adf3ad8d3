"""``riskmap-export``: the trained predictor to an ONNX model folder (:mod:`model_export.export`).

``riskmap-export --checkpoint runs/predictor/best.pt --out models/default
[--eval runs/eval/predictor_eval.json] [--real DIR[:SPLIT] ...]`` exports, checks parity
(random contexts, all-masked, the real windows of every ``--real`` dataset) and writes
``predictor.onnx``, ``predictor.pt`` and ``manifest.json``.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Sequence


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="riskmap-export", description=__doc__.split("\n")[0])
    p.add_argument("--checkpoint", required=True, help="training checkpoint (best.pt)")
    p.add_argument("--out", default="models/default", help="model folder (default models/default)")
    p.add_argument("--eval", default=None, help="riskmap-eval predictor JSON to embed")
    p.add_argument(
        "--real", action="append", default=[], metavar="DIR[:SPLIT]",
        help="dataset whose windows join the parity check (split default test); repeatable",
    )  # fmt: skip
    p.add_argument("--name", default="riskmap-default")
    p.add_argument("--version", default="1")
    p.add_argument("--contexts", type=int, default=50, help="random parity contexts")
    return p


def main(argv: Sequence[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    from model_export.export import ExportError, dataset_feeds, export_model

    feeds = []
    for item in args.real:
        root, _, split = item.partition(":")
        feeds += dataset_feeds(root, split or "test")
    try:
        manifest = export_model(
            args.checkpoint, args.out, name=args.name, version=args.version,
            evaluation=args.eval, real_feeds=feeds, contexts=args.contexts,
        )  # fmt: skip
    except ExportError as exc:
        print(f"riskmap-export: {exc}", file=sys.stderr)
        return 1
    print(json.dumps({"out": args.out, "files": manifest["files"], "parity": manifest["parity"]}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
