"""The on-disk training dataset: featurised windows of scenes, sharded ``.npy`` arrays.

A *window* is one planning cycle of one ego in one scene: frame ``k`` of a scene with the ego
valid on the 16 history frames ``k-15 ... k`` and the 30 future frames ``k+1 ... k+30``. Each
window goes through the code the service runs: :func:`riskmap.extract.extract_request` (the
plan-v1 document the vehicle would have sent) -> :meth:`DrivingContext.from_request` ->
:func:`riskmap.features.featurize`; :func:`riskmap.extract.extract_truth` gives the targets.

Layout of a dataset directory::

    manifest.json                      schema version, sources, counts, statistics, ...
    train/<shard>/<key>.npy            one array per key, leading axis = windows of the shard
    train/<shard>/requests.xz.bin      stored plan-v1 requests + truth (a subset of the windows)
    train/<shard>/requests_index.npy   (R, 3) int64 [window, block offset, line in block]
    train/<shard>/requests_blocks.npy  (B + 1,) int64 byte offsets of the xz blocks
    val/...  test/...

A shard holds windows of one source only (one SUMO network, one log) and is named
``<source name>-<chunk:03d>``; shards are listed in the manifest sorted by name, which fixes the
global window order of a split. Inside a shard the windows are permuted by a generator seeded
with the shard name (so a contiguous slice is a random sample of the source, and the bytes do not
depend on the order in which simulations finish); the ``window`` array gives each row's position
in the source's (ego, frame) order. Arrays are saved with :func:`numpy.save` and are memory-mapped
by :class:`DatasetReader` (``np.load(mmap_mode="r")``).

Arrays per window (A = 32 agents, H = 16 history steps, F = 30 future steps, P = 128 polylines,
K = 20 points; all positions/velocities in the ego frame at t = 0: origin at the ego box centre,
+x along its heading; metres, m/s, radians):

======================  ================  ========  ===========================================
key                     shape             dtype     meaning
======================  ================  ========  ===========================================
ego                     (H, 6)            float16   [x, y, cos yaw, sin yaw, vx, vy] history
ego_mask                (H,)              bool      history step valid
agents                  (A, H, 6)         float16   same for the A nearest agents
agents_mask             (A, H)            bool
agent_type              (A,)              int8      ``AGENT_TYPES`` code (0 also for padding)
agent_size              (A, 2)            float16   [length, width] m
agent_index             (A,)              int16     row in the context's agents, -1 padding
map                     (P, K, 2)         float16   polylines, routes first
map_mask                (P,)              bool
map_type                (P,)              int8      ``MAP_TYPES`` code
map_attr                (P, 5)            float16   light one-hot (4) / speed limit / 20 m/s
agent_future            (A, F, 2)         float32   [x, y] of agent row a at t = 0.1 ... 3.0 s
agent_future_mask       (A, F)            bool
ego_future              (F, 5)            float32   [x, y, yaw, vx, vy] at t = 0.1 ... 3.0 s
ego_future_mask         (F,)              bool
source_id               ()                int32     index into ``manifest["sources"]``
frame                   ()                int32     k, the scene frame of t = 0
ego_track               ()                int32     the ego's row in the scene's tracks
window                  ()                int32     position in the source's window order
ego_speed               ()                float32   m/s at t = 0 (``DrivingContext.ego_speed``)
ego_accel               ()                float32   m/s^2 at t = 0 (``DrivingContext.ego_accel``)
num_agents              ()                int16     agents in the context (before the A cap)
red_light_ahead         ()                bool      red/yellow stop line <= 40 m ahead on route[0]
obstacle_near           ()                bool      a static obstacle within 30 m of the ego
lane_change             ()                bool      future leaves route[0] by > 1.75 m laterally
======================  ================  ========  ===========================================

The feature arrays are exactly ``featurize(ctx)`` cast to the storage dtypes (float16 values are
clipped to +-65504 first). The stored requests are xz-compressed JSON lines (orjson, which
round-trips float64 exactly), in blocks of consecutive windows: each line holds the plan-v1
document, its :class:`~riskmap.extract.FrameTruth` (map frame, agents whose future comes within
``truth_radius`` of the ego) and the window's meta data, so the cost-imitation stage and the
evaluation rebuild the exact ``DrivingContext`` with ``DrivingContext.from_request``.
"""

from __future__ import annotations

import copy
import dataclasses
import json
import lzma
import os
import pickle
import platform
import re
import shutil
import tempfile
import time
import zlib
from collections import deque
from collections.abc import Callable, Iterable, Iterator, Sequence
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np
import orjson

from riskmap.context import DrivingContext
from riskmap.errors import RequestError
from riskmap.extract import (
    ALIGN_COS,
    DRIVABLE,
    ROUTE_MIN_SPEED,
    TIE_M,
    FrameTruth,
    _nearest_on_lines,
    extract_request,
    extract_truth,
    window_frames,
)
from riskmap.features import MAP_TYPES, FeatureSpec, featurize
from riskmap.geometry.se2 import wrap_angle
from riskmap.scene import Lane, Scene, SceneError, SceneMap
from riskmap.types import NDArrayBool, NDArrayF64

SCHEMA = "riskmap-dataset"
SCHEMA_VERSION = 1
SPLITS: tuple[str, ...] = ("train", "val", "test")
DEFAULT_SHARD_SIZE = 8192
DEFAULT_REQUEST_EVERY: dict[str, int] = {"train": 10, "val": 1, "test": 1}
F16_MAX = 65504.0
RED_LIGHT_AHEAD_M = 40.0
RED_LIGHT_TOUCH_M = 0.5  # a route point this close to a stop line means the route crosses it
OBSTACLE_NEAR_M = 30.0
LANE_CHANGE_M = 1.75
LANE_CROP_M = 150.0  # m: lanes kept around the ego by crop_scene (when provably exact)
ROUTE_AHEAD_S = 3.0  # s: extract_request's default route_ahead_s
ROUTE_MARGIN_M = 30.0  # m: extract_request's default route_margin_m
SUMO_SPLIT_RULE = "SUMO network seed s: train if s % 10 < 8, val if s % 10 == 8, test if 9"

