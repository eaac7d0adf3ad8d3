"""Bird's-eye rasters for ChauffeurNet (raster): the channels, the raster grid, vectorised
numpy drawing of a :class:`~riskmap.context.DrivingContext` (agent boxes over the history, lanes,
route, light states, static obstacles), bit packing, and the cached rasters of a stage-2 split.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import re
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from model_export.bc_vec import (
    ROUTE_REACH_M,
)
from riskmap.context import HISTORY_T, DrivingContext
from riskmap.contract import AGENT_TYPES, LIGHT_STATES, AgentType, LightState
from riskmap.geometry.polygon import box_corners, pad_polygons, signed_distance

HISTORY_SLICES_S: tuple[float, ...] = (0.0, -0.5, -1.0, -1.5)
LIGHT_CHANNELS: dict[int, str] = {
    LIGHT_STATES.index(LightState.red): "stop_red",
    LIGHT_STATES.index(LightState.yellow): "stop_yellow",
    LIGHT_STATES.index(LightState.green): "stop_green",
}


VRU_TYPES: tuple[int, ...] = (
    AGENT_TYPES.index(AgentType.pedestrian),
    AGENT_TYPES.index(AgentType.cyclist),
)


def channel_names(history_s: tuple[float, ...] = HISTORY_SLICES_S) -> tuple[str, ...]:
    """The raster's channels in order (module docstring) for agent time slices ``history_s``."""
    return (
        "ego", "ego_past", *(f"agents_{t:.1f}" for t in history_s), "vru", "lanes",
        "route_main", "route_other", "crosswalks", "obstacles", "stop_red", "stop_yellow",
        "stop_green",
    )  # fmt: skip


CHANNELS: tuple[str, ...] = channel_names()


