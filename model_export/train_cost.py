"""Stage-2 training (paper III-F): the risk heads by imitating the ego's demonstration.

``riskmap-train cost --config FILE`` runs :func:`train_cost` on the data of
``riskmap-train cost-data`` (:mod:`model_export.cost_data`): the stage-1 predictor is frozen (its
context features and the collision probabilities under its predictions are precomputed), so an
epoch is a pass of a small MLP over the stored measurements. Windows without a selectable
sample are left out of training (counted in the summary).

Validation after every epoch: the losses and the open-loop ADE of the selected sample (least
cost among the selectable ones) against the demonstration. Files in ``out_dir``: ``best.pt``
(least val ADE: heads' state dict + configs), ``metrics.csv``, ``curves.png``, ``summary.json``.
The behaviour-cloning baseline (``riskmap-train bc``, :func:`train_bc`) is BC-Vec
(:mod:`model_export.bc_vec`).
"""

from __future__ import annotations

import csv
import dataclasses
import json
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor, nn

from model_export.cost_data import load_split
from model_export.cost_model import (
    LOSS_TERMS,
    HeadConfig,
    LossConfig,
    RiskHeads,
    imitation_losses,
    sample_distance,
    torch_cost,
)
from riskmap.situation import LEGACY_HEAD_STATE

TRAIN_KEYS = ("meas", "valid", "xy", "demo_meas", "demo_xy", "demo_speed", "context", "state")


@dataclass(frozen=True)
class CostTrainConfig:
    data_root: str = "data/cost"
    out_dir: str = "runs/cost"
    epochs: int = 25
    batch_size: int = 128
    lr: float = 1e-3
    weight_decay: float = 1e-4
    seed: int = 0
    threads: int = 2
    head: HeadConfig = field(default_factory=HeadConfig)
    loss: LossConfig = field(default_factory=LossConfig)
    progress: bool = True

    def to_dict(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        d["loss"]["terms"] = list(self.loss.terms)
        return d


def cost_config_from_dict(data: dict[str, Any]) -> CostTrainConfig:
    """A :class:`CostTrainConfig` from JSON (``head`` and ``loss`` sub-objects)."""
    data = dict(data)
    head = HeadConfig(**data.pop("head", {}))
    loss_d = dict(data.pop("loss", {}))
    if "terms" in loss_d:
        loss_d["terms"] = tuple(loss_d["terms"])
    known = {f.name for f in dataclasses.fields(CostTrainConfig)}
    unknown = set(data) - known
    if unknown:
        raise ValueError(f"unknown config keys {sorted(unknown)}")
    return CostTrainConfig(**data, head=head, loss=LossConfig(**loss_d))


def to_tensors(arrays: dict[str, np.ndarray], keys: tuple[str, ...]) -> dict[str, Tensor]:
    return {k: torch.from_numpy(np.ascontiguousarray(arrays[k])) for k in keys}


def selectable(arrays: dict[str, np.ndarray]) -> np.ndarray:
    """(W,) windows to imitate: at least one selectable sample, and a demonstration that keeps
    the planner's hard constraints (SUMO's drivers sometimes cross a stop line on red; the
    planner may not, so such a demo cannot be imitated)."""
    keep = arrays["valid"].any(axis=1)
    if "demo_crosses_red" in arrays:
        keep &= ~arrays["demo_crosses_red"].astype(bool)
    return keep


def batch_terms(
    heads: RiskHeads, b: dict[str, Tensor], loss_cfg: LossConfig
) -> tuple[dict[str, Tensor], Tensor]:
    """Losses of a batch and the sample costs (B, S)."""
    params = heads(b["context"], b["state"])
    form = heads.cfg.form
    in_cost = params
    if loss_cfg.v_bar_regression_only:
        in_cost = {**params, "v_bar": params["v_bar"].detach()}
    cost = torch_cost(b["meas"], in_cost, form)["cost"]
    demo_cost = torch_cost(b["demo_meas"][:, None], in_cost, form)["cost"][:, 0]
    dist = sample_distance(b["xy"], b["demo_xy"])
    losses = imitation_losses(
        cost, demo_cost, dist, b["valid"], params["v_bar"], b["demo_speed"], loss_cfg
    )
    return losses, cost


def selected_ade(cost: Tensor, b: dict[str, Tensor]) -> Tensor:
    """ADE (B,) of the least-cost selectable sample against the demo."""
    c = torch.where(b["valid"], cost, torch.inf)
    idx = torch.argmin(c, dim=1)
    dist = sample_distance(b["xy"], b["demo_xy"])
    return torch.gather(dist, 1, idx[:, None])[:, 0]


def _plot(rows: list[dict[str, Any]], path: Path, keys: tuple[str, ...]) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(keys), figsize=(4 * len(keys), 3))
    for ax, k in zip(np.atleast_1d(axes), keys, strict=True):
        ax.plot([r["epoch"] for r in rows], [r[k] for r in rows], marker=".")
        ax.set_title(k)
        ax.set_xlabel("epoch")
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


