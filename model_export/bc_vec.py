"""BC-Vec: the behaviour-cloning baseline of Table I (ChauffeurNet-Vec in the paper's comparison).

A vectorised imitation planner on the windows of ``riskmap-train cost-data``: it reads what the
risk heads read (the frozen stage-1 context feature and the ego's situation features) plus the
route centrelines, and outputs ``K`` trajectories with a selection score each. The plan is the
top-scored mode, taken as it comes out of the network (no smoothing afterwards).

Inputs (one window; every array in the ego frame at ``t = 0``: x forward, y left, metres, m/s):

- ``context`` (D,): the stage-1 ego token after attention (D = 192), standardised with the
  training split's mean and standard deviation (stored in the model).
- ``state`` (F,): :data:`riskmap.situation.HEAD_STATE_FEATURES` (speed, speed limit,
  acceleration, lead gap, lead speed, stop gap, curve speed; m/s, m/s^2, m), scaled by
  :data:`riskmap.situation.HEAD_STATE_SCALES`.
- the routes ``(R, P, 2)`` with ``route_mask`` (R,): each centreline resampled by
  :func:`route_ahead` at ``route_points`` arc lengths ``0, step, 2 step, ...`` (12 x 2.5 m) from
  the point nearest the ego, never beyond :data:`ROUTE_REACH_M` (the lines' ends leak the
  logged future).
  A point MLP per route, max-pooled over the valid routes (the vectorised map encoding), and
  the first route's (the line the situation features are measured on) embedding on its own.

Output parameterisation (smooth by construction): mode ``k``'s positions at ``t = 0.1 ... 3.0 s``
are ``x(t) = v0 t + a0 t^2 / 2 + sum_j c_kj tau^j``, ``y(t) = sum_j d_kj tau^j`` with
``tau = t / 3 s`` and ``j = 2 .. degree``: anchored at the ego's current position (0, 0),
heading (+x) and speed ``v0``, starting from the constant-acceleration extrapolation of the
measured ``a0`` (constant velocity when ``accel`` is not among the inputs); the network
outputs the coefficients ``c, d`` (metres). Its jerk is the third derivative of a polynomial of
degree ``degree`` (about ``60 d_5 / 27`` m/s^3 at 3 s for the top coefficient), not the third
difference of 30 free points.

Training (paper's comparison): winner-takes-all regression (the mode of least ADE to the
demonstration is pulled towards it, loss = its ADE in metres) plus the cross-entropy of the
selection scores towards that mode; optionally the perturbed-history context feature
(``context_perturbed``) for a share of the windows (ChauffeurNet's perturbation). AdamW, cosine
learning rate with warm-up, validation each epoch (losses, ADE of the top-scored mode, minADE
over the modes), ``bc.pt`` at the least validation ADE, ``metrics.csv``, ``metrics.json``,
``summary.json``, ``curves.png`` in ``out_dir``.

Command: ``riskmap-train bc --config model_export/configs/bc_vec.json``.
"""

from __future__ import annotations

import csv
import dataclasses
import json
import math
import time
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor, nn

from riskmap.situation import HEAD_STATE_FEATURES, HEAD_STATE_SCALE

HORIZON = 30  # steps of 0.1 s
DT = 0.1
# Every route line of a window reaches at least this far ahead of the ego, whatever the ego
# does next: riskmap.extract cuts each line at the ego's logged 3-s travel + route_margin_m
# (30 m). Beyond it the line's end says how far the ego drove (on data/cost the length ahead
# minus 30 m matches the logged travel with correlation 0.9999), so BC-Vec reads routes only
# within this reach.
ROUTE_REACH_M = 30.0
INPUT_KEYS = ("context", "state", "routes", "route_mask")
TRAIN_KEYS = (*INPUT_KEYS, "context_perturbed", "demo_xy")


