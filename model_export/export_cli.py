"""``riskmap-export``: the trained predictor to an ONNX model folder (:mod:`model_export.export`).

``riskmap-export --checkpoint runs/predictor/best.pt --out models/default
[--eval runs/eval/predictor_eval.json] [--real DIR[:SPLIT] ...]`` exports, checks parity
(random contexts, all-masked, the real windows of every ``--real`` dataset) and writes
``predictor.onnx``, ``predictor.pt`` and ``manifest.json``.

``--heads runs/cost/best.pt [--heads-data data/cost] [--heads-eval FILE]`` then adds the stage-2
risk heads (``risk_heads.onnx``, :mod:`model_export.export_heads`), parity-checked on random
contexts and on the windows of the stage-2 test split; without ``--checkpoint`` only the heads
are (re)exported into the existing folder.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Sequence


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="riskmap-export", description=__doc__.split("\n")[0])
    p.add_argument("--checkpoint", default=None, help="stage-1 training checkpoint (best.pt)")
    p.add_argument("--out", default="models/default", help="model folder (default models/default)")
    p.add_argument("--eval", default=None, help="riskmap-eval predictor JSON to embed")
    p.add_argument(
        "--real", action="append", default=[], metavar="DIR[:SPLIT]",
        help="dataset whose windows join the parity check (split default test); repeatable",
    )  # fmt: skip
    p.add_argument("--name", default="riskmap-default")
    p.add_argument("--version", default="1")
    p.add_argument("--contexts", type=int, default=50, help="random parity contexts")
    p.add_argument("--heads", default=None, help="stage-2 checkpoint (runs/cost/best.pt)")
    p.add_argument("--heads-data", default=None, help="stage-2 data whose test split joins parity")
    p.add_argument("--heads-eval", default=None, help="stage-2 evaluation JSON to embed")
    return p


def main(argv: Sequence[str] | None = None) -> int:
    parser = _parser()
    args = parser.parse_args(argv)
    if args.checkpoint is None and args.heads is None:
        parser.error("give --checkpoint (the predictor), --heads (the risk heads) or both")
    from model_export.export import ExportError, dataset_feeds, export_model

    feeds = []
    for item in args.real:
        root, _, split = item.partition(":")
        feeds += dataset_feeds(root, split or "test")
    try:
        if args.checkpoint is not None:
            manifest = export_model(
                args.checkpoint, args.out, name=args.name, version=args.version,
                evaluation=args.eval, real_feeds=feeds, contexts=args.contexts,
            )  # fmt: skip
        if args.heads is not None:
            from model_export.export_heads import export_heads, real_stage2_arrays

            real = real_stage2_arrays(args.heads_data) if args.heads_data else None
            manifest = export_heads(
                args.heads, args.out, real=real, evaluation=args.heads_eval,
                contexts=args.contexts,
            )  # fmt: skip
    except ExportError as exc:
        print(f"riskmap-export: {exc}", file=sys.stderr)
        return 1
    parity = {
        "predictor": manifest["parity"],
        "risk_heads": manifest.get("risk_heads", {}).get("parity"),
    }
    print(json.dumps({"out": args.out, "files": manifest["files"], "parity": parity}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
