"""ChauffeurNet (raster): the bird's-eye-raster imitation baseline of Table I.

The sibling of BC-Vec (:mod:`model_export.bc_vec`): the same stage-2 windows, the same output
(``K`` trajectories of 30 positions at 0.1 s steps with a selection score each, the top-scored
one taken as the network outputs it), the same loss (winner-takes-all ADE + score
cross-entropy), but the scene is read from rasters drawn in the ego frame instead of vectors.

Raster (:class:`RasterSpec`, defaults): 0.5 m per pixel, ``x`` from -12 m (behind) to +52 m
(ahead), ``y`` from -24 m (right) to +24 m (left): ``(C, H, W) = (15, 128, 96)`` booleans. Row 0
is the farthest ahead (``x = ahead_m - (r + 0.5) res``), column 0 the farthest left
(``y = side_m - (c + 0.5) res``): the ego drives "up" the image. Channels (:data:`CHANNELS`):

==================  ================================================================================
``ego``             the ego's box at t = 0
``ego_past``        its boxes at t = -0.5, -1.0, -1.5 s (the valid history rows)
``agents_<t>``      every agent's box at t = 0, -0.5, -1.0, -1.5 s (one channel per time slice)
``vru``             pedestrians and cyclists at t = 0 (they are also in ``agents_0.0``)
``lanes``           the context lanes' centrelines within ``lane_reach_m`` (20 m) of the ego
``route_main``      route line 0 (the ego's lane) from 10 m behind to 30 m ahead along it
``route_other``     the other route lines (neighbour lanes), the same stretch
``crosswalks``      crosswalk polygons, filled
``obstacles``       static obstacle polygons, filled
``stop_<state>``    stop lines whose light is red / yellow / green (unknown: not drawn)
==================  ================================================================================

A box marks the pixels whose centre lies inside it plus the pixel of its centre (a pedestrian
narrower than a pixel still shows); a line marks every pixel it passes through (points every
``res / 2`` along it); a polygon is filled and outlined. Everything is vectorised: boxes and
polygons over patches of pixels around each of them at once (the inside test is
:func:`riskmap.geometry.polygon.signed_distance`), lines over points sampled along all segments
at once; the only Python loops are over channels and time slices.

**What the rasters leave out, and why.** The stored requests of ``data/sumo`` were made before
``riskmap.extract`` cut the route lines from the current speed: each route line ends at the
ego's logged 3-s travel + 30 m, and ``map.lanes`` holds only the lanes that no route line uses,
so beyond 30 m the end of the route *and the gap it leaves in the lanes* tell how far the ego
drove. The route channels therefore stop 30 m ahead along each line
(:data:`model_export.bc_vec.ROUTE_REACH_M`, what BC-Vec reads), and the lanes are drawn only
within 20 m of the ego: on the validation split the part of a route line beyond 30 m of arc
length comes within 20 m of the ego in 2.4 % of the windows (on curves), within 30 m in 19.6 %,
so a 20 m disk leaves at most those 2.4 % a chance to see a successor lane the route did not
reach. Agents, crosswalks, obstacles and stop lines do not depend on the future and fill the
whole extent.

Network (:class:`ChauffeurNet`): four stride-2 convolutions (5x5 then 3x3, batch norm, ReLU)
to an 8 x 6 map, flattened, then an MLP that also reads the ego's speed, speed limit and
measured acceleration (``state_features``, scaled as BC-Vec scales them) and outputs, per mode,
the coefficients of BC-Vec's polynomial offsets on the constant-acceleration extrapolation
(:func:`model_export.bc_vec.time_basis`) and a selection score.

Training: ``riskmap-train chauffeurnet --config model_export/configs/chauffeurnet.json``. The
rasters of each split are drawn once from the windows' stored requests
(:meth:`riskmap.context.DrivingContext.from_request`, the service's context) and cached, packed
8 pixels a byte, in ``raster_cache`` (:func:`split_rasters`); epochs unpack a batch at a time.
Loss as BC-Vec's (:func:`model_export.bc_vec.wta_losses`: the ADE of the mode nearest the
demonstration + ``score_weight`` x the scores' cross-entropy towards it); AdamW, warm-up then
cosine, ``chauffeurnet.pt`` at the least validation ADE of the top-scored mode. Unlike BC-Vec
it has no perturbed-history augmentation (that would mean drawing the rasters again from a
perturbed ego history).
"""

from __future__ import annotations

import dataclasses
import json
import math
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor, nn