# ---------------------------------------------------------------------------------------------
# Route features (numpy, vectorised)
# ---------------------------------------------------------------------------------------------
def route_ahead(
    routes: np.ndarray, route_mask: np.ndarray, points: int, step_m: float
) -> tuple[np.ndarray, np.ndarray]:
    """Each route resampled ahead of the ego.

    Args:
        routes: (..., R, P, 2) centrelines, ego frame, metres (P >= 2).
        route_mask: (..., R) bool, a real route.
        points, step_m: sample ``points`` arc lengths ``0, step_m, ...`` metres from the point of
            the line nearest the ego's origin.

    Returns:
        ``pts`` (..., R, points, 2) float32 metres (zero for padded routes) and ``inside``
        (..., R, points) bool: the arc length lies on the line (beyond its end the last segment
        is extended); False for padded routes.
    """
    r = np.asarray(routes, dtype=np.float64)
    seg = np.diff(r, axis=-2)  # (..., R, P-1, 2)
    seg_len = np.linalg.norm(seg, axis=-1)
    safe = np.maximum(seg_len, 1e-6)
    cum = np.concatenate((np.zeros_like(seg_len[..., :1]), np.cumsum(seg_len, axis=-1)), -1)
    # the point of each segment nearest the origin
    u = np.clip(-(r[..., :-1, :] * seg).sum(-1) / safe**2, 0.0, 1.0)  # (..., R, P-1)
    near = r[..., :-1, :] + u[..., None] * seg
    k0 = np.argmin(np.linalg.norm(near, axis=-1), axis=-1)[..., None]  # (..., R, 1)
    s0 = np.take_along_axis(cum[..., :-1], k0, -1) + np.take_along_axis(
        u * seg_len, k0, -1
    )  # (..., R, 1)
    q = s0 + step_m * np.arange(points)  # (..., R, Q)
    k = (cum[..., None, :] <= q[..., :, None]).sum(-1) - 1  # (..., R, Q)
    k = np.clip(k, 0, seg.shape[-2] - 1)
    frac = (q - np.take_along_axis(cum, k, -1)) / np.take_along_axis(safe, k, -1)
    start = np.take_along_axis(r[..., :-1, :], k[..., None], -2)
    d = np.take_along_axis(seg, k[..., None], -2)
    pts = start + frac[..., None] * d
    inside = q <= cum[..., -1:] + 1e-6
    valid = np.asarray(route_mask, dtype=bool)[..., None]
    return np.where(valid[..., None], pts, 0.0).astype(np.float32), inside & valid


# ---------------------------------------------------------------------------------------------
# The model
# ---------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class BCVecConfig:
    """Architecture of :class:`BCVec` (see the module docstring)."""

    context_dim: int = 192
    state_features: tuple[str, ...] = HEAD_STATE_FEATURES
    route_points: int = 12
    route_step_m: float = 2.5  # route_points x route_step_m <= ROUTE_REACH_M
    route_scale_m: float = 20.0  # route coordinates are divided by this
    route_dim: int = 64
    hidden: int = 256
    modes: int = 6
    degree: int = 5  # polynomial degree of the offsets (basis tau^2 .. tau^degree)
    coef_scale_m: float = 5.0  # the head's outputs are multiplied by this (metres)
    dropout: float = 0.1
    use_routes: bool = True  # False: no route input (an ablation)
    use_context: bool = True  # False: no stage-1 context feature (an ablation)

    def __post_init__(self) -> None:
        unknown = [f for f in self.state_features if f not in HEAD_STATE_SCALE]
        if unknown or "speed" not in self.state_features:
            raise ValueError(
                f"state_features must name {list(HEAD_STATE_FEATURES)} (speed among them), "
                f"got {list(self.state_features)}"
            )
        if (self.route_points - 1) * self.route_step_m >= ROUTE_REACH_M:
            raise ValueError(
                f"routes are read up to {ROUTE_REACH_M:g} m ahead (ROUTE_REACH_M: farther the "
                f"line's end leaks the logged future), got {self.route_points} points every "
                f"{self.route_step_m:g} m"
            )
        if self.degree < 2 or self.modes < 1:
            raise ValueError("degree >= 2 and modes >= 1")


def time_basis(degree: int, horizon: int = HORIZON, dt: float = DT) -> Tensor:
    """(horizon, degree - 1) float32: ``tau^j`` for ``j = 2 .. degree`` at ``t = dt ... horizon
    dt``, ``tau = t / (horizon dt)``."""
    tau = torch.arange(1, horizon + 1, dtype=torch.float64) / horizon
    return torch.stack([tau**j for j in range(2, degree + 1)], dim=-1).float()


