"""Evaluation of the stage-1 predictor against the constant-velocity Gaussian baseline.

``riskmap-eval predictor --checkpoint CKPT --data NAME=DIR[:SPLIT] ...`` (see
:mod:`model_export.eval_cli`) runs :func:`evaluate_datasets` over one split of each dataset
directory (``riskmap-data generate`` or ``riskmap-data convert`` output, layout in
``docs/data.md``) and writes ``predictor_eval.json`` and ``predictor_eval.csv``.

Metrics, over every agent row with at least one valid history step and one valid future step
(the padded rows and agents seen only in the future are left out):

- ``min_ade`` / ``min_fde``: minADE_k and minFDE_k (k = 6 most probable modes; the baseline has
  one), metres, FDE at the agent's last valid future step (:func:`model_export.losses.min_ade_fde`).
- ``miss_rate``: share of agents with minFDE_k > ``miss_threshold_m`` (2 m).
- ``nll``: negative log-likelihood of the true future under the whole mixture,
  ``-log sum_m p_m prod_t N(x_t | m, t)``, divided by the agent's number of valid steps
  (nats per point, per agent, then averaged over agents).
- ``coverage_2sigma``: share of all valid true points inside the 2-sigma ellipse (Mahalanobis
  distance <= 2) of the agent's best mode (least ADE); 1 - exp(-2) = 0.865 for a calibrated
  Gaussian.

The baseline, :func:`riskmap.prediction.constant_velocity_from_states` (the same code the
service uses as its fallback predictor), reads the last valid history row of each agent from the
stored network features, so both predictors see the same inputs.
"""

from __future__ import annotations

import csv
import json
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor

from model_export.data import WindowDataset, collate
from model_export.losses import gaussian_nll, min_ade_fde, mode_ade
from model_export.networks import INPUT_KEYS, Predictor, encoder_config_from_dict
from riskmap.context import HISTORY_T
from riskmap.prediction import constant_velocity_from_states

TARGET_KEYS = ("agent_future", "agent_future_mask")
METRICS = ("min_ade", "min_fde", "miss_rate", "nll", "coverage_2sigma")
COVERAGE_MAHA2 = 4.0  # 2 sigma
PredictFn = Callable[[dict[str, Tensor]], dict[str, Tensor]]


@dataclass(frozen=True)
class DatasetSpec:
    """One dataset to evaluate: a display name, its directory and split."""

    name: str
    root: Path
    split: str = "test"

    @classmethod
    def parse(cls, text: str) -> DatasetSpec:
        """``NAME=DIR`` or ``NAME=DIR:SPLIT`` (split defaults to ``test``)."""
        if "=" not in text:
            raise ValueError(f"--data {text!r}: expected NAME=DIR[:SPLIT]")
        name, rest = text.split("=", 1)
        split = "test"
        if ":" in rest and rest.rsplit(":", 1)[1] in ("train", "val", "test"):
            rest, split = rest.rsplit(":", 1)
        if not name or not rest:
            raise ValueError(f"--data {text!r}: expected NAME=DIR[:SPLIT]")
        return cls(name, Path(rest), split)


def load_predictor(path: Path | str) -> tuple[Predictor, dict[str, Any]]:
    """The :class:`Predictor` of a training checkpoint (``best.pt`` / ``last.pt``), in eval mode."""
    ckpt = torch.load(Path(path), map_location="cpu", weights_only=False)
    cfg = encoder_config_from_dict(ckpt["config"]["model"])
    model = Predictor(cfg)
    model.load_state_dict(ckpt["model"])
    model.eval()
    return model, ckpt


