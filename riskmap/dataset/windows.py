"""One window: frame ``k`` of a scene as the stored arrays and request record (flags, cropping,
the truth as JSON)."""

from __future__ import annotations

import copy
import dataclasses
from dataclasses import dataclass
from typing import Any

import numpy as np

from riskmap.context import DrivingContext
from riskmap.dataset.schema import (
    LANE_CHANGE_M,
    LANE_CROP_M,
    OBSTACLE_NEAR_M,
    RED_LIGHT_AHEAD_M,
    RED_LIGHT_TOUCH_M,
    ROUTE_AHEAD_S,
    ROUTE_MARGIN_M,
    WindowConfig,
    store_features,
)
from riskmap.extract import (
    ALIGN_COS,
    DRIVABLE,
    ROUTE_MIN_SPEED,
    TIE_M,
    FrameTruth,
    extract_request,
    extract_truth,
)
from riskmap.features import featurize
from riskmap.geometry.polygon import pad_polygons, signed_distance
from riskmap.geometry.polyline import nearest_on_polylines, segment_distance
from riskmap.geometry.se2 import wrap_angle
from riskmap.scene import Lane, Scene, SceneMap
from riskmap.types import NDArrayBool, NDArrayF64


def set_ego(scene: Scene, track: int) -> Scene:
    """The same scene with track row ``track`` as the ego (arrays shared, nothing else changed)."""
    if track == scene.tracks.ego_index:
        return scene
    tracks = dataclasses.replace(scene.tracks, ego_index=int(track))
    return dataclasses.replace(scene, tracks=tracks)


def vehicle_tracks(scene: Scene) -> list[int]:
    """Rows of the scene's vehicle tracks (``types == 0``), the egos of a simulated scene."""
    return np.flatnonzero(scene.tracks.types == 0).tolist()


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
        lines = ctx.stop_lines[stop]  # (L, 2, 2)
        red = bool(segment_distance(ahead, lines[:, 0], lines[:, 1])[0].min() <= RED_LIGHT_TOUCH_M)
    near = False
    if ctx.obstacles:
        polys, _ = pad_polygons(ctx.obstacles)  # (O, V, 2); the ego box centre is the origin
        near = bool(np.any(signed_distance(np.zeros((len(polys), 2)), polys) <= OBSTACLE_NEAR_M))
    change = False
    if route is not None and ego_future_mask.any():
        d = segment_distance(ego_future_xy[ego_future_mask], route.xy[:-1], route.xy[1:])[0]
        d = d.min(axis=1)  # (F',) to the nearest segment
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
    dist, heading = nearest_on_polylines(xy, [ln.centerline for ln in drivable])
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

    arrays: dict[str, np.ndarray | np.generic]  # arrays and the per-window numpy scalars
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
    arrays: dict[str, np.ndarray | np.generic] = dict(store_features(featurize(ctx, cfg.spec)))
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