class BCVec(nn.Module):
    """K-mode trajectory planner (module docstring); 0.18 M parameters at the defaults."""

    def __init__(self, cfg: BCVecConfig) -> None:
        super().__init__()
        self.cfg = cfg
        Q, nb = cfg.route_points, cfg.degree - 1
        self.register_buffer("ctx_mean", torch.zeros(cfg.context_dim))
        self.register_buffer("ctx_std", torch.ones(cfg.context_dim))
        self.register_buffer(
            "state_scale", torch.tensor([HEAD_STATE_SCALE[f] for f in cfg.state_features])
        )
        self.register_buffer("basis", time_basis(cfg.degree))
        t = torch.arange(1, HORIZON + 1, dtype=torch.float32) * DT
        self.register_buffer("t", t)
        self.i_speed = cfg.state_features.index("speed")
        # without the acceleration among the inputs the offsets start from constant velocity
        self.i_accel = cfg.state_features.index("accel") if "accel" in cfg.state_features else -1
        self.route_mlp = nn.Sequential(
            nn.Linear(2 * Q, 128), nn.GELU(), nn.Linear(128, cfg.route_dim), nn.GELU()
        )
        width = cfg.context_dim + len(cfg.state_features) + 2 * cfg.route_dim
        self.trunk = nn.Sequential(
            nn.Linear(width, cfg.hidden), nn.GELU(), nn.Dropout(cfg.dropout),
            nn.Linear(cfg.hidden, cfg.hidden), nn.GELU(), nn.Dropout(cfg.dropout),
        )  # fmt: skip
        self.coef = nn.Linear(cfg.hidden, cfg.modes * 2 * nb)
        self.score = nn.Linear(cfg.hidden, cfg.modes)
        nn.init.normal_(self.coef.weight, std=0.01)
        nn.init.zeros_(self.coef.bias)

    def set_context_stats(self, context: Tensor) -> None:
        """Standardise the context feature with these (N, D) training windows."""
        self.ctx_mean.copy_(context.mean(0))
        self.ctx_std.copy_(context.std(0).clamp_min(1e-3))

    def forward(
        self, context: Tensor, state: Tensor, route_pts: Tensor, route_valid: Tensor
    ) -> dict[str, Tensor]:
        """Plans of a batch.

        Args:
            context: (B, D) stage-1 context feature.
            state: (B, F) the situation features of ``cfg.state_features`` (unscaled: m/s,
                m/s^2, m).
            route_pts: (B, R, Q, 2) :func:`route_ahead` points, metres, ego frame.
            route_valid: (B, R) bool, a real route.

        Returns:
            ``xy`` (B, K, 30, 2) metres, ego frame, at t = 0.1 ... 3.0 s; ``logits`` (B, K)
            selection scores; ``coef`` (B, K, 2, degree - 1) the polynomial coefficients (m).
        """
        B = context.shape[0]
        cfg = self.cfg
        ctx = (context - self.ctx_mean) / self.ctx_std
        if not cfg.use_context:
            ctx = torch.zeros_like(ctx)
        st = state / self.state_scale
        # within ROUTE_REACH_M every point lies on its line (model_inputs warns otherwise)
        rin = route_pts.flatten(-2) / cfg.route_scale_m  # (B, R, 2Q)
        valid = route_valid if cfg.use_routes else torch.zeros_like(route_valid)
        emb = self.route_mlp(rin) * valid[..., None].float()  # (B, R, E)
        pooled = emb.masked_fill(~valid[..., None], -1e4).max(dim=1).values
        pooled = torch.where(valid.any(1, keepdim=True), pooled, torch.zeros_like(pooled))
        h = self.trunk(torch.cat((ctx, st, emb[:, 0], pooled), dim=-1))
        coef = self.coef(h).reshape(B, cfg.modes, 2, -1) * cfg.coef_scale_m
        offset = torch.einsum("tj,bkcj->bktc", self.basis, coef)  # (B, K, 30, 2)
        v0 = state[:, self.i_speed]
        a0 = state[:, self.i_accel] if self.i_accel >= 0 else torch.zeros_like(v0)
        x_prior = v0[:, None] * self.t + 0.5 * a0[:, None] * self.t**2  # (B, 30)
        prior = torch.stack((x_prior, torch.zeros_like(x_prior)), dim=-1)[:, None]
        return {"xy": prior + offset, "logits": self.score(h), "coef": coef}


