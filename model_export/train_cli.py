"""``riskmap-train``: training commands of the model package.

``riskmap-train predictor --config FILE [--out DIR] [--resume] [--max-steps N] [--epochs N]``
trains :class:`model_export.networks.Predictor` (:mod:`model_export.train_predictor`). The same
command runs data-parallel under ``torchrun --nproc_per_node=W -m model_export.train_cli ...``.

Stage 2: ``riskmap-train cost-data --config FILE`` precomputes lattice samples and measurements
(:mod:`model_export.cost_data`), ``riskmap-train cost --config FILE`` trains the risk heads
(:mod:`model_export.train_cost`), ``riskmap-train bc [--config FILE]`` the behaviour-cloning
baseline BC-Vec (:mod:`model_export.bc_vec`), ``riskmap-train chauffeurnet [--config FILE]``
its raster sibling ChauffeurNet (raster) (:mod:`model_export.chauffeurnet`).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from collections.abc import Sequence
from typing import Any


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="riskmap-train", description=__doc__.split("\n")[0])
    sub = p.add_subparsers(dest="command", required=True)
    pr = sub.add_parser("predictor", help="train the prediction network")
    pr.add_argument("--config", required=True, help="JSON config (model_export/configs/)")
    pr.add_argument("--out", default=None, help="output directory (default: the config's)")
    pr.add_argument("--resume", action="store_true", help="continue from OUT/last.pt")
    pr.add_argument("--max-steps", type=int, default=None, help="stop after N steps in all")
    pr.add_argument("--epochs", type=int, default=None, help="override the config's epochs")
    pr.add_argument("--no-progress", action="store_true", help="no progress bar")
    cd = sub.add_parser("cost-data", help="lattice samples + measurements for stage 2")
    cd.add_argument("--config", required=True, help="JSON config (model_export/configs/)")
    co = sub.add_parser("cost", help="train the risk heads by imitation (stage 2)")
    co.add_argument("--config", required=True, help="JSON config (model_export/configs/)")
    co.add_argument("--out", default=None, help="output directory (default: the config's)")
    co.add_argument("--no-progress", action="store_true")
    bc = sub.add_parser("bc", help="train the behaviour-cloning baseline (BC-Vec)")
    bc.add_argument("--config", default=None, help="JSON config (model_export/configs/bc_vec.json)")
    bc.add_argument("--data", default=None, help="cost-data dir (default: the config's)")
    bc.add_argument("--out", default=None, help="output directory (default: the config's)")
    bc.add_argument("--epochs", type=int, default=None, help="override the config's epochs")
    bc.add_argument("--no-progress", action="store_true")
    cn = sub.add_parser("chauffeurnet", help="train the raster baseline ChauffeurNet (raster)")
    cn.add_argument("--config", default=None,
                    help="JSON config (model_export/configs/chauffeurnet.json)")  # fmt: skip
    cn.add_argument("--data", default=None, help="cost-data dir (default: the config's)")
    cn.add_argument("--out", default=None, help="output directory (default: the config's)")
    cn.add_argument("--epochs", type=int, default=None, help="override the config's epochs")
    cn.add_argument("--max-train-windows", type=int, default=None, help="a seeded subset")
    cn.add_argument("--max-val-windows", type=int, default=None, help="a seeded subset")
    cn.add_argument("--threads", type=int, default=None, help="torch threads")
    cn.add_argument("--no-progress", action="store_true")
    return p


def _json(path: str) -> dict:
    from pathlib import Path

    return json.loads(Path(path).read_text(encoding="utf-8"))


def _config_with(args: argparse.Namespace, **overrides: Any) -> dict[str, Any]:
    """The ``--config`` JSON (empty without one) with the command line's options that were
    given (not None) on top, and ``progress`` off under ``--no-progress``."""
    data: dict[str, Any] = _json(args.config) if args.config else {}
    data.update({k: v for k, v in overrides.items() if v is not None})
    if args.no_progress:
        data["progress"] = False
    return data


def main(argv: Sequence[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    if args.command == "cost-data":
        from model_export.cost_data import CostDataConfig, build_cost_data

        manifest = build_cost_data(CostDataConfig(**_json(args.config)))
        print(json.dumps({"splits": manifest["splits"], "wall_time_s": manifest["wall_time_s"]}))
        return 0
    if args.command == "cost":
        from model_export.train_cost import cost_config_from_dict, train_cost

        data = _json(args.config)
        if args.out:
            data["out_dir"] = args.out
        if args.no_progress:
            data["progress"] = False
        summary = train_cost(cost_config_from_dict(data))
        print(json.dumps({k: summary[k] for k in ("best_val_ade", "best_epoch", "wall_time_s")}))
        return 0
    if args.command == "bc":
        from model_export.bc_vec import bc_config_from_dict, train_bc_vec

        data = _config_with(args, data_root=args.data, out_dir=args.out, epochs=args.epochs)
        summary = train_bc_vec(bc_config_from_dict(data))
        keys = ("best_val_ade", "best_val_min_ade", "best_epoch", "untrained_val_ade",
                "wall_time_s")  # fmt: skip
        print(json.dumps({k: summary[k] for k in keys}))
        return 0
    if args.command == "chauffeurnet":
        from model_export.chauffeurnet import chauffeurnet_config_from_dict, train_chauffeurnet

        data = _config_with(
            args, data_root=args.data, out_dir=args.out, epochs=args.epochs,
            max_train_windows=args.max_train_windows, max_val_windows=args.max_val_windows,
            threads=args.threads,
        )  # fmt: skip
        summary = train_chauffeurnet(chauffeurnet_config_from_dict(data))
        keys = ("best_val_ade", "best_val_min_ade", "best_epoch", "untrained_val_ade",
                "prepare_s", "train_s", "wall_time_s")  # fmt: skip
        print(json.dumps({k: summary[k] for k in keys}))
        return 0
    from model_export.train_predictor import ConfigError, load_config, train

    overrides = {"max_steps": args.max_steps, "epochs": args.epochs, "out_dir": args.out}
    if args.no_progress:
        overrides["progress"] = False
    try:
        cfg = load_config(args.config, **overrides)
    except ConfigError as exc:
        print(f"riskmap-train: bad config: {exc}", file=sys.stderr)
        return 2
    summary = train(cfg, resume=args.resume)
    if int(os.environ.get("RANK", "0")) == 0:
        keys = ("steps", "wall_time_s", "steps_per_s", "best_min_ade", "best_epoch")
        print(json.dumps({k: summary[k] for k in keys}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
