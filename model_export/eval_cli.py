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
    pl = sub.add_parser("planner", help="open-loop planner metrics on a cost-data split")
    pl.add_argument("--data", default="data/cost", help="riskmap-train cost-data output")
    pl.add_argument("--split", default="test")
    pl.add_argument("--riskmap", default="runs/cost/best.pt", help="learned risk heads")
    pl.add_argument("--bc", default=None, help="behaviour-cloning checkpoint (bc.pt)")
    pl.add_argument("--chauffeurnet", default=None,
                    help="ChauffeurNet (raster) checkpoint (chauffeurnet.pt)")  # fmt: skip
    pl.add_argument("--out", default="runs/eval/planner_eval.json")
    pl.add_argument("--figure", default=None,
                    help="a PNG of four frames with every method's chosen trajectory")  # fmt: skip
    tb = sub.add_parser("tables", help="train the variants, evaluate, write the paper's tables")
    tb.add_argument("--config", default="model_export/configs/cost.json")
    tb.add_argument("--runs", default="runs/tables")
    tb.add_argument(
        "--samples",
        action="append",
        default=[],
        metavar="N=DIR",
        help="a cost-data dir whose test split has N samples per window",
    )
    tb.add_argument(
        "--real",
        action="append",
        default=[],
        metavar="NAME=DIR",
        help="a cost-data dir of real logs (test split)",
    )
    tb.add_argument("--bc-config", default="model_export/configs/bc_vec.json",
                    help="the BC-Vec training config")  # fmt: skip
    tb.add_argument("--chauffeurnet", default=None,
                    help="a trained ChauffeurNet (raster) checkpoint for Table I")  # fmt: skip
    tb.add_argument("--doc", default="docs/results.md")
    return p


def main(argv: Sequence[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    if args.command == "planner":
        return _planner(args)
    if args.command == "tables":
        return _tables(args, argv)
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


def _planner(args: argparse.Namespace) -> int:
    import json
    from pathlib import Path

    from model_export.evaluate_planner import METHOD_LABELS, METRIC_KEYS, evaluate_methods

    methods = {"constant_velocity": ("constant_velocity", None), "handset": ("handset", None)}
    if args.bc:
        methods["bc"] = ("bc", args.bc)
    if args.chauffeurnet:
        methods["chauffeurnet"] = ("chauffeurnet", args.chauffeurnet)
    if args.riskmap and Path(args.riskmap).exists():
        methods["riskmap"] = ("riskmap", args.riskmap)
    res = evaluate_methods(args.data, args.split, methods, figure=args.figure)
    print(f"{'method':<30}" + "".join(f"{k:>14}" for k in METRIC_KEYS))
    for name, m in res.items():
        label = METHOD_LABELS.get(name, name)
        print(f"{label:<30}" + "".join(f"{m[k]:>14.4f}" for k in METRIC_KEYS))
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(res, indent=2) + "\n")
    print(f"riskmap-eval: wrote {args.out}" + (f" and {args.figure}" if args.figure else ""))
    return 0


def _tables(args: argparse.Namespace, argv: Sequence[str] | None) -> int:
    import json
    import shlex
    from pathlib import Path

    from model_export.evaluate_planner import (
        plot_tables,
        run_tables,
        tables_markdown,
        write_results_section,
    )

    base = json.loads(Path(args.config).read_text(encoding="utf-8"))
    samples = {int(k): v for k, v in (t.split("=", 1) for t in args.samples)}
    real = dict(t.split("=", 1) for t in args.real)
    bc_cfg = json.loads(Path(args.bc_config).read_text(encoding="utf-8"))
    doc = run_tables(base, args.runs, samples, real, f"{args.runs}/tables.json", bc_cfg,
                     args.chauffeurnet)  # fmt: skip
    command = "riskmap-eval " + shlex.join(list(argv) if argv is not None else sys.argv[1:])
    plot = plot_tables(doc, str(Path(args.doc).parent / "img" / "stage2_tables.png"))
    md = (
        tables_markdown(doc, command)
        + f"\n![Tables I-III]({Path(plot).relative_to(Path(args.doc).parent)})\n"
    )
    write_results_section(md, args.doc)
    print(md)
    return 0


if __name__ == "__main__":
    sys.exit(main())