def model_inputs(arrays: dict[str, np.ndarray], cfg: BCVecConfig) -> dict[str, Tensor]:
    """Tensors of :meth:`BCVec.forward` from a cost-data split (numpy arrays of
    :data:`model_export.cost_data.SHAPES`; ``state`` must hold ``cfg.state_features`` in the
    order of :data:`HEAD_STATE_FEATURES`)."""
    idx = [HEAD_STATE_FEATURES.index(f) for f in cfg.state_features]
    if arrays["state"].shape[1] != len(HEAD_STATE_FEATURES):
        raise ValueError(
            f"state must hold {list(HEAD_STATE_FEATURES)} (data of riskmap-train cost-data after "
            f"issue 18), got {arrays['state'].shape[1]} columns"
        )
    pts, inside = route_ahead(
        arrays["routes"], arrays["route_mask"], cfg.route_points, cfg.route_step_m
    )
    short = (~inside & np.asarray(arrays["route_mask"], bool)[..., None]).any(-1)
    if short.any():
        import warnings

        warnings.warn(
            f"{int(short.sum())} route lines end within {cfg.route_points * cfg.route_step_m:g} "
            "m of the ego (their last segment is extended)",
            stacklevel=2,
        )
    return {
        "context": torch.from_numpy(np.ascontiguousarray(arrays["context"], dtype=np.float32)),
        "state": torch.from_numpy(np.ascontiguousarray(arrays["state"][:, idx], np.float32)),
        "route_pts": torch.from_numpy(pts),
        "route_valid": torch.from_numpy(np.asarray(arrays["route_mask"], dtype=bool)),
    }


def _forward(
    model: BCVec, x: dict[str, Tensor], context: Tensor | None = None
) -> dict[str, Tensor]:
    return model(
        x["context"] if context is None else context, x["state"], x["route_pts"],
        x["route_valid"],
    )  # fmt: skip


@torch.no_grad()
def plan(model: BCVec, arrays: dict[str, np.ndarray], batch: int = 1024) -> dict[str, np.ndarray]:
    """The top-scored mode of every window of a split: ``xy`` (W, 30, 2) float64 metres (ego
    frame), ``modes`` (W, K, 30, 2), ``probs`` (W, K)."""
    model.eval()
    x = model_inputs(arrays, model.cfg)
    xs, ps = [], []
    for i in range(0, len(x["context"]), batch):
        out = _forward(model, {k: v[i : i + batch] for k, v in x.items()})
        xs.append(out["xy"])
        ps.append(out["logits"].softmax(-1))
    modes, probs = torch.cat(xs), torch.cat(ps)
    top = probs.argmax(-1)
    xy = modes[torch.arange(len(top)), top]
    return {"xy": xy.double().numpy(), "modes": modes.numpy(), "probs": probs.numpy()}


# ---------------------------------------------------------------------------------------------
# Losses and training
# ---------------------------------------------------------------------------------------------
def wta_losses(out: dict[str, Tensor], demo_xy: Tensor, score_weight: float) -> dict[str, Tensor]:
    """Winner-takes-all regression + score cross-entropy.

    ``out`` of :meth:`BCVec.forward`; ``demo_xy`` (B, 30, 2) metres. Returns scalars ``loss``,
    ``reg`` (ADE of the best mode, m), ``ce`` (nats) and per-window ``ade_top`` (B,) (ADE of the
    top-scored mode) and ``ade_min`` (B,) (of the best mode).
    """
    dist = torch.linalg.vector_norm(out["xy"] - demo_xy[:, None], dim=-1).mean(-1)  # (B, K)
    best = dist.argmin(-1)
    reg = dist.gather(1, best[:, None])[:, 0]
    ce = nn.functional.cross_entropy(out["logits"], best)
    top = out["logits"].argmax(-1)
    ade_top = dist.gather(1, top[:, None])[:, 0].detach()
    loss = reg.mean() + score_weight * ce
    return {"loss": loss, "reg": reg.mean(), "ce": ce, "ade_top": ade_top,
            "ade_min": reg.detach()}  # fmt: skip


