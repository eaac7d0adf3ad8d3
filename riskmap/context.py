"""The driving context of one planning cycle, in the ego frame at t = 0.

``DrivingContext.from_request`` turns a plan-v1 request (a validated :class:`PlanRequest` or a
raw decoded document) into arrays: the ego and agent histories resampled onto the 0.1 s grid
``t = -1.5, -1.4, ..., 0`` (16 steps) with validity masks, agents padded into arrays, and the map
in the ego frame. The ego frame has its origin at the ego's box centre at t = 0 and +x along its
yaw; ``pose`` maps ego-frame points back into the request's map frame.

Resampling rule (documented in docs/api.md): a grid time is valid when two rows bracket it no
more than ``MAX_GAP_S`` apart (values linearly interpolated, yaw along the shorter arc), or when a
row lies within ``SNAP_S`` of it (position moved with that row's velocity). Anything else is a
gap and is masked, never invented.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, cast

import numpy as np

from riskmap.contract import (
    AGENT_TYPES,
    DT,
    LIGHT_STATES,
    MAX_HISTORY_ROWS,
    POLYLINE_LENGTH_LIMIT_M,
    PlanRequest,
    parse_request,
)
from riskmap.errors import RequestError
from riskmap.estimation import MotionFitConfig, fit_motion
from riskmap.geometry.polygon import enclosing_polygon
from riskmap.geometry.polyline import DEDUPE_EPS, ReferenceLine, arc_length
from riskmap.geometry.se2 import SE2, wrap_angle
from riskmap.types import NDArrayBool, NDArrayF64, NDArrayInt

HISTORY_STEPS = MAX_HISTORY_ROWS  # 16 steps on the 0.1 s grid
HISTORY_T: NDArrayF64 = np.round(np.arange(-(HISTORY_STEPS - 1), 1) * DT, 10)  # (16,)
MAX_GAP_S = 0.15
SNAP_S = 0.05
DEFAULT_SPEED_LIMIT = 13.9  # m/s (50 km/h) where a route line has none
MOTION_FIT = MotionFitConfig()
DEGENERATE_OBSTACLE_M = 0.1  # a static obstacle of < 3 distinct points: this far around them


def _inflate(points: NDArrayF64, r: float) -> NDArrayF64:
    """(P, 2) points -> (4P, 2): each moved by ``r`` along +x, -x, +y, -y (same frame, m)."""
    offsets = np.array([[r, 0.0], [-r, 0.0], [0.0, r], [0.0, -r]])
    return cast(NDArrayF64, (points[:, None, :] + offsets[None]).reshape(-1, 2))


@dataclass(frozen=True)
class ContextLimits:
    """Upper bounds on what one request may carry; beyond them inputs are clipped with a warning
    (the nearest agents / map elements to the ego are kept)."""

    max_agents: int = 128
    max_polylines: int = 256
    max_points: int = 2000
    # static obstacle outlines with more vertices are replaced by the 32-gon of supporting lines
    # around them (d_sdf costs O(vertices) per sample point): conservative, within 0.5 %
    max_obstacle_vertices: int = 32


def resample_rows(rows: NDArrayF64) -> tuple[NDArrayF64, NDArrayBool]:
    """Resample state rows onto the 0.1 s history grid.

    Args:
        rows: (K, 6) [t, x, y, yaw, vx, vy] with t strictly increasing (s, m, rad, m/s), any frame.

    Returns:
        states (16, 5) [x, y, yaw, vx, vy] at ``HISTORY_T`` (zeros where invalid) and mask (16,).
    """
    states, mask = resample_many([rows])
    return states[0], mask[0]


def resample_many(rows: list[NDArrayF64]) -> tuple[NDArrayF64, NDArrayBool]:
    """:func:`resample_rows` for N histories at once (one pass over padded arrays).

    Args:
        rows: N arrays (K_i, 6) [t, x, y, yaw, vx, vy], each with t strictly increasing.

    Returns:
        states (N, 16, 5) [x, y, yaw, vx, vy] at ``HISTORY_T`` (zeros where invalid) and mask
        (N, 16).
    """
    n, g = len(rows), HISTORY_T
    if n == 0:
        return np.zeros((0, len(g), 5)), np.zeros((0, len(g)), dtype=bool)
    counts = np.array([len(r) for r in rows])
    padded = np.zeros((n, int(counts.max()), 6))
    padded[:, :, 0] = np.inf  # padding sorts after every grid time
    for i, r in enumerate(rows):
        padded[i, : len(r)] = r
    t = padded[:, :, 0]  # (N, K)
    j = np.sum(t[:, None, :] < g[None, :, None], axis=2)  # (N, 16) first row with t >= g
    last = (counts - 1)[:, None]
    lo = np.clip(j - 1, 0, last)
    hi = np.clip(j, 0, last)
    has_lo, has_hi = j - 1 >= 0, j < counts[:, None]
    t_lo, t_hi = np.take_along_axis(t, lo, axis=1), np.take_along_axis(t, hi, axis=1)
    bracket = has_lo & has_hi & (t_hi - t_lo <= MAX_GAP_S + 1e-9)
    # nearest row for snapping
    near = np.where(np.abs(t_lo - g) <= np.abs(t_hi - g), lo, hi)
    t_near = np.take_along_axis(t, near, axis=1)
    snap = np.abs(t_near - g) <= SNAP_S + 1e-9
    span = np.where(bracket, t_hi - t_lo, 1.0)
    f = np.where(bracket, (g - t_lo) / np.maximum(span, 1e-9), 0.0)[..., None]  # (N, 16, 1)
    vals = padded[:, :, 1:]

    def at(idx: NDArrayInt) -> NDArrayF64:
        return np.take_along_axis(vals, idx[..., None], axis=1)  # (N, 16, 5)

    a, b = at(lo), at(hi)
    interp = a + f * (b - a)
    interp[..., 2] = a[..., 2] + f[..., 0] * wrap_angle(b[..., 2] - a[..., 2])
    moved = at(near)
    moved[..., 0:2] += moved[..., 3:5] * (g - t_near)[..., None]
    out = np.where(bracket[..., None], interp, np.where(snap[..., None], moved, 0.0))
    mask = bracket | snap
    out[..., 2] = np.where(mask, wrap_angle(out[..., 2]), 0.0)
    return out, mask


def _transform_states(states: NDArrayF64, mask: NDArrayBool, pose: SE2) -> NDArrayF64:
    """Map-frame states (..., 5) [x, y, yaw, vx, vy] -> ego frame, zero where ``mask`` is False."""
    out = np.empty_like(states)
    out[..., 0:2] = pose.inverse_transform_points(states[..., 0:2])
    out[..., 2] = wrap_angle(states[..., 2] - pose.yaw)
    out[..., 3:5] = pose.inverse_rotate_vectors(states[..., 3:5])
    return np.where(mask[..., None], out, 0.0)


@dataclass
class DrivingContext:
    """One planning cycle's inputs in the ego frame at t = 0 (metres, radians, m/s).

    Attributes:
        pose: ego pose at t = 0 in the map frame (ego -> map).
        ego_states: (16, 5) [x, y, yaw, vx, vy] on ``HISTORY_T``; ego_mask (16,) bool.
        ego_size: (2,) [length, width].
        ego_speed, ego_accel, ego_yaw_rate: the current motion (m/s, m/s^2, rad/s), fitted over
            the history rows (:func:`riskmap.estimation.fit_motion`: robust to a velocity
            report half a step late and to noise; 0 acceleration and yaw rate with one row).
        agent_ids: N ids; agent_states (N, 16, 5); agent_mask (N, 16); agent_types (N,) int codes
            of ``AGENT_TYPES``; agent_sizes (N, 2) [length, width].
        routes: R reference lines (current lane first), route_ids, route_speed_limits (R,) m/s
            (``DEFAULT_SPEED_LIMIT`` where the request gave none), route_points: the raw
            centrelines (P_r, 2); route_source (R,): each one's index in the request's
            ``map.route`` (a degenerate line is dropped while a usable one remains).
        lanes, crosswalks, obstacles: lists of (P, 2) polylines / polygons with their ids.
        stop_lines (K, 2, 2) and light_states (K,) int codes of ``LIGHT_STATES``.
        warnings: what was clipped, and the degenerate map elements dropped (or, for static
            obstacles, replaced by the small polygon around their points).
    """

    pose: SE2
    ego_states: NDArrayF64
    ego_mask: NDArrayBool
    ego_size: NDArrayF64
    ego_speed: float
    ego_accel: float
    ego_yaw_rate: float
    agent_ids: list[str]
    agent_states: NDArrayF64
    agent_mask: NDArrayBool
    agent_types: NDArrayInt
    agent_sizes: NDArrayF64
    route_ids: list[str]
    route_points: list[NDArrayF64]
    routes: list[ReferenceLine]
    route_speed_limits: NDArrayF64
    lane_ids: list[str] = field(default_factory=list)
    lanes: list[NDArrayF64] = field(default_factory=list)
    crosswalk_ids: list[str] = field(default_factory=list)
    crosswalks: list[NDArrayF64] = field(default_factory=list)
    light_ids: list[str] = field(default_factory=list)
    stop_lines: NDArrayF64 = field(default_factory=lambda: np.zeros((0, 2, 2)))
    light_states: NDArrayInt = field(default_factory=lambda: np.zeros(0, dtype=np.int64))
    obstacle_ids: list[str] = field(default_factory=list)
    obstacles: list[NDArrayF64] = field(default_factory=list)
    warnings: list[str] = field(default_factory=list)
    # index into the request's map.route of each of ``routes`` (a degenerate line is dropped)
    route_source: NDArrayInt = field(default_factory=lambda: np.zeros(0, dtype=np.int64))

    @property
    def num_agents(self) -> int:
        return len(self.agent_ids)

    @property
    def agent_last_index(self) -> NDArrayInt:
        """(N,) index of each agent's last valid history step (the last step, 15, where it has
        none: its states there are zeros and ``agent_mask.any(axis=1)`` is False)."""
        mask = self.agent_mask
        return cast(NDArrayInt, mask.shape[1] - 1 - np.argmax(mask[:, ::-1], axis=1))

    @property
    def agent_current(self) -> NDArrayF64:
        """(N, 5) each agent's state at its last valid history step (ego frame)."""
        return self.agent_states[np.arange(self.num_agents), self.agent_last_index]

    @classmethod
    def from_request(
        cls, request: PlanRequest | dict[str, Any], limits: ContextLimits | None = None
    ) -> DrivingContext:
        """Build the context from a plan-v1 request (validated model or raw document).

        Raises:
            RequestError: naming every bad field; nothing half-built is returned.
        """
        req = parse_request(request)
        return _build(req, limits or ContextLimits())