def last_states(agents: Tensor, mask: Tensor) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The last valid history row of every agent from the network features.

    Args:
        agents: (..., T, 6) [x, y, cos, sin, vx, vy] (m, m/s, ego frame) on ``HISTORY_T``.
        mask: (..., T) bool.

    Returns:
        current (..., 5) [x, y, yaw, vx, vy], tau (...,) s, has (...,) bool.
    """
    a = agents.detach().double().numpy()
    m = mask.detach().numpy().astype(bool)
    T = m.shape[-1]
    last = np.where(m.any(-1), T - 1 - np.argmax(m[..., ::-1], axis=-1), T - 1)
    row = np.take_along_axis(a, last[..., None, None], axis=-2)[..., 0, :]
    yaw = np.arctan2(row[..., 3], row[..., 2])
    current = np.stack((row[..., 0], row[..., 1], yaw, row[..., 4], row[..., 5]), axis=-1)
    tau = HISTORY_T[-T:][last]
    return current, tau, m.any(-1)


def constant_velocity_batch(batch: dict[str, Tensor]) -> dict[str, Tensor]:
    """The constant-velocity Gaussian baseline on a feature batch, in the network's layout.

    Returns ``mu`` / ``sigma`` (B, A, 1, 30, 2), ``rho`` (B, A, 1, 30), ``probs`` (B, A, 1).
    """
    agents, mask = batch["agents"], batch["agents_mask"]
    B, A = agents.shape[:2]
    current, tau, has = last_states(agents, mask)
    pred = constant_velocity_from_states(current.reshape(-1, 5), tau.reshape(-1), has.reshape(-1))

    def shaped(x: np.ndarray) -> Tensor:
        return torch.from_numpy(x.reshape(B, A, *x.shape[1:])).float()

    return {
        "mu": shaped(pred.mu),
        "sigma": shaped(pred.sigma),
        "rho": shaped(pred.rho),
        "probs": shaped(pred.probs),
    }


def batch_sums(
    pred: dict[str, Tensor], target: Tensor, fmask: Tensor, hmask: Tensor, miss_m: float
) -> dict[str, float]:
    """Metric sums of one batch: per-agent sums and the counts to divide by.

    Args:
        pred: ``mu`` / ``sigma`` (B, A, M, T, 2), ``rho`` (B, A, M, T), ``probs`` (B, A, M).
        target: (B, A, T, 2) metres; fmask (B, A, T) valid future steps; hmask (B, A, H) history.
    """
    mu, sigma, rho = pred["mu"].double(), pred["sigma"].double(), pred["rho"].double()
    probs = pred["probs"].double()
    target = target.double()
    fmask = fmask.bool()
    valid = fmask.any(-1) & hmask.bool().any(-1)  # (B, A)
    v = valid.double()
    ade, fde = min_ade_fde(mu, probs, target, fmask, k=6)
    nll_m = gaussian_nll(mu, sigma, rho, target, fmask)  # (B, A, M)
    mix = -torch.logsumexp(torch.log(probs.clamp_min(1e-12)) - nll_m, dim=-1)
    steps = fmask.double().sum(-1).clamp_min(1.0)
    best = mode_ade(mu, target, fmask).argmin(dim=-1)  # (B, A)
    idx = best[..., None, None, None].expand(*best.shape, 1, *mu.shape[-2:])
    mu_b = torch.gather(mu, 2, idx)[:, :, 0]
    sg_b = torch.gather(sigma, 2, idx)[:, :, 0]
    rho_b = torch.gather(rho, 2, idx[..., 0])[:, :, 0]
    z = (target - mu_b) / sg_b.clamp_min(1e-3)
    zx, zy = z[..., 0], z[..., 1]
    maha2 = (zx * zx + zy * zy - 2 * rho_b * zx * zy) / (1 - rho_b * rho_b).clamp_min(1e-4)
    inside = ((maha2 <= COVERAGE_MAHA2) & fmask & valid[..., None]).double().sum()
    return {
        "agents": float(v.sum()),
        "points": float((fmask & valid[..., None]).double().sum()),
        "min_ade": float((ade * v).sum()),
        "min_fde": float((fde * v).sum()),
        "miss_rate": float(((fde > miss_m).double() * v).sum()),
        "nll": float(torch.where(valid, mix / steps, 0.0).sum()),
        "coverage_2sigma": float(inside),
    }


def evaluate_split(
    predictors: dict[str, PredictFn],
    spec: DatasetSpec,
    batch_size: int = 256,
    max_windows: int | None = None,
    miss_threshold_m: float = 2.0,
    progress: bool = True,
) -> dict[str, dict[str, float]]:
    """Every predictor's metrics (module docstring) on one split: ``{predictor: {metric: x}}``."""
    from tqdm import tqdm

    ds = WindowDataset(spec.root, spec.split, (*INPUT_KEYS, *TARGET_KEYS))
    n = len(ds) if max_windows is None else min(len(ds), max_windows)
    if n == 0:
        raise ValueError(f"{spec.root} has no {spec.split} windows")
    # an even spread over the split when capped (shards are ordered by source)
    picks = np.unique(np.linspace(0, len(ds) - 1, n).round().astype(np.int64))
    sums: dict[str, dict[str, float]] = {k: {} for k in predictors}
    bar = tqdm(total=len(picks), desc=spec.name, disable=not progress, dynamic_ncols=True)
    with torch.inference_mode():
        for i in range(0, len(picks), batch_size):
            batch = collate(ds.__getitems__(picks[i : i + batch_size].tolist()))
            for name, fn in predictors.items():
                s = batch_sums(
                    fn(batch), batch["agent_future"], batch["agent_future_mask"],
                    batch["agents_mask"], miss_threshold_m,
                )  # fmt: skip
                for k, x in s.items():
                    sums[name][k] = sums[name].get(k, 0.0) + x
            bar.update(len(batch["ego"]))
    bar.close()
    out: dict[str, dict[str, float]] = {}
    for name, s in sums.items():
        a, p = max(s["agents"], 1.0), max(s["points"], 1.0)
        out[name] = {
            "windows": float(len(picks)),
            "agents": s["agents"],
            "min_ade": s["min_ade"] / a,
            "min_fde": s["min_fde"] / a,
            "miss_rate": s["miss_rate"] / a,
            "nll": s["nll"] / a,
            "coverage_2sigma": s["coverage_2sigma"] / p,
        }
    return out