@dataclass(frozen=True)
class BCVecTrainConfig:
    """``riskmap-train bc`` (JSON: ``model_export/configs/bc_vec.json``; ``model`` sub-object)."""

    data_root: str = "data/cost"
    out_dir: str = "runs/bc"
    epochs: int = 60
    batch_size: int = 128
    lr: float = 2e-3
    weight_decay: float = 1e-4
    warmup_epochs: int = 2
    score_weight: float = 0.5
    perturb: float = 0.5  # share of windows using context_perturbed
    seed: int = 0
    threads: int = 1
    figure: str | None = None  # a copy of curves.png (e.g. docs/img/bc_vec_curves.png)
    progress: bool = True
    model: BCVecConfig = field(default_factory=BCVecConfig)

    def to_dict(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        d["model"]["state_features"] = list(self.model.state_features)
        return d


def bc_config_from_dict(data: dict[str, Any]) -> BCVecTrainConfig:
    """A :class:`BCVecTrainConfig` from JSON; unknown keys raise ``ValueError``."""
    data = dict(data)
    m = dict(data.pop("model", {}))
    if "state_features" in m:
        m["state_features"] = tuple(m["state_features"])
    for cls, d in ((BCVecTrainConfig, data), (BCVecConfig, m)):
        unknown = set(d) - {f.name for f in dataclasses.fields(cls)}
        if unknown:
            raise ValueError(f"unknown {cls.__name__} keys {sorted(unknown)}")
    return BCVecTrainConfig(**data, model=BCVecConfig(**m))


def load_arrays(root: str | Path, split: str, keys: tuple[str, ...] = TRAIN_KEYS) -> dict:
    """Only ``keys`` of a cost-data split, read into memory (the big lattice arrays stay on
    disk)."""
    with np.load(Path(root) / f"{split}.npz") as z:
        return {k: np.array(z[k]) for k in keys if k in z.files}


def evaluate(
    model: BCVec, x: dict[str, Tensor], demo: Tensor, score_weight: float, batch: int = 1024
) -> dict[str, float]:
    """Mean ``loss``, ``reg``, ``ce``, ``ade`` (top-scored mode), ``min_ade`` and ``jerk``
    (m/s^3, :func:`riskmap.metrics.jerk_from_positions` of the top-scored mode, the metric of
    Table I) on a split."""
    model.eval()
    n = len(demo)
    with torch.no_grad():
        return wta_eval(
            (
                (_forward(model, {k: v[i : i + batch] for k, v in x.items()}), demo[i : i + batch])
                for i in range(0, n, batch)
            ),
            n,
            score_weight,
        )


def wta_eval(
    batches: Iterable[tuple[dict[str, Tensor], Tensor]], n: int, score_weight: float
) -> dict[str, float]:
    """Mean ``loss``, ``reg``, ``ce``, ``ade`` (top-scored mode), ``min_ade`` and ``jerk``
    (m/s^3, :func:`riskmap.metrics.jerk_from_positions` of the top-scored mode) over ``n``
    windows given as batches of (a multi-modal network's output, the demonstrations (B, 30, 2)
    m): the evaluation of BC-Vec and ChauffeurNet (raster) alike."""
    from riskmap.metrics import jerk_from_positions

    sums = dict.fromkeys(("loss", "reg", "ce", "ade", "min_ade", "jerk"), 0.0)
    for out, demo in batches:
        ls = wta_losses(out, demo, score_weight)
        m = len(demo)
        for k in ("loss", "reg", "ce"):
            sums[k] += float(ls[k]) * m
        sums["ade"] += float(ls["ade_top"].sum())
        sums["min_ade"] += float(ls["ade_min"].sum())
        top = out["xy"][torch.arange(m), out["logits"].argmax(-1)].double().numpy()
        sums["jerk"] += float(jerk_from_positions(top).mean(-1).sum())
    return {k: v / n for k, v in sums.items()}


def warmup_cosine(step: int, lr: float, warm: int, total: int) -> float:
    """The learning rate at optimiser step ``step``: linear warm-up over ``warm`` steps to
    ``lr``, then a cosine to 0 at ``total``."""
    if step < warm:
        return lr * (step + 1) / warm
    return lr * 0.5 * (1 + math.cos(math.pi * (step - warm) / max(1, total - warm)))


def optimizer_step(model: nn.Module, opt: torch.optim.Optimizer, loss: Tensor, lr: float) -> None:
    """One AdamW step of the imitation baselines at learning rate ``lr``, gradients clipped to
    norm 5."""
    for g in opt.param_groups:
        g["lr"] = lr
    opt.zero_grad(set_to_none=True)
    loss.backward()
    nn.utils.clip_grad_norm_(model.parameters(), 5.0)
    opt.step()


def epoch_row(
    epoch: int, time_s: float, train_loss: float, train_reg: float, v: dict[str, float]
) -> dict[str, Any]:
    """One row of ``metrics.csv``: the epoch, the train losses and :func:`wta_eval` on val."""
    return {"epoch": epoch, "time_s": round(time_s, 2),
            "train_loss": train_loss, "train_reg": train_reg,
            "val_loss": v["loss"], "val_reg": v["reg"], "val_ce": v["ce"],
            "val_ade": v["ade"], "val_min_ade": v["min_ade"], "val_jerk": v["jerk"]}  # fmt: skip


def fit(
    cfg: BCVecTrainConfig,
    train: dict[str, np.ndarray],
    val: dict[str, np.ndarray],
    out_dir: Path | None = None,
) -> tuple[BCVec, list[dict[str, Any]]]:
    """Train a :class:`BCVec` on in-memory splits (:data:`TRAIN_KEYS` arrays); returns the model
    of the best validation ADE and one row per epoch (row ``epoch = 0`` is the untrained model).
    With ``out_dir``, saves ``bc.pt`` at each new best."""
    torch.manual_seed(cfg.seed)
    mcfg = dataclasses.replace(cfg.model, context_dim=int(train["context"].shape[1]))
    model = BCVec(mcfg)
    xt, xv = model_inputs(train, mcfg), model_inputs(val, mcfg)
    model.set_context_stats(xt["context"])
    ctx_p = torch.from_numpy(np.ascontiguousarray(train["context_perturbed"], np.float32))
    dt_, dv = (
        torch.from_numpy(np.ascontiguousarray(a["demo_xy"], np.float32)) for a in (train, val)
    )
    opt = torch.optim.AdamW(model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    n = len(dt_)
    steps_per_epoch = math.ceil(n / cfg.batch_size)
    total, warm = cfg.epochs * steps_per_epoch, cfg.warmup_epochs * steps_per_epoch

    gen = torch.Generator().manual_seed(cfg.seed)
    t0 = time.perf_counter()
    rows: list[dict[str, Any]] = []

    def record(epoch: int, train_loss: float, train_reg: float) -> None:
        v = evaluate(model, xv, dv, cfg.score_weight)
        rows.append(epoch_row(epoch, time.perf_counter() - t0, train_loss, train_reg, v))

    init = evaluate(model, xt, dt_, cfg.score_weight)
    record(0, init["loss"], init["reg"])
    best, best_state = rows[0]["val_ade"], {k: v.clone() for k, v in model.state_dict().items()}
    step = 0
    from tqdm import tqdm

    bar = tqdm(range(1, cfg.epochs + 1), desc="bc-vec", disable=not cfg.progress)
    for epoch in bar:
        model.train()
        perm = torch.randperm(n, generator=gen)
        s_loss = s_reg = 0.0
        for i in range(0, n, cfg.batch_size):
            idx = perm[i : i + cfg.batch_size]
            xb = {k: v[idx] for k, v in xt.items()}
            use_p = torch.rand(len(idx), 1, generator=gen) < cfg.perturb
            ctx = torch.where(use_p, ctx_p[idx], xb["context"])
            ls = wta_losses(_forward(model, xb, ctx), dt_[idx], cfg.score_weight)
            optimizer_step(model, opt, ls["loss"], warmup_cosine(step, cfg.lr, warm, total))
            step += 1
            s_loss += float(ls["loss"].detach()) * len(idx)
            s_reg += float(ls["reg"].detach()) * len(idx)
        record(epoch, s_loss / n, s_reg / n)
        r = rows[-1]
        bar.set_postfix(loss=f"{r['train_loss']:.3f}", val_ade=f"{r['val_ade']:.3f}")
        if r["val_ade"] < best:
            best = r["val_ade"]
            best_state = {k: v.clone() for k, v in model.state_dict().items()}
            if out_dir is not None:
                save_checkpoint(model, out_dir / "bc.pt", cfg, epoch, best)
    model.load_state_dict(best_state)
    return model.eval(), rows


def save_checkpoint(
    model: BCVec, path: Path, cfg: BCVecTrainConfig, epoch: int, val_ade: float
) -> None:
    cm = dataclasses.asdict(model.cfg)
    cm["state_features"] = list(model.cfg.state_features)
    torch.save({"kind": "bc_vec", "model": model.state_dict(), "model_config": cm,
                "config": cfg.to_dict(), "epoch": epoch, "val_ade": val_ade}, path)  # fmt: skip


def load_bc_vec(ckpt: dict[str, Any]) -> BCVec:
    """The eval-mode :class:`BCVec` of a loaded ``bc.pt`` dict (``kind == "bc_vec"``)."""
    cm = dict(ckpt["model_config"])
    cm["state_features"] = tuple(cm["state_features"])
    model = BCVec(BCVecConfig(**cm))
    model.load_state_dict(ckpt["model"])
    return model.eval()


def plot_curves(rows: list[dict[str, Any]], path: Path, title: str = "BC-Vec") -> None:
    """Train / val loss and val ADE (top-scored mode; minADE over the modes) per epoch."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    ep = [r["epoch"] for r in rows]
    fig, axes = plt.subplots(1, 2, figsize=(9, 3.4))
    axes[0].plot(ep[1:], [r["train_loss"] for r in rows[1:]], marker=".", label="train")
    axes[0].plot(ep, [r["val_loss"] for r in rows], marker=".", label="val")
    axes[0].set_title(f"{title}: loss (WTA ADE + score CE)")
    axes[1].plot(ep, [r["val_ade"] for r in rows], marker=".", label="val ADE (top mode)")
    axes[1].plot(ep, [r["val_min_ade"] for r in rows], marker=".", label="val minADE")
    axes[1].set_title(f"{title}: validation ADE (m)")
    for ax in axes:
        ax.set_xlabel("epoch (0 = untrained)")
        ax.grid(alpha=0.3)
        ax.legend()
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=90)
    plt.close(fig)


def write_run_files(
    rows: list[dict[str, Any]], out: Path, title: str, figure: str | None
) -> dict[str, Any]:
    """``metrics.csv``, ``metrics.json`` and ``curves.png`` of a run's :func:`epoch_row` rows in
    ``out`` (and the curves at ``figure`` too, where given); returns the best epoch's figures
    and the untrained model's validation ADE, the head of the run's summary."""
    with (out / "metrics.csv").open("w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)
    (out / "metrics.json").write_text(json.dumps(rows, indent=1) + "\n")
    plot_curves(rows, out / "curves.png", title=title)
    if figure:
        plot_curves(rows, Path(figure), title=title)
    best = min(rows, key=lambda r: r["val_ade"])
    return {
        "best_val_ade": best["val_ade"],
        "best_val_min_ade": best["val_min_ade"],
        "best_epoch": best["epoch"],
        "best_val_jerk": best["val_jerk"],
        "untrained_val_ade": rows[0]["val_ade"],
    }


def train_bc_vec(cfg: BCVecTrainConfig) -> dict[str, Any]:
    """``riskmap-train bc``: load the train / val arrays, :func:`fit`, write the run files;
    returns the summary."""
    torch.set_num_threads(cfg.threads)
    out = Path(cfg.out_dir)
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    train, val = load_arrays(cfg.data_root, "train"), load_arrays(cfg.data_root, "val")
    load_s = time.perf_counter() - t0
    model, rows = fit(cfg, train, val, out)
    if not (out / "bc.pt").exists():  # no epoch beat the untrained model
        save_checkpoint(model, out / "bc.pt", cfg, 0, rows[0]["val_ade"])
    summary = {
        **write_run_files(rows, out, "BC-Vec", cfg.figure),
        "epochs": cfg.epochs,
        "train_windows": len(train["demo_xy"]),
        "val_windows": len(val["demo_xy"]),
        "parameters": sum(p.numel() for p in model.parameters()),
        "load_s": round(load_s, 1),
        "wall_time_s": round(time.perf_counter() - t0, 1),
        "threads": torch.get_num_threads(),
        "config": cfg.to_dict(),
    }
    (out / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    return summary