FEATURE_DTYPES: dict[str, np.dtype[Any]] = {
    "ego": np.dtype(np.float16),
    "ego_mask": np.dtype(np.bool_),
    "agents": np.dtype(np.float16),
    "agents_mask": np.dtype(np.bool_),
    "agent_type": np.dtype(np.int8),
    "agent_size": np.dtype(np.float16),
    "agent_index": np.dtype(np.int16),
    "map": np.dtype(np.float16),
    "map_mask": np.dtype(np.bool_),
    "map_type": np.dtype(np.int8),
    "map_attr": np.dtype(np.float16),
}
TARGET_DTYPES: dict[str, np.dtype[Any]] = {
    "agent_future": np.dtype(np.float32),
    "agent_future_mask": np.dtype(np.bool_),
    "ego_future": np.dtype(np.float32),
    "ego_future_mask": np.dtype(np.bool_),
}
META_DTYPES: dict[str, np.dtype[Any]] = {
    "source_id": np.dtype(np.int32),
    "frame": np.dtype(np.int32),
    "ego_track": np.dtype(np.int32),
    "window": np.dtype(np.int32),
    "ego_speed": np.dtype(np.float32),
    "ego_accel": np.dtype(np.float32),
    "num_agents": np.dtype(np.int16),
    "red_light_ahead": np.dtype(np.bool_),
    "obstacle_near": np.dtype(np.bool_),
    "lane_change": np.dtype(np.bool_),
}
ARRAY_DTYPES: dict[str, np.dtype[Any]] = {**FEATURE_DTYPES, **TARGET_DTYPES, **META_DTYPES}
FLOAT_FEATURES: tuple[str, ...] = tuple(k for k, d in FEATURE_DTYPES.items() if d.kind == "f")

RetargetFn = Callable[[Scene, int], Scene]


class DatasetError(ValueError):
    """A dataset directory is missing, incomplete or of another schema; the message says why."""


# ---------------------------------------------------------------------------------------------
# Configuration and shapes
# ---------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class WindowConfig:
    """How windows are cut from scenes and featurised.

    Attributes:
        spec: the padded feature sizes (``spec.history`` history frames per window).
        horizon: future frames of the targets (30 = 3 s at 10 Hz).
        stride: windows at frames k with ``k % stride == 0``.
        radius: m around the ego for the request's agents and map (``extract_request``).
        truth_radius: m; stored truths keep the agents whose future comes this close to the
            ego's position at t = 0.
    """

    spec: FeatureSpec = field(default_factory=FeatureSpec)
    horizon: int = 30
    stride: int = 5
    radius: float = 80.0
    truth_radius: float = 100.0

    def __post_init__(self) -> None:
        if self.stride < 1 or self.horizon < 1 or self.spec.history < 1:
            raise ValueError(f"stride, horizon and history must be >= 1: {self}")

    def as_dict(self) -> dict[str, Any]:
        return {
            "spec": dataclasses.asdict(self.spec),
            "history": self.spec.history,
            "horizon": self.horizon,
            "stride": self.stride,
            "radius_m": self.radius,
            "truth_radius_m": self.truth_radius,
        }


def array_shapes(cfg: WindowConfig) -> dict[str, tuple[int, ...]]:
    """Per-window shape of every stored array (without the leading window axis)."""
    s = cfg.spec
    A, H, F, P, K = s.max_agents, s.history, cfg.horizon, s.max_polylines, s.points
    shapes: dict[str, tuple[int, ...]] = {
        "ego": (H, 6),
        "ego_mask": (H,),
        "agents": (A, H, 6),
        "agents_mask": (A, H),
        "agent_type": (A,),
        "agent_size": (A, 2),
        "agent_index": (A,),
        "map": (P, K, 2),
        "map_mask": (P,),
        "map_type": (P,),
        "map_attr": (P, 5),
        "agent_future": (A, F, 2),
        "agent_future_mask": (A, F),
        "ego_future": (F, 5),
        "ego_future_mask": (F,),
    }
    shapes.update({k: () for k in META_DTYPES})
    return shapes


def sumo_split(seed: int) -> str:
    """The split of SUMO network ``seed``: train if seed % 10 < 8, val if 8, test if 9."""
    r = seed % 10
    return "train" if r < 8 else ("val" if r == 8 else "test")


def set_ego(scene: Scene, track: int) -> Scene:
    """The same scene with track row ``track`` as the ego (arrays shared, nothing else changed)."""
    if track == scene.tracks.ego_index:
        return scene
    tracks = dataclasses.replace(scene.tracks, ego_index=int(track))
    return dataclasses.replace(scene, tracks=tracks)


def vehicle_tracks(scene: Scene) -> list[int]:
    """Rows of the scene's vehicle tracks (``types == 0``), the egos of a simulated scene."""
    return np.flatnonzero(scene.tracks.types == 0).tolist()


# ---------------------------------------------------------------------------------------------
# One window
# ---------------------------------------------------------------------------------------------
def _to_f16(a: np.ndarray) -> np.ndarray:
    return np.clip(a, -F16_MAX, F16_MAX).astype(np.float16)