def evaluate_datasets(
    checkpoint: Path | str,
    specs: Iterable[DatasetSpec],
    out_dir: Path | str,
    batch_size: int = 256,
    max_windows: int | None = None,
    progress: bool = True,
) -> dict[str, Any]:
    """Evaluate a checkpoint and the baseline on every dataset; write JSON + CSV; return the doc."""
    model, ckpt = load_predictor(checkpoint)
    predictors: dict[str, PredictFn] = {
        "riskmap": model,
        "constant_velocity": constant_velocity_batch,
    }
    t0 = time.perf_counter()
    results: dict[str, Any] = {}
    for spec in specs:
        results[spec.name] = {
            "root": str(spec.root),
            "split": spec.split,
            "metrics": evaluate_split(predictors, spec, batch_size, max_windows, progress=progress),
        }
    doc = {
        "checkpoint": str(checkpoint),
        "checkpoint_step": ckpt.get("step"),
        "checkpoint_val": ckpt.get("val"),
        "wall_time_s": round(time.perf_counter() - t0, 2),
        "datasets": results,
    }
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    (out / "predictor_eval.json").write_text(json.dumps(doc, indent=2) + "\n")
    with (out / "predictor_eval.csv").open("w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["dataset", "split", "predictor", "windows", "agents", *METRICS])
        for dname, r in results.items():
            for pname, m in r["metrics"].items():
                w.writerow(
                    [dname, r["split"], pname, int(m["windows"]), int(m["agents"])]
                    + [f"{m[k]:.4f}" for k in METRICS]
                )
    return doc


def format_table(doc: dict[str, Any]) -> str:
    """A fixed-width table of :func:`evaluate_datasets`'s result."""
    head = f"{'dataset':<14}{'predictor':<19}{'agents':>8}" + "".join(f"{k:>16}" for k in METRICS)
    lines = [head, "-" * len(head)]
    for dname, r in doc["datasets"].items():
        for pname, m in r["metrics"].items():
            lines.append(
                f"{dname:<14}{pname:<19}{int(m['agents']):>8}"
                + "".join(f"{m[k]:>16.4f}" for k in METRICS)
            )
    return "\n".join(lines)