def _clip_nearest(
    items: list[Any], centres: NDArrayF64, limit: int, what: str, warnings: list[str]
) -> list[int]:
    """Indices of the ``limit`` items whose centres (n, 2) are nearest the origin, in order."""
    if len(items) <= limit:
        return list(range(len(items)))
    order = np.argsort(np.linalg.norm(centres, axis=1), kind="stable")[:limit]
    warnings.append(f"{what}: {len(items)} given, the {limit} nearest to the ego were kept")
    return sorted(order.tolist())


def _build(req: PlanRequest, limits: ContextLimits) -> DrivingContext:
    ego_rows = np.asarray(req.ego.states, dtype=np.float64)
    pose = SE2(float(ego_rows[-1, 1]), float(ego_rows[-1, 2]), float(ego_rows[-1, 3]))
    warnings: list[str] = []

    ego_states, ego_mask = resample_rows(ego_rows)
    ego_states = _transform_states(ego_states, ego_mask, pose)
    motion = fit_motion(HISTORY_T, ego_states, ego_mask, MOTION_FIT)
    speed, ego_accel, ego_yaw_rate = motion.speed, motion.accel, motion.yaw_rate

    # --- agents, nearest first if clipped
    agents = req.agents
    last_xy = (
        np.array([a.states[-1][1:3] for a in agents], dtype=np.float64).reshape(-1, 2)
        if agents
        else np.zeros((0, 2))
    )
    keep = _clip_nearest(
        agents, pose.inverse_transform_points(last_xy), limits.max_agents, "agents", warnings
    )
    n = len(keep)
    agent_states, agent_mask = resample_many(
        [np.asarray(agents[i].states, dtype=np.float64) for i in keep]
    )
    agent_states = _transform_states(agent_states, agent_mask, pose)
    type_code = {t: i for i, t in enumerate(AGENT_TYPES)}
    agent_types = np.array([type_code[agents[i].type] for i in keep], dtype=np.int64)
    agent_sizes = np.array([[agents[i].length, agents[i].width] for i in keep]).reshape(n, 2)

    # --- map
    def to_ego(
        polylines: list[list[tuple[float, float]]], field: str, key: str, min_pts: int
    ) -> tuple[list[NDArrayF64], list[int]]:
        """Polylines (map frame) -> ego frame without consecutive duplicates, all in one pass,
        and the indices of the degenerate ones (fewer than ``min_pts`` distinct points); one
        over ``max_points`` raises, naming ("map", field, i, key)."""
        if not polylines:
            return [], []
        lens = np.array([len(p) for p in polylines])
        over = np.flatnonzero(lens > limits.max_points)
        if len(over):
            i = int(over[0])
            loc = ("map", field, i, key)
            raise RequestError.single(loc, f"at most {limits.max_points} points, got {lens[i]}")
        flat = np.asarray([pt for p in polylines for pt in p], dtype=np.float64).reshape(-1, 2)
        ego = pose.inverse_transform_points(flat)
        starts = np.concatenate(([0], np.cumsum(lens)[:-1]))
        keep = np.ones(len(ego), dtype=bool)
        keep[1:] = np.linalg.norm(np.diff(ego, axis=0), axis=1) > DEDUPE_EPS
        keep[starts] = True  # each polyline's first point
        distinct = np.add.reduceat(keep, starts)
        return np.split(ego[keep], np.cumsum(distinct)[:-1]), np.flatnonzero(
            distinct < min_pts
        ).tolist()

    def dropped(what: str, bad: list[int], why: str, action: str = "dropped") -> None:
        """One warning per map list for its degenerate elements (the first 8 indices named)."""
        if bad:
            shown = ", ".join(str(i) for i in bad[:8]) + (", ..." if len(bad) > 8 else "")
            n = len(bad)
            warnings.append(
                f"{what}: {n} degenerate element{'s' if n > 1 else ''} {action} ({why}): {shown}"
            )

    m = req.map
    route_all, route_bad = to_ego([r.centerline for r in m.route], "route", "centerline", 2)
    if len(route_bad) == len(route_all):  # no usable reference line: planning is impossible
        raise RequestError.single(
            ("map", "route", route_bad[0], "centerline"), "needs at least 2 distinct points"
        )
    dropped("map.route", route_bad, "fewer than 2 distinct points")
    route_keep = sorted(set(range(len(route_all))) - set(route_bad))
    route_points = [route_all[i] for i in route_keep]
    for i, pts in zip(route_keep, route_points, strict=True):  # resampled every 0.5 m
        length = float(arc_length(pts)[-1])
        if length > POLYLINE_LENGTH_LIMIT_M:
            raise RequestError.single(
                ("map", "route", i, "centerline"),
                f"at most {POLYLINE_LENGTH_LIMIT_M:g} m long, got {length:.0f} m",
            )
    routes = [ReferenceLine.from_points(p) for p in route_points]
    limits_v = np.array(
        [m.route[i].speed_limit or DEFAULT_SPEED_LIMIT for i in route_keep], dtype=np.float64
    )

    budget = limits.max_polylines - len(routes)
    lanes, lanes_bad = to_ego([x.centerline for x in m.lanes], "lanes", "centerline", 2)
    cws, cws_bad = to_ego([x.polygon for x in m.crosswalks], "crosswalks", "polygon", 3)
    obs, obs_bad = to_ego([x.polygon for x in m.static_obstacles], "static_obstacles", "polygon", 3)
    lights, lights_bad = to_ego(
        [x.stop_line for x in m.traffic_lights], "traffic_lights", "stop_line", 2
    )
    dropped("map.lanes", lanes_bad, "fewer than 2 distinct points")
    dropped("map.crosswalks", cws_bad, "fewer than 3 distinct points")
    dropped("map.traffic_lights", lights_bad, "a stop line of zero length")
    # a degenerate obstacle outline is still something in the way: kept as the small polygon
    # around its points (an obstacle dropped would be one the planner drives into)
    for i in obs_bad:
        obs[i] = enclosing_polygon(_inflate(obs[i], DEGENERATE_OBSTACLE_M), 8)
    dropped(
        "map.static_obstacles",
        obs_bad,
        "fewer than 3 distinct points",
        f"kept as the 8-gon {DEGENERATE_OBSTACLE_M:g} m around their points",
    )
    usable = {
        "map.lanes": set(lanes_bad),
        "map.crosswalks": set(cws_bad),
        "map.traffic_lights": set(lights_bad),
        "map.static_obstacles": set(),
    }

    def nearest(polys: list[NDArrayF64]) -> NDArrayF64:
        if not polys:
            return np.zeros((0, 2))
        return np.array([p[np.argmin(np.linalg.norm(p, axis=1))] for p in polys])

    groups = [
        ("map.static_obstacles", obs),
        ("map.traffic_lights", lights),
        ("map.crosswalks", cws),
        ("map.lanes", lanes),
    ]
    kept: dict[str, list[int]] = {}
    for name, polys in groups:  # obstacles and lights have priority over context lanes
        idx = [i for i in range(len(polys)) if i not in usable[name]]
        room = max(budget, 0)
        centres = nearest([polys[i] for i in idx]) if len(idx) > room else np.zeros((0, 2))
        k = _clip_nearest(idx, centres, room, name, warnings)  # centres only to clip
        kept[name] = [idx[j] for j in k]
        budget -= len(k)

    n_max = limits.max_obstacle_vertices
    for i in kept["map.static_obstacles"]:
        if len(obs[i]) > n_max:
            warnings.append(
                f"map.static_obstacles.{i}: {len(obs[i])} vertices, replaced by the {n_max}-gon "
                f"around them (at most {n_max} per obstacle)"
            )
            obs[i] = enclosing_polygon(obs[i], n_max)

    light_code = {s: i for i, s in enumerate(LIGHT_STATES)}
    kl = kept["map.traffic_lights"]
    return DrivingContext(
        pose=pose,
        ego_states=ego_states,
        ego_mask=ego_mask,
        ego_size=np.array([req.ego.length, req.ego.width]),
        ego_speed=speed,
        ego_accel=ego_accel,
        ego_yaw_rate=ego_yaw_rate,
        agent_ids=[agents[i].id for i in keep],
        agent_states=agent_states,
        agent_mask=agent_mask,
        agent_types=agent_types,
        agent_sizes=agent_sizes,
        route_ids=[m.route[i].id for i in route_keep],
        route_points=route_points,
        routes=routes,
        route_speed_limits=limits_v,
        lane_ids=[m.lanes[i].id for i in kept["map.lanes"]],
        lanes=[lanes[i] for i in kept["map.lanes"]],
        crosswalk_ids=[m.crosswalks[i].id for i in kept["map.crosswalks"]],
        crosswalks=[cws[i] for i in kept["map.crosswalks"]],
        light_ids=[m.traffic_lights[i].id for i in kl],
        stop_lines=np.array([lights[i] for i in kl]).reshape(len(kl), 2, 2),
        light_states=np.array([light_code[m.traffic_lights[i].state] for i in kl], dtype=np.int64),
        obstacle_ids=[m.static_obstacles[i].id for i in kept["map.static_obstacles"]],
        obstacles=[obs[i] for i in kept["map.static_obstacles"]],
        warnings=warnings,
        route_source=np.array(route_keep, dtype=np.int64),
    )