def _write_csv(rows: list[dict[str, Any]], path: Path) -> None:
    with path.open("w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)


def train_cost(cfg: CostTrainConfig) -> dict[str, Any]:
    """Train the risk heads (module docstring); returns the summary."""
    from tqdm import tqdm

    torch.manual_seed(cfg.seed)
    torch.set_num_threads(cfg.threads)
    out = Path(cfg.out_dir)
    out.mkdir(parents=True, exist_ok=True)
    tr_np, va_np = load_split(cfg.data_root, "train"), load_split(cfg.data_root, "val")
    keep_tr, keep_va = selectable(tr_np), selectable(va_np)
    tr = to_tensors({k: v[keep_tr] for k, v in tr_np.items()}, TRAIN_KEYS)
    va = to_tensors({k: v[keep_va] for k, v in va_np.items()}, TRAIN_KEYS)
    heads = RiskHeads(dataclasses.replace(cfg.head, context_dim=tr["context"].shape[1]))
    opt = torch.optim.AdamW(heads.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    n = len(tr["context"])
    rows: list[dict[str, Any]] = []
    best, best_epoch = float("inf"), -1
    t0 = time.perf_counter()
    gen = torch.Generator().manual_seed(cfg.seed)
    bar = tqdm(range(cfg.epochs), desc="cost", disable=not cfg.progress)
    for epoch in bar:
        heads.train()
        perm = torch.randperm(n, generator=gen)
        sums = dict.fromkeys(("loss", *LOSS_TERMS), 0.0)
        for i in range(0, n, cfg.batch_size):
            b = {k: v[perm[i : i + cfg.batch_size]] for k, v in tr.items()}
            losses, _ = batch_terms(heads, b, cfg.loss)
            opt.zero_grad(set_to_none=True)
            losses["loss"].backward()
            nn.utils.clip_grad_norm_(heads.parameters(), 5.0)
            opt.step()
            for k in sums:
                sums[k] += float(losses[k].detach()) * len(b["context"])
        heads.eval()
        with torch.no_grad():
            v_losses, v_cost = batch_terms(heads, va, cfg.loss)
            v_ade = float(selected_ade(v_cost, va).mean())
        row = {"epoch": epoch, "time_s": round(time.perf_counter() - t0, 2)}
        row.update({f"train_{k}": v / n for k, v in sums.items()})
        row.update({f"val_{k}": float(v_losses[k]) for k in ("loss", *LOSS_TERMS)})
        row["val_ade"] = v_ade
        rows.append(row)
        bar.set_postfix(loss=f"{row['train_loss']:.3f}", val_ade=f"{v_ade:.3f}")
        if v_ade < best:
            best, best_epoch = v_ade, epoch
            torch.save(
                {"heads": heads.state_dict(), "head_config": dataclasses.asdict(heads.cfg),
                 "config": cfg.to_dict(), "epoch": epoch, "val_ade": v_ade},
                out / "best.pt",
            )  # fmt: skip
    _write_csv(rows, out / "metrics.csv")
    _plot(rows, out / "curves.png", ("train_loss", "val_loss", "val_ade"))
    summary = {
        "best_val_ade": best,
        "best_epoch": best_epoch,
        "epochs": cfg.epochs,
        "train_windows": int(keep_tr.sum()),
        "train_windows_without_selectable_sample": int((~keep_tr).sum()),
        "val_windows": int(keep_va.sum()),
        "wall_time_s": round(time.perf_counter() - t0, 2),
        "config": cfg.to_dict(),
    }
    (out / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    return summary


def load_heads_checkpoint(path: Path | str) -> tuple[RiskHeads, dict[str, Any]]:
    """The eval-mode :class:`RiskHeads` of a ``best.pt`` (or an exported ``risk_heads.pt``) and
    the checkpoint dict."""
    ckpt = torch.load(Path(path), map_location="cpu", weights_only=False)
    cfg = dict(ckpt["head_config"])
    cfg.setdefault("state_features", LEGACY_HEAD_STATE)  # trained before the features
    heads = RiskHeads(HeadConfig(**cfg))
    heads.load_state_dict(ckpt["heads"])
    return heads.eval(), ckpt


def load_heads(path: Path | str) -> RiskHeads:
    """The eval-mode :class:`RiskHeads` of a ``best.pt``."""
    return load_heads_checkpoint(path)[0]


# ---------------------------------------------------------------------------------------------
# Behaviour cloning baseline: BC-Vec (model_export/bc_vec.py); the MLP of before stays loadable
# ---------------------------------------------------------------------------------------------
class BCPlanner(nn.Module):
    """The first BC baseline (before issue 16), kept to load its checkpoints: an MLP from the
    stage-1 context feature and [speed, speed limit] to 30 free positions (L1). It did not learn
    (test ADE 1.123 m against constant velocity's 1.134, jerk 117 m/s^3); BC-Vec replaces it."""

    def __init__(self, context_dim: int = 192, hidden: int = 256) -> None:
        super().__init__()
        self.net = nn.Sequential(
            nn.Linear(context_dim + 2, hidden), nn.ReLU(),
            nn.Linear(hidden, hidden), nn.ReLU(),
            nn.Linear(hidden, 60),
        )  # fmt: skip

    def forward(self, context: Tensor, state: Tensor) -> Tensor:
        """(B, D), (B, F) (speed and speed limit first, m/s; only those two are read) ->
        (B, 30, 2) positions, m, ego frame."""
        x = torch.cat((context, state[:, :2] / torch.tensor([15.0, 20.0])), dim=-1)
        return self.net(x).reshape(-1, 30, 2) * 10.0


def train_bc(
    data_root: str,
    out_dir: str,
    epochs: int | None = None,
    config: dict[str, Any] | None = None,
    progress: bool = False,
) -> dict[str, Any]:
    """Train the BC-Vec baseline (:func:`model_export.bc_vec.train_bc_vec`) on ``data_root``'s
    train / val splits into ``out_dir/bc.pt``; ``config`` is a ``riskmap-train bc`` JSON dict
    (default: :class:`model_export.bc_vec.BCVecTrainConfig`'s defaults, those of
    ``model_export/configs/bc_vec.json``). Returns the summary (``best_val_ade``, ...)."""
    from model_export.bc_vec import bc_config_from_dict, train_bc_vec

    d = {**(config or {}), "data_root": data_root, "out_dir": out_dir, "progress": progress}
    if epochs is not None:
        d["epochs"] = epochs
    d.pop("figure", None)
    return train_bc_vec(bc_config_from_dict(d))


def load_bc(path: Path | str) -> nn.Module:
    """The eval-mode baseline of a ``bc.pt``: a :class:`model_export.bc_vec.BCVec` (checkpoints
    with ``kind == "bc_vec"``) or the old :class:`BCPlanner`."""
    ckpt = torch.load(Path(path), map_location="cpu", weights_only=False)
    if ckpt.get("kind") == "bc_vec":
        from model_export.bc_vec import load_bc_vec

        return load_bc_vec(ckpt)
    state = ckpt["model"]
    model = BCPlanner(state["net.0.weight"].shape[1] - 2)
    model.load_state_dict(state)
    return model.eval()