from model_export.bc_vec import (
    DT,
    HORIZON,
    epoch_row,
    load_arrays,
    optimizer_step,
    time_basis,
    warmup_cosine,
    write_run_files,
    wta_eval,
    wta_losses,
)
from model_export.raster import (
    CHANNELS,
    RasterSpec,
    split_rasters,
    unpack,
)
from riskmap.situation import HEAD_STATE_FEATURES, HEAD_STATE_SCALE

# ---------------------------------------------------------------------------------------------
# The model
# ---------------------------------------------------------------------------------------------
DEFAULT_STATE: tuple[str, ...] = ("speed", "speed_limit", "accel")


@dataclass(frozen=True)
class ChauffeurNetConfig:
    """Architecture of :class:`ChauffeurNet` (module docstring)."""

    in_channels: int = len(CHANNELS)
    height: int = 128
    width: int = 96
    state_features: tuple[str, ...] = DEFAULT_STATE
    conv: tuple[int, ...] = (32, 64, 96, 128)  # channels of the stride-2 stages
    hidden: int = 256
    modes: int = 6
    degree: int = 5
    coef_scale_m: float = 5.0
    dropout: float = 0.1

    def __post_init__(self) -> None:
        unknown = [f for f in self.state_features if f not in HEAD_STATE_SCALE]
        if unknown or "speed" not in self.state_features:
            raise ValueError(
                f"state_features must name {list(HEAD_STATE_FEATURES)} (speed among them), "
                f"got {list(self.state_features)}"
            )
        if self.degree < 2 or self.modes < 1 or not self.conv:
            raise ValueError("degree >= 2, modes >= 1 and at least one conv stage")