def store_features(features: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """``featurize`` output cast to the storage dtypes (float16 values clipped to +-65504)."""
    if set(features) != set(FEATURE_DTYPES):
        raise DatasetError(
            f"featurize() keys {sorted(features)} differ from the dataset schema "
            f"{sorted(FEATURE_DTYPES)}: bump SCHEMA_VERSION and update riskmap.dataset"
        )
    out = {}
    for key, dtype in FEATURE_DTYPES.items():
        a = features[key]
        out[key] = _to_f16(a) if dtype == np.float16 else a.astype(dtype)
    return out


def _segment_distance(points: NDArrayF64, a: NDArrayF64, b: NDArrayF64) -> NDArrayF64:
    """Distance (M,) m from points (M, 2) to the segment a -> b (2,)."""
    ab = b - a
    u = np.clip((points - a) @ ab / max(float(ab @ ab), 1e-12), 0.0, 1.0)
    return np.linalg.norm(points - (a + u[:, None] * ab), axis=1)


def _polygon_distance(poly: NDArrayF64) -> float:
    """Distance (m) from the origin to a polygon (P, 2) (0 inside)."""
    a, b = poly, np.roll(poly, -1, axis=0)
    ab = b - a
    u = np.clip(
        np.einsum("pd,pd->p", -a, ab) / np.maximum(np.einsum("pd,pd->p", ab, ab), 1e-12), 0, 1
    )
    d = float(np.linalg.norm(a + u[:, None] * ab, axis=1).min())
    # even-odd rule for the origin
    x0, y0, x1, y1 = a[:, 0], a[:, 1], b[:, 0], b[:, 1]
    crosses = (y0 > 0) != (y1 > 0)
    with np.errstate(divide="ignore", invalid="ignore"):
        xc = x0 + (0 - y0) * (x1 - x0) / (y1 - y0)
    inside = int(np.sum(crosses & (xc > 0))) % 2 == 1
    return 0.0 if inside else d


def _polyline_distance(points: NDArrayF64, line: NDArrayF64) -> NDArrayF64:
    """Distance (M,) m from points (M, 2) to a polyline (P, 2), P >= 2 (all segments at once)."""
    a, ab = line[:-1], np.diff(line, axis=0)
    ab2 = np.maximum(np.einsum("sd,sd->s", ab, ab), 1e-12)
    ap = points[:, None, :] - a[None]
    u = np.clip(np.einsum("msd,sd->ms", ap, ab) / ab2, 0.0, 1.0)
    return np.linalg.norm(ap - u[..., None] * ab[None], axis=-1).min(axis=1)


def window_flags(
    ctx: DrivingContext, ego_future_xy: NDArrayF64, ego_future_mask: NDArrayBool
) -> tuple[bool, bool, bool]:
    """(red_light_ahead, obstacle_near, lane_change) of one window (ego frame, metres).

    - red_light_ahead: a red or yellow stop line crossed by ``route[0]`` (passes within 0.5 m of
      one of its 0.5 m spaced points) between the ego's nearest route point and 40 m ahead of it.
    - obstacle_near: a static obstacle polygon within 30 m of the ego's box centre.
    - lane_change: a valid future position (F, 2) more than 1.75 m away from ``route[0]``.
    """
    red = False
    route = ctx.routes[0] if ctx.routes else None
    states = np.asarray(ctx.light_states)
    stop = np.isin(states, (0, 1)) if states.size else np.zeros(0, dtype=bool)
    if route is not None and stop.any():
        i0 = int(np.argmin(np.einsum("pd,pd->p", route.xy, route.xy)))
        n_ahead = int(RED_LIGHT_AHEAD_M / route.spacing) + 1
        ahead = route.xy[i0 : i0 + n_ahead]
        for line in ctx.stop_lines[stop]:
            if _segment_distance(ahead, line[0], line[1]).min() <= RED_LIGHT_TOUCH_M:
                red = True
                break
    near = any(_polygon_distance(p) <= OBSTACLE_NEAR_M for p in ctx.obstacles)
    change = False
    if route is not None and ego_future_mask.any():
        d = _polyline_distance(ego_future_xy[ego_future_mask], route.xy)
        change = bool(d.max() > LANE_CHANGE_M)
    return red, near, change


@dataclass(frozen=True)
class MapIndex:
    """Bounding boxes (n, 4) [xmin, ymin, xmax, ymax] (map frame, m) of a scene map's lanes,
    crosswalks, traffic-light stop lines and static obstacles, to crop them around the ego
    cheaply (:func:`crop_scene`); ``drivable`` is the set of vehicle/bus lane ids."""

    lanes: NDArrayF64
    crosswalks: NDArrayF64
    lights: NDArrayF64
    obstacles: NDArrayF64
    drivable: frozenset[str]

    @classmethod
    def of(cls, scene: Scene) -> MapIndex:
        def boxes(polys: list[NDArrayF64]) -> NDArrayF64:
            if not polys:
                return np.zeros((0, 4))
            return np.array([[*p.min(axis=0), *p.max(axis=0)] for p in polys])

        m = scene.map
        return cls(
            boxes([ln.centerline for ln in m.lanes]),
            boxes([c.polygon for c in m.crosswalks]),
            boxes([t.stop_line for t in m.traffic_lights]),
            boxes([o.polygon for o in m.static_obstacles]),
            frozenset(ln.id for ln in m.lanes if ln.lane_type in DRIVABLE),
        )


def _near_boxes(boxes: NDArrayF64, xy: NDArrayF64, radius: float) -> list[int]:
    """Indices of boxes (n, 4) whose distance to the point xy (2,) is <= radius (m)."""
    if not len(boxes):
        return []
    dx = np.maximum(np.maximum(boxes[:, 0] - xy[0], xy[0] - boxes[:, 2]), 0.0)
    dy = np.maximum(np.maximum(boxes[:, 1] - xy[1], xy[1] - boxes[:, 3]), 0.0)
    return np.flatnonzero(np.hypot(dx, dy) <= radius).tolist()


def _route_need_bound(scene: Scene, k: int) -> float:
    """An upper bound (m) on the route length ``extract_request`` asks for at frame k (its
    defaults: ``max(speed, ROUTE_MIN_SPEED) x ROUTE_AHEAD_S`` plus the margin)."""
    tr = scene.tracks
    speed = float(np.hypot(*tr.states[tr.ego_index, k, 3:5]))
    return max(speed, ROUTE_MIN_SPEED) * ROUTE_AHEAD_S + ROUTE_MARGIN_M


def _lanes_crop_is_exact(
    scene: Scene, k: int, kept: list[Lane], index: MapIndex, xy: NDArrayF64
) -> bool:
    """Whether the route ``extract_request`` finds at frame k among ``kept`` (the lanes whose
    box lies within ``LANE_CROP_M``) is provably the one it finds on the whole map.

    It is when (1) an aligned vehicle/bus lane is kept, so the nearest aligned lane and every
    current-lane candidate (within ``TIE_M`` of it) are kept; (2) every successor the route
    search may append is kept: it starts less than the needed route length along the path from
    a candidate, so within (candidate distance + need) of the ego; (3) the same holds for the
    left/right neighbours of every candidate, which must be kept when they are drivable.
    """
    drivable = [ln for ln in kept if ln.lane_type in DRIVABLE]
    if not drivable:
        return False
    dist, heading = _nearest_on_lines(xy, [ln.centerline for ln in drivable])
    ok = np.cos(heading - float(scene.tracks.states[scene.tracks.ego_index, k, 2])) > ALIGN_COS
    if not ok.any():
        return False
    need = _route_need_bound(scene, k)
    limit = dist[ok].min() + TIE_M
    if limit + need > LANE_CROP_M:
        return False
    d_of = {ln.id: float(d) for ln, d in zip(drivable, dist, strict=True)}
    for ln, d, good in zip(drivable, dist, ok, strict=True):
        if not (good and d <= limit):
            continue
        for side in (ln.left_id, ln.right_id):
            if side is None or side not in index.drivable:
                continue
            if side not in d_of or d_of[side] + need > LANE_CROP_M:
                return False
    return True


def crop_scene(scene: Scene, k: int, radius: float, index: MapIndex | None = None) -> Scene:
    """The scene with only the map elements that can matter to ``extract_request`` at frame k.

    Crosswalks, traffic lights and static obstacles are kept when their bounding box lies within
    ``radius`` of the ego (a box is never farther than the outline it bounds, and the request
    keeps exactly the elements whose outline is within ``radius``). Lanes are kept when their box
    lies within ``LANE_CROP_M`` (150 m) and :func:`_lanes_crop_is_exact` proves the route search
    sees the same lanes; otherwise all lanes are kept. Order is kept, arrays are shared, nothing
    is re-validated, so ``extract_request(crop_scene(scene, k, r), k, radius=r)`` equals
    ``extract_request(scene, k, radius=r)`` (checked by the tests on SUMO and AV2 maps).
    """
    index = index or MapIndex.of(scene)
    xy = scene.tracks.states[scene.tracks.ego_index, k, :2]
    m = scene.map
    lanes = m.lanes
    keep = _near_boxes(index.lanes, xy, max(LANE_CROP_M, radius))
    if len(keep) < len(m.lanes):
        kept = [m.lanes[i] for i in keep]
        if _lanes_crop_is_exact(scene, k, kept, index, xy):
            lanes = kept
    cropped = SceneMap(
        lanes=lanes,
        crosswalks=[m.crosswalks[i] for i in _near_boxes(index.crosswalks, xy, radius)],
        traffic_lights=[m.traffic_lights[i] for i in _near_boxes(index.lights, xy, radius)],
        static_obstacles=[m.static_obstacles[i] for i in _near_boxes(index.obstacles, xy, radius)],
    )
    out = copy.copy(scene)
    out.map = cropped
    return out


def _truth_subset(truth: FrameTruth, ego_xy: NDArrayF64, radius: float) -> FrameTruth:
    """The truth with only the agents whose valid future comes within ``radius`` of ``ego_xy``."""
    if not truth.agent_ids:
        return truth
    d = np.linalg.norm(truth.agent_boxes[..., :2] - ego_xy, axis=-1)
    keep = np.flatnonzero((np.where(truth.agent_valid, d, np.inf) <= radius).any(axis=1))
    return dataclasses.replace(
        truth,
        agent_ids=[truth.agent_ids[i] for i in keep],
        agent_boxes=truth.agent_boxes[keep],
        agent_valid=truth.agent_valid[keep],
    )


def truth_to_json(truth: FrameTruth) -> dict[str, Any]:
    """A FrameTruth as a JSON-ready dict (float64 values, exact through orjson)."""
    return {
        "scene_id": truth.scene_id,
        "k": int(truth.k),
        "t": truth.t.tolist(),
        "ego": truth.ego.tolist(),
        "ego_valid": truth.ego_valid.tolist(),
        "agent_ids": list(truth.agent_ids),
        "agent_boxes": truth.agent_boxes.tolist(),
        "agent_valid": truth.agent_valid.tolist(),
    }


def truth_from_json(doc: dict[str, Any], horizon: int) -> FrameTruth:
    """Inverse of :func:`truth_to_json`; ``horizon`` shapes an empty agent block."""
    M = len(doc["agent_ids"])
    return FrameTruth(
        scene_id=doc["scene_id"],
        k=int(doc["k"]),
        t=np.asarray(doc["t"], dtype=np.float64),
        ego=np.asarray(doc["ego"], dtype=np.float64).reshape(-1, 5),
        ego_valid=np.asarray(doc["ego_valid"], dtype=np.bool_),
        agent_ids=list(doc["agent_ids"]),
        agent_boxes=np.asarray(doc["agent_boxes"], dtype=np.float64).reshape(M, horizon, 5),
        agent_valid=np.asarray(doc["agent_valid"], dtype=np.bool_).reshape(M, horizon),
    )


@dataclass
class Window:
    """One featurised window: ``arrays`` (per-window, storage dtypes), and its request record."""

    arrays: dict[str, np.ndarray]
    record: dict[str, Any]


def make_window(
    scene: Scene,
    k: int,
    cfg: WindowConfig,
    source_id: int = 0,
    window: int = 0,
    index: MapIndex | None = None,
    record: bool = True,
) -> Window:
    """Featurise frame ``k`` of ``scene`` for its current ego (see the module docstring).

    ``index`` (:meth:`MapIndex.of` the scene) enables :func:`crop_scene` before the request is
    extracted (the same request, faster on large maps). ``record=False`` skips building the
    request record (``Window.record`` is then empty).

    Raises:
        SceneError, RequestError: the frame cannot be turned into a valid request.
    """
    H, F = cfg.spec.history, cfg.horizon
    src = scene if index is None else crop_scene(scene, k, cfg.radius, index)
    doc = extract_request(src, k, radius=cfg.radius, history=H)
    ctx = DrivingContext.from_request(doc)
    arrays = store_features(featurize(ctx, cfg.spec))
    truth = extract_truth(scene, k, horizon=F)
    pose = ctx.pose

    ego_future = np.zeros((F, 5))
    m = truth.ego_valid
    ego_future[:, 0:2] = pose.inverse_transform_points(truth.ego[:, 0:2])
    ego_future[:, 2] = wrap_angle(truth.ego[:, 2] - pose.yaw)
    ego_future[:, 3:5] = pose.inverse_rotate_vectors(truth.ego[:, 3:5])
    ego_future[~m] = 0.0

    # agent row a -> context agent agent_index[a] -> its id -> its row in the truth
    A = cfg.spec.max_agents
    agent_future = np.zeros((A, F, 2))
    agent_future_mask = np.zeros((A, F), dtype=bool)
    row_of = {tid: i for i, tid in enumerate(truth.agent_ids)}
    pairs = [
        (a, row_of[ctx.agent_ids[i]])
        for a, i in enumerate(arrays["agent_index"].tolist())
        if i >= 0 and ctx.agent_ids[i] in row_of
    ]
    if pairs:
        rows, trows = np.array(pairs).T
        v = truth.agent_valid[trows]
        xy = pose.inverse_transform_points(truth.agent_boxes[trows, :, :2])
        agent_future[rows] = np.where(v[..., None], xy, 0.0)
        agent_future_mask[rows] = v

    red, near, change = window_flags(ctx, ego_future[:, :2], m)
    arrays.update(
        agent_future=agent_future.astype(np.float32),
        agent_future_mask=agent_future_mask,
        ego_future=ego_future.astype(np.float32),
        ego_future_mask=m.copy(),
        source_id=np.int32(source_id),
        frame=np.int32(k),
        ego_track=np.int32(scene.tracks.ego_index),
        window=np.int32(window),
        ego_speed=np.float32(ctx.ego_speed),
        ego_accel=np.float32(ctx.ego_accel),
        num_agents=np.int16(min(ctx.num_agents, np.iinfo(np.int16).max)),
        red_light_ahead=np.bool_(red),
        obstacle_near=np.bool_(near),
        lane_change=np.bool_(change),
    )
    if not record:
        return Window(arrays=arrays, record={})
    ego_xy = scene.tracks.states[scene.tracks.ego_index, k, :2]
    rec = {
        "source_id": int(source_id),
        "window": int(window),
        "frame": int(k),
        "ego_track": int(scene.tracks.ego_index),
        "ego_track_id": scene.tracks.ego_id,
        "scene_id": scene.scene_id,
        "request": doc,
        "truth": truth_to_json(_truth_subset(truth, ego_xy, cfg.truth_radius)),
    }
    return Window(arrays=arrays, record=rec)


# ---------------------------------------------------------------------------------------------
# Tasks: groups of windows of one source, featurised in a worker process
# ---------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Task:
    """Windows ``(ego track, frame)`` of one source; ``first_window`` numbers them in the source.

    ``scene`` is the Scene itself (in-process) or the path of its pickle (worker processes).
    """

    source_id: int
    scene: Scene | str
    windows: tuple[tuple[int, int], ...]
    first_window: int
    request_every: int
    cfg: WindowConfig
    retarget: RetargetFn | None = None


@dataclass
class TaskResult:
    """Stacked arrays of a task's windows, its xz block of request lines, and skipped windows."""

    source_id: int
    arrays: dict[str, np.ndarray]
    block: bytes | None
    block_windows: list[int]
    skipped: list[str]
    seconds: float

    @property
    def num_windows(self) -> int:
        return int(self.arrays["frame"].shape[0]) if self.arrays else 0


_SCENE_CACHE: dict[str, Scene] = {}


def _load_scene(ref: Scene | str) -> Scene:
    if isinstance(ref, Scene):
        return ref
    scene = _SCENE_CACHE.get(ref)
    if scene is None:
        with open(ref, "rb") as fh:
            scene = pickle.load(fh)
        while len(_SCENE_CACHE) >= 2:
            _SCENE_CACHE.pop(next(iter(_SCENE_CACHE)))
        _SCENE_CACHE[ref] = scene
    return scene


def run_task(task: Task) -> TaskResult:
    """Featurise the windows of one task (runs in a worker process or inline)."""
    t0 = time.perf_counter()
    base = _load_scene(task.scene)
    retarget = task.retarget or set_ego
    items: list[dict[str, np.ndarray]] = []
    lines: list[bytes] = []
    block_windows: list[int] = []
    skipped: list[str] = []
    scene, current = base, base.tracks.ego_index
    index = MapIndex.of(base)
    for j, (ego, k) in enumerate(task.windows):
        if ego != current:
            scene, current = retarget(base, ego), ego
        w = task.first_window + j
        keep = task.request_every > 0 and w % task.request_every == 0
        try:
            win = make_window(scene, k, task.cfg, task.source_id, w, index, record=keep)
        except (SceneError, RequestError) as exc:  # the service would reject it too
            skipped.append(f"{base.scene_id} ego {ego} frame {k}: {exc}")
            continue
        items.append(win.arrays)
        if keep:
            lines.append(orjson.dumps(win.record, option=orjson.OPT_SERIALIZE_NUMPY))
            block_windows.append(w)
    arrays = {k: np.stack([it[k] for it in items]) for k in ARRAY_DTYPES} if items else {}
    block = lzma.compress(b"\n".join(lines), preset=1) if lines else None
    return TaskResult(
        task.source_id, arrays, block, block_windows, skipped, time.perf_counter() - t0
    )


def make_tasks(
    source_id: int,
    scene: Scene | str,
    egos_frames: Sequence[tuple[int, Sequence[int]]],
    cfg: WindowConfig,
    request_every: int,
    retarget: RetargetFn | None,
    task_size: int = 128,
) -> list[Task]:
    """Cut a source's windows (ego-major, frames ascending) into tasks of ~``task_size``."""
    flat = [(int(e), int(k)) for e, ks in egos_frames for k in ks]
    return [
        Task(
            source_id=source_id,
            scene=scene,
            windows=tuple(flat[i : i + task_size]),
            first_window=i,
            request_every=request_every,
            cfg=cfg,
            retarget=retarget,
        )
        for i in range(0, len(flat), task_size)
    ]


# ---------------------------------------------------------------------------------------------
# Writer
# ---------------------------------------------------------------------------------------------
_NAME_OK = re.compile(r"[^A-Za-z0-9_.-]+")


def _safe_name(name: str) -> str:
    return _NAME_OK.sub("_", name).strip("._")[:80] or "source"


@dataclass
class _SourceState:
    info: dict[str, Any]
    results: list[TaskResult] = field(default_factory=list)
    buffered: int = 0
    chunks: int = 0
    windows: int = 0
    requests: int = 0
    skipped: int = 0
    done: bool = False


class DatasetWriter:
    """Streams windows into a dataset directory (see the module docstring for the layout).

    Usage: register every source first (:meth:`add_source`, in a fixed order: its index is the
    ``source_id`` stored per window), then :meth:`add` task results of each source in its window
    order (any interleaving of sources), :meth:`end_source` when a source is complete, and
    :meth:`close` to write the manifest. A shard is flushed whenever a source has buffered
    ``shard_size`` windows (at a task boundary) and at :meth:`end_source`.
    """

    def __init__(
        self,
        root: Path,
        cfg: WindowConfig | None = None,
        *,
        shard_size: int = DEFAULT_SHARD_SIZE,
        request_every: dict[str, int] | None = None,
        shuffle: bool = True,
        overwrite: bool = False,
    ) -> None:
        self.root = Path(root)
        if self.root.exists() and any(self.root.iterdir()):
            if not overwrite:
                raise DatasetError(f"{self.root} exists and is not empty (use overwrite)")
            names = {p.name for p in self.root.iterdir()}
            if not names <= {*SPLITS, "manifest.json", "manifest.json.tmp"}:
                raise DatasetError(
                    f"{self.root} holds more than a dataset ({sorted(names)[:5]}): "
                    "refusing to delete it"
                )
            shutil.rmtree(self.root)
        self.root.mkdir(parents=True, exist_ok=True)
        self.cfg = cfg or WindowConfig()
        self.shard_size = int(shard_size)
        self.request_every = {**DEFAULT_REQUEST_EVERY, **(request_every or {})}
        self.shuffle = shuffle
        self.sources: list[_SourceState] = []
        self.shards: dict[str, list[dict[str, Any]]] = {s: [] for s in SPLITS}
        self.skipped_examples: list[str] = []
        self._names: set[str] = set()
        self._shapes = array_shapes(self.cfg)

    def add_source(self, name: str, kind: str, split: str, **info: Any) -> int:
        """Register a source (one scene / network / log); returns its ``source_id``."""
        if split not in SPLITS:
            raise DatasetError(f"split {split!r} not in {SPLITS}")
        safe = _safe_name(name)
        if safe in self._names:
            safe = f"{safe}_{len(self.sources)}"
        self._names.add(safe)
        sid = len(self.sources)
        self.sources.append(
            _SourceState({"id": sid, "name": safe, "kind": kind, "split": split, **info})
        )
        return sid

    def request_every_for(self, source_id: int) -> int:
        return int(self.request_every.get(self.sources[source_id].info["split"], 0))

    def set_info(self, source_id: int, **info: Any) -> None:
        """Add facts about a source (frames, tracks, egos, ...) to its manifest entry."""
        self.sources[source_id].info.update(info)

    def add(self, result: TaskResult) -> None:
        """Append one task's windows to its source (flushes a shard when ``shard_size`` is hit)."""
        st = self.sources[result.source_id]
        if st.done:
            raise DatasetError(f"source {st.info['name']!r} was already ended")
        st.skipped += len(result.skipped)
        room = 20 - len(self.skipped_examples)
        self.skipped_examples.extend(result.skipped[: max(room, 0)])
        if result.num_windows == 0:
            return
        st.results.append(result)
        st.buffered += result.num_windows
        if st.buffered >= self.shard_size:
            self._flush(st)

    def end_source(self, source_id: int) -> None:
        """The source is complete: flush what it has buffered."""
        st = self.sources[source_id]
        if st.results:
            self._flush(st)
        st.done = True

    def _flush(self, st: _SourceState) -> None:
        split = st.info["split"]
        name = f"{st.info['name']}-{st.chunks:03d}"
        st.chunks += 1
        folder = self.root / split / name
        folder.mkdir(parents=True)
        results, st.results, st.buffered = st.results, [], 0
        n = sum(r.num_windows for r in results)
        perm = (
            np.random.default_rng(zlib.crc32(name.encode())).permutation(n)
            if self.shuffle
            else np.arange(n)
        )
        for key, dtype in ARRAY_DTYPES.items():
            a = np.concatenate([r.arrays[key] for r in results])[perm]
            assert a.dtype == dtype and a.shape[1:] == self._shapes[key], (key, a.dtype, a.shape)
            np.save(folder / f"{key}.npy", np.ascontiguousarray(a), allow_pickle=False)
        offsets = [0]
        index: list[tuple[int, int, int]] = []
        with open(folder / "requests.xz.bin", "wb") as fh:
            for r in results:
                if r.block is None:
                    continue
                b = len(offsets) - 1
                index.extend((w, b, i) for i, w in enumerate(r.block_windows))
                fh.write(r.block)
                offsets.append(offsets[-1] + len(r.block))
        np.save(folder / "requests_index.npy", np.array(index, dtype=np.int64).reshape(-1, 3))
        np.save(folder / "requests_blocks.npy", np.array(offsets, dtype=np.int64))
        self.shards[split].append(
            {"name": name, "windows": n, "source_id": st.info["id"], "requests": len(index)}
        )
        st.windows += n
        st.requests += len(index)

    def close(
        self,
        *,
        wall_time_s: float | None = None,
        inputs: dict[str, Any] | None = None,
        split_rule: str = "",
        extra: dict[str, Any] | None = None,
    ) -> dict[str, Any]:
        """End every source, compute the statistics and write ``manifest.json``; returns it."""
        for sid, st in enumerate(self.sources):
            if not st.done:
                self.end_source(sid)
        splits: dict[str, Any] = {}
        for split in SPLITS:
            shards = sorted(self.shards[split], key=lambda s: s["name"])
            srcs = sorted({s["source_id"] for s in shards})
            splits[split] = {
                "windows": int(sum(s["windows"] for s in shards)),
                "requests": int(sum(s["requests"] for s in shards)),
                "sources": len(srcs),
                "shards": shards,
            }
        sources = []
        for st in self.sources:
            sources.append(
                {**st.info, "windows": st.windows, "requests": st.requests, "skipped": st.skipped}
            )
        manifest: dict[str, Any] = {
            "schema": SCHEMA,
            "schema_version": SCHEMA_VERSION,
            "created": datetime.now(UTC).strftime("%Y-%m-%dT%H:%M:%SZ"),
            "window": self.cfg.as_dict(),
            "arrays": {
                k: {"shape": list(self._shapes[k]), "dtype": ARRAY_DTYPES[k].name}
                for k in ARRAY_DTYPES
            },
            "map_types": list(MAP_TYPES),
            "request_every": self.request_every,
            "shuffled_in_shard": self.shuffle,
            "inputs": inputs or {},
            "split_rule": split_rule,
            "sources": sources,
            "counts": {s: splits[s]["windows"] for s in SPLITS},
            "counts_per_source": {st["name"]: st["windows"] for st in sources},
            "splits": splits,
            "skipped_windows": int(sum(st.skipped for st in self.sources)),
            "skipped_examples": self.skipped_examples,
            "generation": {
                "wall_time_s": None if wall_time_s is None else round(float(wall_time_s), 2),
                "machine": {
                    "platform": platform.platform(),
                    "cpus": os.cpu_count(),
                    "python": platform.python_version(),
                },
            },
            **(extra or {}),
        }
        manifest["statistics"] = compute_statistics(DatasetReader(self.root, manifest=manifest))
        manifest["generation"]["size_bytes"] = directory_size(self.root)
        tmp = self.root / "manifest.json.tmp"
        tmp.write_text(json.dumps(manifest, indent=1) + "\n")
        tmp.replace(self.root / "manifest.json")
        return manifest


def directory_size(root: Path) -> int:
    """Total bytes of the files under ``root``."""
    return sum(p.stat().st_size for p in Path(root).rglob("*") if p.is_file())


# ---------------------------------------------------------------------------------------------
# Parallel driver
# ---------------------------------------------------------------------------------------------
@dataclass
class SourceScene:
    """A registered source's scene, the egos (track rows) to cut windows for, and optionally a
    stride of its own (default: the writer's ``WindowConfig.stride``)."""

    source_id: int
    scene: Scene
    egos: Sequence[int]
    stride: int | None = None


def write_scenes(
    writer: DatasetWriter,
    items: Iterable[SourceScene],
    *,
    processes: int = 2,
    retarget: RetargetFn | None = None,
    progress: Callable[[int, int], None] | None = None,
    task_size: int = 128,
) -> dict[str, float]:
    """Featurise every window of every scene into ``writer`` (scenes as they arrive).

    With ``processes > 1`` a pool of that many spawned workers featurises tasks while the next
    scene is produced (e.g. simulated): a scene is pickled once to a temporary file that each
    worker loads and caches. Results are added in each source's window order, so the output does
    not depend on ``processes`` or on timing. ``progress(windows_done, windows_queued)`` is
    called after each task. Returns timing totals (seconds).
    """
    cfg = writer.cfg
    stats = {"task_seconds": 0.0, "windows": 0.0, "sources": 0.0}
    queued = 0

    def plan(item: SourceScene, ref: Scene | str) -> list[Task]:
        tr = item.scene.tracks
        stride = item.stride or cfg.stride
        ef = [
            (e, window_frames(tr.valid[e], cfg.spec.history, cfg.horizon, stride))
            for e in item.egos
        ]
        writer.set_info(
            item.source_id,
            stride=stride,
            scene_id=item.scene.scene_id,
            frames=item.scene.num_frames,
            tracks=tr.num_tracks,
            egos=int(sum(1 for _, ks in ef if ks)),
        )
        return make_tasks(
            item.source_id,
            ref,
            ef,
            cfg,
            writer.request_every_for(item.source_id),
            retarget,
            task_size,
        )

    def consume(res: TaskResult) -> None:
        writer.add(res)
        stats["task_seconds"] += res.seconds
        stats["windows"] += res.num_windows
        if progress:
            progress(int(stats["windows"]), queued)

    if processes <= 1:
        for item in items:
            tasks = plan(item, item.scene)
            queued += sum(len(t.windows) for t in tasks)
            for t in tasks:
                consume(run_task(t))
            writer.end_source(item.source_id)
            stats["sources"] += 1
        return stats

    import multiprocessing as mp

    tmp = Path(tempfile.mkdtemp(prefix="riskmap-scenes-"))
    pending: deque[tuple[int, list[Any], Path]] = deque()
    try:
        with mp.get_context("spawn").Pool(processes) as pool:

            def drain() -> None:
                sid, asyncs, path = pending.popleft()
                for a in asyncs:
                    consume(a.get())
                writer.end_source(sid)
                path.unlink(missing_ok=True)
                stats["sources"] += 1

            for item in items:
                path = tmp / f"scene-{item.source_id}.pkl"
                with open(path, "wb") as fh:
                    pickle.dump(item.scene, fh, protocol=pickle.HIGHEST_PROTOCOL)
                tasks = plan(item, str(path))
                queued += sum(len(t.windows) for t in tasks)
                pending.append(
                    (item.source_id, [pool.apply_async(run_task, (t,)) for t in tasks], path)
                )
                while len(pending) > 1:
                    drain()
            while pending:
                drain()
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return stats


# ---------------------------------------------------------------------------------------------
# Statistics
# ---------------------------------------------------------------------------------------------
def _percentiles(x: np.ndarray, qs: Sequence[float]) -> dict[str, float]:
    if x.size == 0:
        return {}
    out = {"mean": round(float(x.mean()), 4)}
    vals = np.percentile(x.astype(np.float64), qs)
    out.update({f"p{q:g}": round(float(v), 4) for q, v in zip(qs, vals, strict=True)})
    out["max"] = round(float(x.max()), 4)
    return out


def split_statistics(arrays: dict[str, np.ndarray]) -> dict[str, Any]:
    """Statistics of a set of windows from their meta arrays (each (N,))."""
    n = int(arrays["frame"].shape[0])
    if n == 0:
        return {"windows": 0}
    return {
        "windows": n,
        "ego_speed_mps": _percentiles(arrays["ego_speed"], (5, 25, 50, 75, 95)),
        "ego_accel_mps2": _percentiles(arrays["ego_accel"], (1, 5, 25, 50, 75, 95, 99)),
        "agents_per_window": _percentiles(arrays["num_agents"], (5, 25, 50, 75, 95)),
        "share_red_light_ahead_40m": round(float(arrays["red_light_ahead"].mean()), 4),
        "share_static_obstacle_30m": round(float(arrays["obstacle_near"].mean()), 4),
        "share_lane_change": round(float(arrays["lane_change"].mean()), 4),
        "share_stationary_lt_0p5mps": round(float((arrays["ego_speed"] < 0.5).mean()), 4),
    }


STAT_KEYS = (
    "frame",
    "ego_speed",
    "ego_accel",
    "num_agents",
    "red_light_ahead",
    "obstacle_near",
    "lane_change",
)


def compute_statistics(reader: DatasetReader) -> dict[str, Any]:
    """Per split and overall statistics of a dataset (see :func:`split_statistics`)."""
    per: dict[str, dict[str, np.ndarray]] = {}
    for split in SPLITS:
        per[split] = {k: reader.column(split, k) for k in STAT_KEYS}
    out = {s: split_statistics(per[s]) for s in SPLITS}
    out["all"] = split_statistics(
        {k: np.concatenate([per[s][k] for s in SPLITS]) for k in STAT_KEYS}
    )
    return out


# ---------------------------------------------------------------------------------------------
# Reader
# ---------------------------------------------------------------------------------------------
@dataclass
class StoredRequest:
    """A stored plan-v1 request with its truth (map frame) and where it came from."""

    request: dict[str, Any]
    truth: FrameTruth
    source_id: int
    window: int
    frame: int
    ego_track: int
    ego_track_id: str
    scene_id: str

    def context(self) -> DrivingContext:
        """The DrivingContext the service builds from this request."""
        return DrivingContext.from_request(self.request)


class DatasetReader:
    """Read-only access to a dataset directory: memory-mapped arrays and stored requests.

    Window ``i`` of a split is row ``i - start`` of the shard whose range holds it, shards in
    manifest order (sorted by name).
    """

    def __init__(self, root: Path, *, manifest: dict[str, Any] | None = None) -> None:
        self.root = Path(root)
        if manifest is None:
            path = self.root / "manifest.json"
            if not path.is_file():
                raise DatasetError(f"{self.root}: no manifest.json (not a dataset, or incomplete)")
            try:
                manifest = json.loads(path.read_text())
            except json.JSONDecodeError as exc:
                raise DatasetError(f"{path}: not valid JSON ({exc})") from None
        if manifest.get("schema") != SCHEMA or manifest.get("schema_version") != SCHEMA_VERSION:
            raise DatasetError(
                f"{self.root}: schema {manifest.get('schema')!r} v{manifest.get('schema_version')}"
                f", this code reads {SCHEMA!r} v{SCHEMA_VERSION}"
            )
        self.manifest = manifest
        self.horizon = int(manifest["window"]["horizon"])
        self._starts = {
            s: np.concatenate(
                [[0], np.cumsum([sh["windows"] for sh in manifest["splits"][s]["shards"]])]
            ).astype(np.int64)
            for s in SPLITS
        }
        self._maps: dict[tuple[str, int], dict[str, np.ndarray]] = {}
        self._req_index: dict[tuple[str, int], tuple[np.ndarray, np.ndarray]] = {}
        self._block_cache: tuple[tuple[str, int, int], list[bytes]] | None = None

    @property
    def splits(self) -> list[str]:
        """The splits that have windows."""
        return [s for s in SPLITS if self.num_windows(s)]

    def _check_split(self, split: str) -> None:
        if split not in SPLITS:
            raise DatasetError(f"split {split!r} not in {SPLITS}")

    def num_windows(self, split: str) -> int:
        self._check_split(split)
        return int(self._starts[split][-1])

    def shards(self, split: str) -> list[dict[str, Any]]:
        """Manifest entries of the split's shards (name, windows, source_id, requests)."""
        self._check_split(split)
        return list(self.manifest["splits"][split]["shards"])

    def shard_starts(self, split: str) -> np.ndarray:
        """(S + 1,) int64: first global index of each shard, then the split's length."""
        self._check_split(split)
        return self._starts[split]

    def shard_arrays(self, split: str, shard: int) -> dict[str, np.ndarray]:
        """Every array of one shard, memory-mapped read-only (leading axis = windows)."""
        key = (split, shard)
        if key not in self._maps:
            folder = self.root / split / self.shards(split)[shard]["name"]
            out = {}
            for name in ARRAY_DTYPES:
                path = folder / f"{name}.npy"
                try:
                    out[name] = np.load(path, mmap_mode="r", allow_pickle=False)
                except (OSError, ValueError) as exc:
                    raise DatasetError(f"{path}: cannot read ({exc})") from None
            self._maps[key] = out
        return self._maps[key]

    def locate(self, split: str, index: int) -> tuple[int, int]:
        """(shard, row) of global window ``index`` of a split."""
        n = self.num_windows(split)
        if not 0 <= index < n:
            raise IndexError(f"window {index} outside 0..{n - 1} of split {split!r}")
        shard = int(np.searchsorted(self._starts[split], index, side="right")) - 1
        return shard, int(index - self._starts[split][shard])

    def window(self, split: str, index: int) -> dict[str, np.ndarray]:
        """All arrays of one window (copies, storage dtypes)."""
        shard, row = self.locate(split, index)
        return {k: np.array(v[row]) for k, v in self.shard_arrays(split, shard).items()}

    def read(
        self, split: str, start: int, stop: int, keys: Iterable[str] | None = None
    ) -> dict[str, np.ndarray]:
        """Windows ``start:stop`` of a split as arrays (contiguous reads; may span shards)."""
        keys = list(keys or ARRAY_DTYPES)
        n = self.num_windows(split)
        start, stop = max(0, start), min(stop, n)
        parts: dict[str, list[np.ndarray]] = {k: [] for k in keys}
        st = self._starts[split]
        i = start
        while i < stop:
            shard = int(np.searchsorted(st, i, side="right")) - 1
            end = min(stop, int(st[shard + 1]))
            arrs = self.shard_arrays(split, shard)
            for k in keys:
                parts[k].append(arrs[k][i - st[shard] : end - st[shard]])
            i = end
        return {
            k: (np.concatenate(v) if len(v) != 1 else np.asarray(v[0]))
            if v
            else np.zeros((0, *self.manifest["arrays"][k]["shape"]), ARRAY_DTYPES[k])
            for k, v in parts.items()
        }

    def column(self, split: str, key: str) -> np.ndarray:
        """One array over the whole split (read into memory), e.g. ``source_id``."""
        return self.read(split, 0, self.num_windows(split), [key])[key]

    # --- stored requests
    def _requests(self, split: str, shard: int) -> tuple[np.ndarray, np.ndarray]:
        key = (split, shard)
        if key not in self._req_index:
            folder = self.root / split / self.shards(split)[shard]["name"]
            index = np.load(folder / "requests_index.npy")
            blocks = np.load(folder / "requests_blocks.npy")
            self._req_index[key] = (index, blocks)
        return self._req_index[key]

    def request_indices(self, split: str) -> np.ndarray:
        """Global window indices (sorted) of the split's windows with a stored request."""
        out = []
        for shard in range(len(self.shards(split))):
            index, _ = self._requests(split, shard)
            if not len(index):
                continue
            window = self.shard_arrays(split, shard)["window"]
            rows = np.flatnonzero(np.isin(np.asarray(window), index[:, 0]))
            out.append(rows + self._starts[split][shard])
        return np.sort(np.concatenate(out)) if out else np.zeros(0, np.int64)

    def request(self, split: str, index: int) -> StoredRequest:
        """The stored request of global window ``index`` (KeyError if it has none)."""
        shard, row = self.locate(split, index)
        w = int(self.shard_arrays(split, shard)["window"][row])
        req_index, blocks = self._requests(split, shard)
        hit = np.flatnonzero(req_index[:, 0] == w)
        if not hit.size:
            raise KeyError(f"window {index} of split {split!r} has no stored request")
        _, b, line = (int(v) for v in req_index[hit[0]])
        cache_key = (split, shard, b)
        if self._block_cache is None or self._block_cache[0] != cache_key:
            path = self.root / split / self.shards(split)[shard]["name"] / "requests.xz.bin"
            with open(path, "rb") as fh:
                fh.seek(int(blocks[b]))
                raw = fh.read(int(blocks[b + 1] - blocks[b]))
            try:
                lines = lzma.decompress(raw).split(b"\n")
            except lzma.LZMAError as exc:
                raise DatasetError(f"{path}: block {b} is corrupt ({exc})") from None
            self._block_cache = (cache_key, lines)
        rec = orjson.loads(self._block_cache[1][line])
        return StoredRequest(
            request=rec["request"],
            truth=truth_from_json(rec["truth"], self.horizon),
            source_id=int(rec["source_id"]),
            window=int(rec["window"]),
            frame=int(rec["frame"]),
            ego_track=int(rec["ego_track"]),
            ego_track_id=str(rec["ego_track_id"]),
            scene_id=str(rec["scene_id"]),
        )

    def iter_requests(self, split: str) -> Iterator[tuple[int, StoredRequest]]:
        """(global index, stored request) of every stored request of a split."""
        for i in self.request_indices(split):
            yield int(i), self.request(split, int(i))


def hash_arrays(root: Path) -> str:
    """SHA-256 over every shard file except the manifest (the reproducibility fingerprint)."""
    import hashlib

    h = hashlib.sha256()
    root = Path(root)
    for p in sorted(root.rglob("*")):
        if p.is_file() and p.name != "manifest.json":
            h.update(str(p.relative_to(root)).encode())
            h.update(p.read_bytes())
    return h.hexdigest()