# ---------------------------------------------------------------------------------------------
# The rasteriser (numpy, vectorised)
# ---------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class RasterSpec:
    """Extent and content of the rasters (ego frame at t = 0: x forward, y left, metres)."""

    resolution_m: float = 0.5
    ahead_m: float = 52.0
    behind_m: float = 12.0
    side_m: float = 24.0  # each side
    history_s: tuple[float, ...] = HISTORY_SLICES_S  # agent time slices (history grid times)
    lane_reach_m: float = 20.0  # lanes drawn within this distance of the ego
    route_ahead_m: float = 30.0  # route lines drawn up to this arc length ahead of the ego
    route_behind_m: float = 10.0  # ... and from this far behind it

    def __post_init__(self) -> None:
        if self.route_ahead_m > ROUTE_REACH_M or self.lane_reach_m > ROUTE_REACH_M:
            raise ValueError(
                f"route lines and lanes are drawn within {ROUTE_REACH_M:g} m (ROUTE_REACH_M: "
                "farther, the route's end and the lanes' gap leak the logged future)"
            )
        for t in self.history_s:
            if not np.isclose(HISTORY_T, t).any():
                raise ValueError(f"history slice {t} s is not a history grid time")
        for v in (self.ahead_m + self.behind_m, 2 * self.side_m):
            if abs(v / self.resolution_m - round(v / self.resolution_m)) > 1e-6:
                raise ValueError("the extent must be a whole number of pixels")
        if round(2 * self.side_m / self.resolution_m) % 8:
            raise ValueError("the width in pixels must be a multiple of 8 (packed rasters)")

    @property
    def height(self) -> int:
        return round((self.ahead_m + self.behind_m) / self.resolution_m)

    @property
    def width(self) -> int:
        return round(2 * self.side_m / self.resolution_m)

    @property
    def channels(self) -> tuple[str, ...]:
        return channel_names(self.history_s)

    @property
    def shape(self) -> tuple[int, int, int]:
        """(C, H, W) of one raster."""
        return (len(self.channels), self.height, self.width)

    def to_dict(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        d["history_s"] = list(self.history_s)
        return d


def pixel_of(xy: np.ndarray, spec: RasterSpec) -> tuple[np.ndarray, np.ndarray]:
    """Row and column (int64, same leading shape) of the pixel holding each point.

    ``xy`` (..., 2) ego frame, metres. Rows count from the front edge (``x = ahead_m``) backwards,
    columns from the left edge (``y = side_m``) rightwards; points outside the extent get
    indices outside ``[0, H) x [0, W)``.
    """
    r = np.floor((spec.ahead_m - xy[..., 0]) / spec.resolution_m).astype(np.int64)
    c = np.floor((spec.side_m - xy[..., 1]) / spec.resolution_m).astype(np.int64)
    return r, c


def pixel_centre(r: np.ndarray, c: np.ndarray, spec: RasterSpec) -> np.ndarray:
    """(..., 2) ego-frame centres (metres) of pixels at rows ``r`` and columns ``c``."""
    x = spec.ahead_m - (np.asarray(r) + 0.5) * spec.resolution_m
    y = spec.side_m - (np.asarray(c) + 0.5) * spec.resolution_m
    return np.stack(np.broadcast_arrays(x, y), axis=-1).astype(np.float64)


def _mark(img: np.ndarray, r: np.ndarray, c: np.ndarray) -> None:
    """Set ``img[r, c]`` (H, W) where the indices lie inside the image."""
    ok = (r >= 0) & (r < img.shape[0]) & (c >= 0) & (c < img.shape[1])
    img[r[ok], c[ok]] = True


def draw_points(img: np.ndarray, xy: np.ndarray, spec: RasterSpec) -> None:
    """Mark the pixels of points ``xy`` (K, 2) (ego frame, m) in ``img`` (H, W) bool."""
    r, c = pixel_of(np.asarray(xy, dtype=np.float64).reshape(-1, 2), spec)
    _mark(img, r, c)


def densify(lines: list[np.ndarray], step_m: float) -> np.ndarray:
    """Points along polylines, at most ``step_m`` apart.

    Args:
        lines: polylines (P_i, 2), any frame, metres (P_i >= 1).
        step_m: the largest gap between consecutive points of one line.

    Returns:
        (K, 2) float64: every vertex and points evenly spaced on every segment, all lines
        together (one pass over the concatenated segments).
    """
    lines = [np.asarray(p, dtype=np.float64).reshape(-1, 2) for p in lines if len(p)]
    if not lines:
        return np.zeros((0, 2))
    pts = np.concatenate(lines)
    ends = np.cumsum([len(p) for p in lines]) - 1  # each line's last vertex
    joins = np.ones(len(pts) - 1, dtype=bool)
    joins[ends[:-1]] = False  # no segment from one line's end to the next one's start
    a, b = pts[:-1][joins], pts[1:][joins]
    n = np.maximum(np.ceil(np.linalg.norm(b - a, axis=1) / step_m), 1).astype(np.int64)
    seg = np.repeat(np.arange(len(a)), n)
    f = (np.arange(int(n.sum())) - np.repeat(np.cumsum(n) - n, n)) / np.repeat(n, n)
    return np.concatenate((a[seg] + f[:, None] * (b - a)[seg], pts[ends]))


def draw_lines(
    img: np.ndarray, lines: list[np.ndarray], spec: RasterSpec, reach_m: float | None = None
) -> None:
    """Mark every pixel the polylines (P_i, 2) (ego frame, m) pass through; with ``reach_m``
    only their parts within that distance of the ego's origin."""
    pts = densify(lines, spec.resolution_m / 2)
    if reach_m is not None:
        pts = pts[np.hypot(pts[:, 0], pts[:, 1]) <= reach_m]
    draw_points(img, pts, spec)


def fill_polygons(
    img: np.ndarray, polygons: np.ndarray, mask: np.ndarray, spec: RasterSpec
) -> None:
    """Mark the pixels whose centre lies inside any polygon (even-odd rule).

    Args:
        img: (H, W) bool, modified in place.
        polygons: (O, V, 2) padded vertices, ego frame, metres (:func:`pad_polygons`).
        mask: (O, V) bool, real vertices.
        spec: the raster.

    Each polygon is tested on the pixels of its own bounding box, all polygons at once on
    patches of the largest box's size (clipped to the image).
    """
    if not len(polygons):
        return
    big = np.where(mask[..., None], polygons, np.nan)
    lo, hi = np.nanmin(big, axis=1), np.nanmax(big, axis=1)  # (O, 2)
    r0, c0 = pixel_of(hi, spec)  # the front-left corner: least row, least column
    r1, c1 = pixel_of(lo, spec)
    H, W = img.shape
    seen = (r1 >= 0) & (r0 < H) & (c1 >= 0) & (c0 < W)
    if not seen.any():
        return
    r0, c0 = np.clip(r0, 0, H - 1), np.clip(c0, 0, W - 1)
    r1, c1 = np.clip(r1, 0, H - 1), np.clip(c1, 0, W - 1)
    polygons, r0, c0, r1, c1 = polygons[seen], r0[seen], c0[seen], r1[seen], c1[seen]
    ph, pw = int((r1 - r0).max()) + 1, int((c1 - c0).max()) + 1
    rr = r0[:, None, None] + np.arange(ph)[None, :, None]  # (O, ph, 1)
    cc = c0[:, None, None] + np.arange(pw)[None, None, :]  # (O, 1, pw)
    rr, cc = np.broadcast_arrays(rr, cc)  # (O, ph, pw)
    own = (rr <= r1[:, None, None]) & (cc <= c1[:, None, None])
    centres = pixel_centre(rr, cc, spec).reshape(-1, 2)
    polys = np.repeat(polygons, ph * pw, axis=0)  # (O ph pw, V, 2)
    inside = (signed_distance(centres, polys) <= 0.0).reshape(rr.shape) & own
    _mark(img, rr[inside], cc[inside])


def draw_boxes(img: np.ndarray, boxes: np.ndarray, spec: RasterSpec) -> None:
    """Mark oriented boxes ``boxes`` (N, 5) [x, y, yaw, length, width] (ego frame, m, rad) in
    ``img`` (H, W) bool: the pixels whose centre lies inside each box, and the pixel holding its
    centre."""
    boxes = np.asarray(boxes, dtype=np.float64).reshape(-1, 5)
    if not len(boxes):
        return
    corners = box_corners(boxes[:, :2], boxes[:, 2], boxes[:, 3], boxes[:, 4])  # (N, 4, 2)
    fill_polygons(img, corners, np.ones(corners.shape[:2], dtype=bool), spec)
    draw_points(img, boxes[:, :2], spec)


def _history_index(t: float) -> int:
    return int(np.argmin(np.abs(HISTORY_T - t)))


def route_stretch(ctx: DrivingContext, spec: RasterSpec) -> list[np.ndarray]:
    """Points (K_i, 2) every ``res / 2`` along each route line of ``ctx`` from
    ``route_behind_m`` behind to ``route_ahead_m`` ahead of the ego's projection on it (arc
    length; ego frame, metres), never beyond the line's ends."""
    out = []
    step = spec.resolution_m / 2
    offsets = np.arange(-spec.route_behind_m, spec.route_ahead_m + 1e-9, step)
    for line in ctx.routes:  # a handful of lines
        s = line.origin_frenet[0] + offsets
        s = s[(s >= 0.0) & (s <= line.length)]
        x, y, _, _ = line.interpolate(s)
        out.append(np.stack((x, y), axis=-1))
    return out


def rasterize(ctx: DrivingContext, spec: RasterSpec) -> np.ndarray:
    """The bird's-eye raster of one context: (C, H, W) bool, channels ``spec.channels``, pixel
    ``(r, c)`` centred at ego-frame ``(ahead_m - (r + 0.5) res, side_m - (c + 0.5) res)``."""
    names = spec.channels
    img = np.zeros(spec.shape, dtype=bool)
    ch = {n: img[i] for i, n in enumerate(names)}
    length, width = (float(v) for v in ctx.ego_size)
    draw_boxes(ch["ego"], np.array([[0.0, 0.0, 0.0, length, width]]), spec)
    past = [_history_index(t) for t in spec.history_s if t < 0]
    eb = ctx.ego_states[past][ctx.ego_mask[past]]  # (n, 5) [x, y, yaw, vx, vy]
    draw_boxes(
        ch["ego_past"], np.column_stack((eb[:, :3], np.tile([length, width], (len(eb), 1)))), spec
    )
    sizes = np.asarray(ctx.agent_sizes, dtype=np.float64).reshape(-1, 2)
    for t in spec.history_s:  # a handful of time slices
        k = _history_index(t)
        valid = ctx.agent_mask[:, k]
        boxes = np.column_stack((ctx.agent_states[valid, k, :3], sizes[valid]))
        draw_boxes(ch[f"agents_{t:.1f}"], boxes, spec)
        if t == 0.0:
            vru = np.isin(ctx.agent_types[valid], VRU_TYPES)
            draw_boxes(ch["vru"], boxes[vru], spec)
    draw_lines(ch["lanes"], ctx.lanes, spec, reach_m=spec.lane_reach_m)
    stretch = route_stretch(ctx, spec)
    draw_points(ch["route_main"], densify(stretch[:1], spec.resolution_m / 2), spec)
    draw_points(ch["route_other"], densify(stretch[1:], spec.resolution_m / 2), spec)
    for name, polys in (("crosswalks", ctx.crosswalks), ("obstacles", ctx.obstacles)):
        if polys:
            verts, vmask = pad_polygons(polys)
            fill_polygons(ch[name], verts, vmask, spec)
            draw_lines(ch[name], [np.concatenate((p, p[:1])) for p in polys], spec)
    for code, name in LIGHT_CHANNELS.items():
        lines = ctx.stop_lines[ctx.light_states == code]
        draw_lines(ch[name], list(lines), spec)
    return img


def pack(rasters: np.ndarray) -> np.ndarray:
    """(..., C, H, W) bool -> (..., C, H, W / 8) uint8 (8 pixels a byte along W)."""
    return np.packbits(rasters, axis=-1)


def unpack(packed: np.ndarray, width: int) -> np.ndarray:
    """Inverse of :func:`pack`: (..., C, H, W / 8) uint8 -> (..., C, H, W) uint8 of 0 / 1."""
    return np.unpackbits(packed, axis=-1, count=width)


# ---------------------------------------------------------------------------------------------
# Rasters of a cost-data split, cached
# ---------------------------------------------------------------------------------------------
def _source(cost_root: Path, split: str) -> tuple[Path, str]:
    """The dataset directory and split the cost data's windows come from (its manifest)."""
    manifest = json.loads((cost_root / "manifest.json").read_text())
    return Path(manifest["config"]["data_root"]), split


def contexts_of(data_root: Path, split: str, index: np.ndarray) -> list[DrivingContext]:
    """The :class:`DrivingContext` of each global window ``index`` (W,) of a dataset split,
    rebuilt from its stored request (the service's context), in the order of ``index``.

    Requests are read in storage order (shard, then window number) so each compressed block
    of requests is decompressed once, not once per window.
    """
    from riskmap.dataset import DatasetReader

    reader = DatasetReader(data_root)
    index = np.asarray(index, dtype=np.int64)
    starts = reader.shard_starts(split)
    shard = np.searchsorted(starts, index, side="right") - 1
    window = np.zeros(len(index), np.int64)
    for s in np.unique(shard):  # a few shards
        rows = index[shard == s] - starts[s]
        window[shard == s] = np.asarray(reader.shard_arrays(split, int(s))["window"])[rows]
    order = np.lexsort((window, shard))
    out: list[DrivingContext | None] = [None] * len(index)
    for i in order:
        out[i] = DrivingContext.from_request(reader.request(split, int(index[i])).request)
    return out  # type: ignore[return-value]


def rasterize_windows(
    data_root: Path, split: str, index: np.ndarray, spec: RasterSpec, progress: bool = False
) -> np.ndarray:
    """Packed rasters (W, C, H, W_px / 8) uint8 of global windows ``index`` of a dataset
    split (:func:`rasterize` of :func:`contexts_of`)."""
    from tqdm import tqdm

    ctxs = contexts_of(data_root, split, index)
    out = np.zeros((len(index), *spec.shape[:2], spec.width // 8), np.uint8)
    for i, ctx in enumerate(tqdm(ctxs, desc=f"rasters {split}", disable=not progress)):
        out[i] = pack(rasterize(ctx, spec))
    return out


def _cache_path(cache_dir: Path, cost_root: Path, split: str, spec: RasterSpec) -> Path:
    tag = re.sub(r"[^A-Za-z0-9]+", "_", str(cost_root).strip("/")) or "data"
    key = hashlib.sha256(json.dumps(spec.to_dict(), sort_keys=True).encode()).hexdigest()[:10]
    return cache_dir / f"{tag}-{split}-{key}.npz"


def split_rasters(
    cost_root: str | Path,
    split: str,
    index: np.ndarray,
    spec: RasterSpec,
    cache_dir: str | Path | None,
    progress: bool = False,
) -> tuple[np.ndarray, dict[str, Any]]:
    """Packed rasters of a cost-data split's windows (``index``, the split's ``index`` array),
    read from ``cache_dir`` when a file there holds these windows (or more) under the same
    spec, otherwise drawn (and written there, replacing it). Returns the rasters and
    ``{"path", "cached", "seconds", "per_window_ms", "windows"}``."""
    cost_root = Path(cost_root)
    index = np.asarray(index, dtype=np.int64)
    path = _cache_path(Path(cache_dir), cost_root, split, spec) if cache_dir else None
    if path is not None and path.exists():
        with np.load(path) as z:
            cached = np.asarray(z["index"])
            pos = np.searchsorted(cached, index) if len(cached) else np.zeros(0, np.int64)
            hit = (
                str(z["spec"]) == json.dumps(spec.to_dict())
                and np.all(np.diff(cached) > 0)
                and np.all(pos < len(cached))
                and np.array_equal(cached[np.minimum(pos, len(cached) - 1)], index)
            )
            if hit:  # the same windows, or a subset of them
                info = json.loads(str(z["info"]))
                return np.array(z["rasters"][pos]), {**info, "path": str(path), "cached": True}
    data_root, src_split = _source(cost_root, split)
    t0 = time.perf_counter()
    rasters = rasterize_windows(data_root, src_split, index, spec, progress)
    seconds = time.perf_counter() - t0
    info = {"seconds": round(seconds, 1), "windows": len(index),
            "per_window_ms": round(1e3 * seconds / max(1, len(index)), 2)}  # fmt: skip
    if path is not None:
        path.parent.mkdir(parents=True, exist_ok=True)
        np.savez(path, rasters=rasters, index=index, spec=json.dumps(spec.to_dict()),
                 channels=np.array(spec.channels), info=json.dumps(info))  # fmt: skip
    return rasters, {**info, "path": str(path) if path else None, "cached": False}