class ChauffeurNet(nn.Module):
    """Raster CNN + MLP, K-mode polynomial trajectory head (module docstring)."""

    def __init__(self, cfg: ChauffeurNetConfig) -> None:
        super().__init__()
        self.cfg = cfg
        nb = cfg.degree - 1
        layers: list[nn.Module] = []
        c_in, h, w = cfg.in_channels, cfg.height, cfg.width
        for i, c_out in enumerate(cfg.conv):
            k = 5 if i == 0 else 3
            layers += [nn.Conv2d(c_in, c_out, k, stride=2, padding=k // 2, bias=False),
                       nn.BatchNorm2d(c_out), nn.ReLU(inplace=True)]  # fmt: skip
            c_in, h, w = c_out, (h + 1) // 2, (w + 1) // 2
        self.cnn = nn.Sequential(*layers)
        self.flat = c_in * h * w
        self.register_buffer(
            "state_scale", torch.tensor([HEAD_STATE_SCALE[f] for f in cfg.state_features])
        )
        self.register_buffer("basis", time_basis(cfg.degree))
        self.register_buffer("t", torch.arange(1, HORIZON + 1, dtype=torch.float32) * DT)
        self.i_speed = cfg.state_features.index("speed")
        self.i_accel = cfg.state_features.index("accel") if "accel" in cfg.state_features else -1
        self.trunk = nn.Sequential(
            nn.Linear(self.flat + len(cfg.state_features), cfg.hidden), nn.ReLU(),
            nn.Dropout(cfg.dropout), nn.Linear(cfg.hidden, cfg.hidden), nn.ReLU(),
            nn.Dropout(cfg.dropout),
        )  # fmt: skip
        self.coef = nn.Linear(cfg.hidden, cfg.modes * 2 * nb)
        self.score = nn.Linear(cfg.hidden, cfg.modes)
        nn.init.normal_(self.coef.weight, std=0.01)
        nn.init.zeros_(self.coef.bias)

    def forward(self, raster: Tensor, state: Tensor) -> dict[str, Tensor]:
        """Plans of a batch.

        Args:
            raster: (B, C, H, W) float, 0 / 1 (:func:`rasterize` channels).
            state: (B, F) ``cfg.state_features`` unscaled (m/s, m/s^2).

        Returns:
            ``xy`` (B, K, 30, 2) metres, ego frame, at t = 0.1 ... 3.0 s; ``logits`` (B, K);
            ``coef`` (B, K, 2, degree - 1) metres.
        """
        cfg = self.cfg
        B = raster.shape[0]
        feat = self.cnn(raster).flatten(1)
        h = self.trunk(torch.cat((feat, state / self.state_scale), dim=-1))
        coef = self.coef(h).reshape(B, cfg.modes, 2, -1) * cfg.coef_scale_m
        offset = torch.einsum("tj,bkcj->bktc", self.basis, coef)
        v0 = state[:, self.i_speed]
        a0 = state[:, self.i_accel] if self.i_accel >= 0 else torch.zeros_like(v0)
        x_prior = v0[:, None] * self.t + 0.5 * a0[:, None] * self.t**2
        prior = torch.stack((x_prior, torch.zeros_like(x_prior)), dim=-1)[:, None]
        return {"xy": prior + offset, "logits": self.score(h), "coef": coef}


def state_of(arrays: dict[str, np.ndarray], cfg: ChauffeurNetConfig) -> Tensor:
    """(W, F) float32 ``cfg.state_features`` from a cost-data split's ``state`` (its columns
    :data:`HEAD_STATE_FEATURES`)."""
    if arrays["state"].shape[1] != len(HEAD_STATE_FEATURES):
        raise ValueError(
            f"state must hold {list(HEAD_STATE_FEATURES)} (data of riskmap-train cost-data after "
            f"issue 18), got {arrays['state'].shape[1]} columns"
        )
    idx = [HEAD_STATE_FEATURES.index(f) for f in cfg.state_features]
    return torch.from_numpy(np.ascontiguousarray(arrays["state"][:, idx], np.float32))


def batch_rasters(packed: np.ndarray, rows: np.ndarray | Tensor, width: int) -> Tensor:
    """(b, C, H, W) float32 0 / 1 of rows ``rows`` of packed rasters (W_all, C, H, W / 8)."""
    rows = np.asarray(rows)
    return torch.from_numpy(unpack(packed[rows], width)).float()


@torch.no_grad()
def plan(
    model: ChauffeurNet, packed: np.ndarray, state: Tensor, batch: int = 256
) -> dict[str, np.ndarray]:
    """The top-scored mode of every window: ``xy`` (W, 30, 2) float64 metres (ego frame),
    ``modes`` (W, K, 30, 2), ``probs`` (W, K)."""
    model.eval()
    xs, ps = [], []
    for i in range(0, len(packed), batch):
        rows = np.arange(i, min(i + batch, len(packed)))
        out = model(batch_rasters(packed, rows, model.cfg.width), state[rows])
        xs.append(out["xy"])
        ps.append(out["logits"].softmax(-1))
    modes, probs = torch.cat(xs), torch.cat(ps)
    xy = modes[torch.arange(len(modes)), probs.argmax(-1)]
    return {"xy": xy.double().numpy(), "modes": modes.numpy(), "probs": probs.numpy()}


# ---------------------------------------------------------------------------------------------
# Training
# ---------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class ChauffeurNetTrainConfig:
    """``riskmap-train chauffeurnet`` (JSON: ``model_export/configs/chauffeurnet.json``;
    ``raster`` and ``model`` sub-objects)."""

    data_root: str = "data/cost"
    out_dir: str = "runs/chauffeurnet"
    raster_cache: str = "runs/chauffeurnet/rasters"
    epochs: int = 20
    batch_size: int = 64
    lr: float = 2e-3
    weight_decay: float = 1e-4
    warmup_epochs: int = 1
    score_weight: float = 0.5
    seed: int = 0
    threads: int = 2
    max_train_windows: int | None = None  # a seeded subset (smoke runs)
    max_val_windows: int | None = None
    figure: str | None = None  # a copy of curves.png (docs/img/chauffeurnet_curves.png)
    progress: bool = True
    raster: RasterSpec = field(default_factory=RasterSpec)
    model: ChauffeurNetConfig = field(default_factory=ChauffeurNetConfig)

    def to_dict(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        d["raster"] = self.raster.to_dict()
        d["model"]["state_features"] = list(self.model.state_features)
        d["model"]["conv"] = list(self.model.conv)
        return d


def chauffeurnet_config_from_dict(data: dict[str, Any]) -> ChauffeurNetTrainConfig:
    """A :class:`ChauffeurNetTrainConfig` from JSON; unknown keys raise ``ValueError``. The
    model's input shape follows the raster spec."""
    data = dict(data)
    r = dict(data.pop("raster", {}))
    m = dict(data.pop("model", {}))
    for cls, d in ((ChauffeurNetTrainConfig, data), (RasterSpec, r), (ChauffeurNetConfig, m)):
        unknown = set(d) - {f.name for f in dataclasses.fields(cls)}
        if unknown:
            raise ValueError(f"unknown {cls.__name__} keys {sorted(unknown)}")
    if "history_s" in r:
        r["history_s"] = tuple(r["history_s"])
    for k in ("state_features", "conv"):
        if k in m:
            m[k] = tuple(m[k])
    spec = RasterSpec(**r)
    c, h, w = spec.shape
    model = ChauffeurNetConfig(**{**m, "in_channels": c, "height": h, "width": w})
    return ChauffeurNetTrainConfig(**data, raster=spec, model=model)


def _subset(arrays: dict[str, np.ndarray], n: int | None, seed: int) -> dict[str, np.ndarray]:
    total = len(arrays["index"])
    if n is None or n >= total:
        return arrays
    rows = np.sort(np.random.default_rng(seed).choice(total, n, replace=False))
    return {k: v[rows] for k, v in arrays.items()}


def evaluate(
    model: ChauffeurNet, packed: np.ndarray, state: Tensor, demo: Tensor, score_weight: float,
    batch: int = 256,
) -> dict[str, float]:  # fmt: skip
    """Mean ``loss``, ``reg``, ``ce``, ``ade`` (top-scored mode), ``min_ade`` and ``jerk``
    (m/s^3, :func:`riskmap.metrics.jerk_from_positions` of the top mode) on a split."""
    model.eval()
    n = len(demo)
    with torch.no_grad():
        return wta_eval(
            (
                (model(batch_rasters(packed, rows, model.cfg.width), state[rows]), demo[rows])
                for rows in (np.arange(i, min(i + batch, n)) for i in range(0, n, batch))
            ),
            n,
            score_weight,
        )


def fit(
    cfg: ChauffeurNetTrainConfig,
    train: tuple[np.ndarray, dict[str, np.ndarray]],
    val: tuple[np.ndarray, dict[str, np.ndarray]],
    out_dir: Path | None = None,
) -> tuple[ChauffeurNet, list[dict[str, Any]]]:
    """Train on ``(packed rasters (W, C, H, W/8), cost-data arrays with state and demo_xy)``
    pairs; returns the model of the least validation ADE (top-scored mode) and one row per epoch
    (row ``epoch = 0``: the untrained model). With ``out_dir``, saves ``chauffeurnet.pt`` at each
    new best."""
    from tqdm import tqdm

    torch.manual_seed(cfg.seed)
    model = ChauffeurNet(cfg.model)
    (pt, at), (pv, av) = train, val
    st, sv = state_of(at, cfg.model), state_of(av, cfg.model)
    dt_, dv = (torch.from_numpy(np.ascontiguousarray(a["demo_xy"], np.float32)) for a in (at, av))
    opt = torch.optim.AdamW(model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    n = len(dt_)
    steps_per_epoch = math.ceil(n / cfg.batch_size)
    total, warm = cfg.epochs * steps_per_epoch, cfg.warmup_epochs * steps_per_epoch

    gen = torch.Generator().manual_seed(cfg.seed)
    t0 = time.perf_counter()
    rows: list[dict[str, Any]] = []

    def record(epoch: int, train_loss: float, train_reg: float) -> None:
        v = evaluate(model, pv, sv, dv, cfg.score_weight)
        rows.append(epoch_row(epoch, time.perf_counter() - t0, train_loss, train_reg, v))

    head = np.arange(min(n, 1024))  # the untrained model's train loss on a slice
    init = evaluate(model, pt[head], st[head], dt_[head], cfg.score_weight)
    record(0, init["loss"], init["reg"])
    best, best_state = rows[0]["val_ade"], {k: v.clone() for k, v in model.state_dict().items()}
    step = 0
    bar = tqdm(total=total, desc="chauffeurnet", disable=not cfg.progress)
    for epoch in range(1, cfg.epochs + 1):
        model.train()
        perm = torch.randperm(n, generator=gen).numpy()
        s_loss = s_reg = 0.0
        for i in range(0, n, cfg.batch_size):
            idx = np.sort(perm[i : i + cfg.batch_size])
            out = model(batch_rasters(pt, idx, cfg.model.width), st[idx])
            ls = wta_losses(out, dt_[idx], cfg.score_weight)
            optimizer_step(model, opt, ls["loss"], warmup_cosine(step, cfg.lr, warm, total))
            step += 1
            s_loss += float(ls["loss"].detach()) * len(idx)
            s_reg += float(ls["reg"].detach()) * len(idx)
            bar.update(1)
            bar.set_postfix(epoch=epoch, loss=f"{s_loss / min(n, i + len(idx)):.3f}")
        record(epoch, s_loss / n, s_reg / n)
        r = rows[-1]
        if cfg.progress:
            bar.write(f"epoch {epoch}: train loss {r['train_loss']:.3f}, val loss "
                      f"{r['val_loss']:.3f}, val ADE {r['val_ade']:.3f} (minADE "
                      f"{r['val_min_ade']:.3f}), {r['time_s']:.0f} s")  # fmt: skip
        if r["val_ade"] < best:
            best = r["val_ade"]
            best_state = {k: v.clone() for k, v in model.state_dict().items()}
            if out_dir is not None:
                save_checkpoint(model, out_dir / "chauffeurnet.pt", cfg, epoch, best)
    bar.close()
    model.load_state_dict(best_state)
    return model.eval(), rows


def save_checkpoint(
    model: ChauffeurNet, path: Path, cfg: ChauffeurNetTrainConfig, epoch: int, val_ade: float
) -> None:
    cm = dataclasses.asdict(model.cfg)
    cm["state_features"], cm["conv"] = list(model.cfg.state_features), list(model.cfg.conv)
    torch.save({"kind": "chauffeurnet", "model": model.state_dict(), "model_config": cm,
                "raster": cfg.raster.to_dict(), "config": cfg.to_dict(), "epoch": epoch,
                "val_ade": val_ade}, path)  # fmt: skip


def load_chauffeurnet(path: str | Path) -> tuple[ChauffeurNet, RasterSpec, dict[str, Any]]:
    """The eval-mode model of a ``chauffeurnet.pt``, its raster spec and its training config."""
    ckpt = torch.load(path, map_location="cpu", weights_only=False)
    if ckpt.get("kind") != "chauffeurnet":
        raise ValueError(f"{path} is not a ChauffeurNet checkpoint (kind {ckpt.get('kind')!r})")
    cm = dict(ckpt["model_config"])
    cm["state_features"], cm["conv"] = tuple(cm["state_features"]), tuple(cm["conv"])
    model = ChauffeurNet(ChauffeurNetConfig(**cm))
    model.load_state_dict(ckpt["model"])
    r = dict(ckpt["raster"])
    r["history_s"] = tuple(r["history_s"])
    return model.eval(), RasterSpec(**r), ckpt["config"]


def plan_split(
    path: str | Path,
    cost_root: str | Path,
    split: str,
    data: dict[str, np.ndarray],
    cache_dir: str | Path | None = "",
) -> dict[str, np.ndarray]:
    """:func:`plan` of a checkpoint on a loaded cost-data split ``data`` (its ``index`` and
    ``state``); the rasters come from ``cache_dir`` (``""``: the checkpoint's ``raster_cache``;
    None: drawn, not cached)."""
    model, spec, tcfg = load_chauffeurnet(path)
    cache = tcfg.get("raster_cache") if cache_dir == "" else cache_dir
    packed, _ = split_rasters(cost_root, split, data["index"], spec, cache)
    return plan(model, packed, state_of(data, model.cfg))


def train_chauffeurnet(cfg: ChauffeurNetTrainConfig) -> dict[str, Any]:
    """``riskmap-train chauffeurnet``: rasters of train / val (cached), :func:`fit`, the run
    files (``chauffeurnet.pt``, ``metrics.csv`` / ``.json``, ``summary.json``, ``curves.png``);
    returns the summary."""
    torch.set_num_threads(cfg.threads)
    out = Path(cfg.out_dir)
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    keys = ("index", "state", "demo_xy")
    splits, raster_info = {}, {}
    for split, limit in (("train", cfg.max_train_windows), ("val", cfg.max_val_windows)):
        arrays = _subset(load_arrays(cfg.data_root, split, keys), limit, cfg.seed)
        packed, info = split_rasters(cfg.data_root, split, arrays["index"], cfg.raster,
                                     cfg.raster_cache, cfg.progress)  # fmt: skip
        splits[split], raster_info[split] = (packed, arrays), info
    prep_s = time.perf_counter() - t0
    model, rows = fit(cfg, splits["train"], splits["val"], out)
    if not (out / "chauffeurnet.pt").exists():
        save_checkpoint(model, out / "chauffeurnet.pt", cfg, 0, rows[0]["val_ade"])
    summary = {
        **write_run_files(rows, out, "ChauffeurNet (raster)", cfg.figure),
        "epochs": cfg.epochs,
        "train_windows": len(splits["train"][1]["index"]),
        "val_windows": len(splits["val"][1]["index"]),
        "parameters": sum(p.numel() for p in model.parameters()),
        "rasters": raster_info,
        "prepare_s": round(prep_s, 1),
        "train_s": round(time.perf_counter() - t0 - prep_s, 1),
        "wall_time_s": round(time.perf_counter() - t0, 1),
        "threads": torch.get_num_threads(),
        "config": cfg.to_dict(),
    }
    (out / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    return summary
