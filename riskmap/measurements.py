"""Raw measurements at every sample point (paper III-D), ego frame, t = 0.1 ... 3.0 s.

For S lattice samples and T = 30 steps:

- ``d_ref`` (S, T) m: distance from the ego box centre to the closest route centreline (each
  line extended straight beyond its ends).
- ``d_sdf`` (S, T) m: signed distance from the ego's multi-circle footprint to the closest static
  obstacle polygon, negative when a circle penetrates it; clipped at ``D_SDF_MAX`` (farther
  obstacles are reported as ``D_SDF_MAX``).
- ``d_tl`` (S, T) m: signed distance from the ego's front to the stop line of a red or yellow
  light on the sample's way, positive before the line and negative once crossed; ``D_TL_NONE``
  where no such line is on the way. "On the way": the front point's projection falls within the
  stop line (extended at each open end by the ego's half width less ``STOP_LINE_OVERLAP_M``, at
  least ``STOP_LINE_MARGIN``; by ``STOP_LINE_MARGIN`` only where another lane's stop line
  continues the bar) and the sample has not passed beside it.
- ``p_col`` (S, T): probability that the ego box overlaps any agent's box at that step, under
  the agents' predicted SeqMVN mixtures (both footprints counted exactly: the set of agent
  centres that collide is the Minkowski sum of the two boxes, an octagon, and the Gaussian mass
  in it is integrated numerically). Agents combine as independent: 1 - prod(1 - P_agent).
- ``accel`` (S, T) m/s^2, ``yaw_rate`` (S, T) rad/s, ``speed`` (S, T) m/s: smoothness and speed.
- ``too_close`` (S,) bool: the sample ends the horizon too close behind an agent ahead to stop
  behind it should that agent brake hard (:func:`following_violation`).
"""

from __future__ import annotations

import functools
from dataclasses import dataclass, fields

import numpy as np

from riskmap import _kernels
from riskmap.context import DrivingContext
from riskmap.contract import AGENT_TYPES, DT, TRAJECTORY_STEPS, AgentType
from riskmap.geometry.footprint import CircleFootprint
from riskmap.geometry.polygon import pad_polygons, signed_distance
from riskmap.geometry.polyline import segment_distance
from riskmap.lattice import Lattice
from riskmap.prediction import Prediction
from riskmap.types import NDArrayBool, NDArrayF32, NDArrayF64, NDArrayInt

D_SDF_MAX = 3.0  # m (the hand-set risk there is 2 * exp(-6) = 0.005)
D_TL_NONE = 100.0  # m
STOP_LINE_MARGIN = 0.5  # m: the least a line is extended at each end
# A line's ends are extended by the ego's half width less this overlap (at least by
# STOP_LINE_MARGIN): a front whose edge still overlaps the line by this much crosses it. Measured
# from the front's centre only, a braking plan could slip past the end of a short (one-lane)
# line by drifting to the lane edge (found by the kinematic loop with noisy positions).
STOP_LINE_OVERLAP_M = 0.2
STOP_BAR_GAP_M = 0.5  # m: another stop line this near an end, and this near the line, continues it
STOP_LINE_MIN_FACING = 0.5  # cos of the largest angle between the ego heading and a line normal
BLOCK_ELEMENTS = 1 << 21  # elements per block of a gate's temporaries (8 MB of float32)
PAIR_BLOCK = 1 << 12  # (sample, step, agent) triples integrated per block (x modes): 4096
# (<= 24576 pairs) ran 26 % faster than 32768 in numpy (smaller temporaries), same values
# m: a cyclist or pedestrian counts this much larger on every side in the collision
# probability, so that the ego passes one with room (rules ask 1-1.5 m) instead of at contact:
# a closed-loop ego overtook a cyclist in a left turn 0.14 m from its side, and the cyclist's
# turn closed the gap (``grid`` seed 2, both estimations)
VRU_CLEARANCE_M = 0.5
VRU_TYPES = (AgentType.pedestrian, AgentType.cyclist)
GATE_SIGMAS = 3.5  # agent Gaussians are ignored beyond this many sigmas from the footprint
RED, YELLOW = 0, 1  # LIGHT_STATES codes
# When a red or yellow stop line binds (crossing it is a hard constraint): a red line while the
# ego can still stop before it braking as hard as it may in an emergency (EMERGENCY_DECEL, reached
# at EMERGENCY_JERK after one cycle of latency, from its current acceleration); a yellow line
# while it can stop comfortably (COMFORT_DECEL, the yellow dilemma zone being where it cannot)
EMERGENCY_DECEL = 8.0  # m/s^2
EMERGENCY_JERK = 20.0  # m/s^3
COMFORT_DECEL = 3.0  # m/s^2
# a binding line allows only samples that leave a stop no harder than the one possible now (or
# than COMFORT_DECEL, whichever is more, with this much slack): braking that has begun is never
# given up for a later, harder stop, and a stop that can be comfortable stays comfortable
STOP_DECEL_SLACK = 1.0
# an ego that has (nearly) stopped for a binding line holds: below STOP_HOLD_SPEED and within
# STOP_HOLD_M of the buffer, samples may not speed up and must end the horizon stopped (a
# replanned creep each cycle, and a speed estimate that drifts at standstill, would otherwise
# edge it onto the line)
STOP_HOLD_SPEED = 1.0  # m/s
STOP_HOLD_M = 5.0  # m
# a binding line excludes samples whose front comes nearer than this (or, for an ego already
# nearer, that move its front on by more than STOP_LINE_CREEP_M): a stopped ego waits short of
# the line instead of creeping onto it cycle after cycle
# a slow ego whose front is just past a red or yellow line (it crept on, or a noisy position
# puts it there) holds: the line still binds within this distance behind the front
PAST_LINE_HOLD_M = 0.5
STOP_LINE_BUFFER_M = 0.3
STOP_LINE_CREEP_M = 0.02
# a sample must end (t = 3 s) far enough behind every agent ahead in its corridor to stop behind
# it even if that agent brakes hard: gap >= v_ego^2 / (2 FOLLOW_EGO_DECEL)
# - v_agent^2 / (2 FOLLOW_AGENT_DECEL) + FOLLOW_MIN_GAP_M (for the modes of at least
# FOLLOW_MODE_PROB); otherwise the horizon ends in a collision the next cycles cannot avoid
FOLLOW_EGO_DECEL = 6.0  # m/s^2
FOLLOW_AGENT_DECEL = 8.0  # m/s^2
FOLLOW_MIN_GAP_M = 1.0
FOLLOW_MODE_PROB = 0.15
FOLLOW_LATERAL_MARGIN_M = 0.3
# the gap never needs to be less than this (a stop behind a standing car ends this far back);
# only samples that stand still (move less than FOLLOW_STAND_M) are never held
FOLLOW_STANDSTILL_GAP_M = 2.0
FOLLOW_STAND_M = 0.05
FOLLOW_BRAKING_WINDOW_S = 0.5  # s of history behind an agent's observed deceleration
FOLLOW_BRAKING_MIN = 0.5  # m/s^2: slower changes of speed are not extrapolated
PRUNE_Z = 3.3  # a mode this many of its sigmas outside the octagon's bounding box holds < 5e-4


@dataclass
class Measurements:
    """Raw measurements of S samples over T = 30 steps (see the module docstring)."""

    d_ref: NDArrayF64
    d_sdf: NDArrayF64
    d_tl: NDArrayF64
    p_col: NDArrayF64
    accel: NDArrayF64
    yaw_rate: NDArrayF64
    speed: NDArrayF64
    crosses_red: NDArrayBool  # (S,) crosses a binding red/yellow stop line
    # (S,) ends too close behind an agent ahead to stop behind it (None: not measured, e.g.
    # measurements rebuilt from stored training arrays)
    too_close: NDArrayBool | None = None

    def take(self, rows: NDArrayInt) -> Measurements:
        """The measurements of samples ``rows`` (R,) only (every per-sample array indexed)."""
        return Measurements(
            **{
                f.name: None if (v := getattr(self, f.name)) is None else v[rows]
                for f in fields(self)
            }
        )


# --------------------------------------------------------------------------------------------
def reference_distance(
    ctx: DrivingContext, lat: Lattice, rows: NDArrayInt | None = None
) -> NDArrayF64:
    """d_ref (S, T): distance of each sample point to the closest route centreline, m.

    On its own line a sample's distance is its Frenet offset |d|. For every other line the point
    is projected by Newton steps starting from the arc length it would have if the lines were
    parallel (the other line's start arc length plus the distance travelled), which is exact
    for the usual neighbouring lanes and a local projection otherwise. ``rows`` (R,): only
    these samples are projected onto the other lines (the others keep |d|); a sample's value
    does not depend on which others are measured.
    """
    best = np.abs(lat.d[:, 1:])
    if len(ctx.routes) == 1:
        return best
    if rows is None or len(rows) == lat.count:
        return _other_lines(ctx, lat.xy, lat.s, lat.route_index, best)
    r = np.asarray(rows, dtype=np.int64)
    best[r] = _other_lines(ctx, lat.xy[r], lat.s[r], lat.route_index[r], best[r])
    return best


def _other_lines(
    ctx: DrivingContext, xy_all: NDArrayF64, s_all: NDArrayF64, route: NDArrayInt, best: NDArrayF64
) -> NDArrayF64:
    """:func:`reference_distance` of samples at ``xy_all`` (R, T + 1, 2), arc lengths ``s_all``
    (R, T + 1) on their lines ``route`` (R,): ``best`` (R, T), their |d|, lowered in place to
    the distance to every other route line, and returned."""
    ext = _kernels.compiled()
    if ext is not None:
        route = np.ascontiguousarray(route, np.int64)
        xy_all, s_all = np.ascontiguousarray(xy_all), np.ascontiguousarray(s_all)
        for q, ref in enumerate(ctx.routes):
            ext.reference_distance_line(
                np.ascontiguousarray(ref.xy), np.ascontiguousarray(ref.heading),
                np.ascontiguousarray(ref.curvature), route, xy_all, s_all, best, ref.spacing,
                ref.origin_frenet[0], q, 2,
            )  # fmt: skip
        return best
    xy = xy_all[:, 1:]
    travelled = s_all[:, 1:] - s_all[:, :1]
    for q, ref in enumerate(ctx.routes):
        rows = np.flatnonzero(route != q)
        s0_q, _ = ref.origin_frenet
        _, d_q = ref.refine(xy[rows], s0_q + travelled[rows], iterations=2)
        best[rows] = np.minimum(best[rows], np.abs(d_q))
    return best


def obstacle_distance(
    ctx: DrivingContext, xy: NDArrayF64, yaw: NDArrayF64, skip: NDArrayBool | None = None
) -> NDArrayF64:
    """d_sdf (S, T): signed distance of the ego's circles to static obstacles, clipped.

    Args:
        xy: (S, T, 2) ego centres; yaw: (S, T) rad (ego frame).
        skip: (S,) samples not to evaluate (they read ``D_SDF_MAX``), e.g. infeasible ones.
    """
    S, T = yaw.shape
    out = np.full((S, T), D_SDF_MAX)
    if not ctx.obstacles:
        return out
    fp = CircleFootprint.for_box(float(ctx.ego_size[0]), float(ctx.ego_size[1]))
    polys, _ = pad_polygons(ctx.obstacles)  # (O, V, 2)
    n_obs, V = polys.shape[:2]
    centre = polys.mean(axis=1)  # (O, 2)
    radius = np.max(np.linalg.norm(polys - centre[:, None], axis=-1), axis=1)  # (O,)
    reach = ((radius + float(ctx.ego_size[0]) / 2 + fp.radius + D_SDF_MAX) ** 2).astype(np.float32)
    circle_reach = (radius + fp.radius + D_SDF_MAX) ** 2
    px, py = xy[..., 0].astype(np.float32), xy[..., 1].astype(np.float32)  # (S, T)
    cx32, cy32 = centre[:, 0].astype(np.float32), centre[:, 1].astype(np.float32)
    rows = np.arange(S) if skip is None else np.flatnonzero(~skip)
    flat = out.reshape(-1)
    ext = _kernels.compiled()
    if ext is not None:
        ext.obstacle_distance_rows(
            rows.astype(np.int64), px.reshape(-1), py.reshape(-1), np.ascontiguousarray(xy),
            np.ascontiguousarray(yaw), reach, circle_reach, np.ascontiguousarray(centre),
            np.ascontiguousarray(polys, dtype=np.float64), fp.offsets, flat, T, fp.radius,
            D_SDF_MAX,
        )  # fmt: skip
        return out
    for block in row_blocks(len(rows), T * n_obs):  # the gate's (rows, T, O) arrays stay bounded
        rb = rows[block]
        dx = px[rb][..., None] - cx32  # (b, T, O)
        dy = py[rb][..., None] - cy32
        s_i, t_i, o_i = np.nonzero(dx * dx + dy * dy < reach)
        if len(s_i) == 0:
            continue
        s_i = rb[s_i]
        circles = fp.centres(xy[s_i, t_i], yaw[s_i, t_i])  # (K, n, 2)
        # a circle farther from the obstacle's centre than its radius + the circle's +
        # D_SDF_MAX is beyond the clip value whatever the polygon's shape: only the others are
        # measured, in blocks of at most BLOCK_ELEMENTS / 4 (circle, vertex) pairs
        cx, cy = circles[..., 0] - centre[o_i, 0:1], circles[..., 1] - centre[o_i, 1:2]
        c_k, c_n = np.nonzero(cx * cx + cy * cy < circle_reach[o_i][:, None])
        sd = np.full(circles.shape[:2], D_SDF_MAX + fp.radius)
        for part in row_blocks(len(c_k), V, BLOCK_ELEMENTS // 4):  # (K, V) float64 temporaries
            k, n = c_k[part], c_n[part]
            sd[k, n] = signed_distance(circles[k, n], polys[o_i[k]])
        # the closest circle, then the closest obstacle of each point
        np.minimum.at(flat, s_i * T + t_i, sd.min(axis=1) - fp.radius)
    return out


def emergency_stop_distance(speed: float, accel: float) -> float:
    """Distance (m) in which the ego stops braking as hard as it may: one cycle (``DT``) at its
    current acceleration, then a ramp at ``EMERGENCY_JERK`` to ``EMERGENCY_DECEL``, held.

    Args:
        speed: m/s (>= 0).   accel: current acceleration, m/s^2 (a positive one counts as 0
            after the first cycle: the ramp starts from no braking).
    """
    v, d = max(speed, 0.0), 0.0
    a = min(accel, 0.0)
    step = max(0.0, min(DT, v / -accel)) if accel < 0 else DT  # the latency cycle
    d += v * step + 0.5 * accel * step**2
    v = max(v + accel * step, 0.0)
    if v <= 0.0:
        return d
    ramp = (EMERGENCY_DECEL + a) / EMERGENCY_JERK  # s from a to -EMERGENCY_DECEL
    # during the ramp v(t) = v + a t - J t^2 / 2: does it stop before the ramp ends?
    j = EMERGENCY_JERK
    disc = a * a + 2 * j * v
    t_stop = (a + np.sqrt(disc)) / j  # the positive root of v + a t - j t^2 / 2 = 0
    if t_stop <= ramp:
        return d + v * t_stop + 0.5 * a * t_stop**2 - j * t_stop**3 / 6
    d += v * ramp + 0.5 * a * ramp**2 - j * ramp**3 / 6
    v_r = v + a * ramp - 0.5 * j * ramp**2
    return d + v_r**2 / (2 * EMERGENCY_DECEL)


def _open_ends(
    a_pt: NDArrayF64, u: NDArrayF64, length: float, others: NDArrayF64, reach: float
) -> tuple[bool, bool]:
    """Whether the start and the end of the line (start ``a_pt`` (2,), unit direction ``u``,
    ``length`` m) are open: no other stop line (``others`` (K, 2, 2), ego frame) continues the
    bar there, i.e. none has a point within ``reach`` m beyond that end and within
    ``STOP_BAR_GAP_M`` of the line. A red lane's line beside a green one must not be extended
    over the green lane."""
    if not len(others):
        return True, True
    pts = others.reshape(-1, 2) - a_pt
    along = pts @ u
    off = np.abs(pts @ np.array([-u[1], u[0]]))
    near = off <= STOP_BAR_GAP_M
    lo = near & (along < STOP_BAR_GAP_M) & (along >= -reach - STOP_BAR_GAP_M)
    hi = near & (along > length - STOP_BAR_GAP_M) & (along <= length + reach + STOP_BAR_GAP_M)
    return not bool(lo.any()), not bool(hi.any())


ROUTE_EXTEND_M = 30.0  # m: each route line is extended straight this far for the crossing test
OWN_LANE_M = 1.8  # m: a map lane this near the ego, ...
OWN_LANE_RAD = 0.5  # ... heading within this of the ego's there, is a lane the ego is in


def _route_segments(ctx: DrivingContext) -> tuple[NDArrayF64, NDArrayF64]:
    """Start and end points (K, 2) each of the segments of every route line (ego frame), each
    line extended straight by ``ROUTE_EXTEND_M`` beyond its end, and of every map lane the ego
    is in (a segment within ``OWN_LANE_M`` of the origin heading within ``OWN_LANE_RAD`` of +x:
    a car two lanes from its route line still stops at its own lane's red line)."""
    starts, ends = [], []
    for ref in ctx.routes:
        xy = ref.xy
        if len(xy) >= 2:
            tail = xy[-1] + ROUTE_EXTEND_M * np.array(
                [np.cos(ref.heading[-1]), np.sin(ref.heading[-1])]
            )
            pts = np.vstack((xy, tail[None]))
            starts.append(pts[:-1])
            ends.append(pts[1:])
    lanes = [ln for ln in ctx.lanes if len(ln) >= 2]
    if lanes:
        p = np.concatenate([ln[:-1] for ln in lanes])  # (K, 2)
        q = np.concatenate([ln[1:] for ln in lanes])
        which = np.concatenate([np.full(len(ln) - 1, i) for i, ln in enumerate(lanes)])
        dist = segment_distance(np.zeros((1, 2)), p, q)[0][0]  # (K,) from the ego
        aligned = np.abs(np.arctan2(q[:, 1] - p[:, 1], q[:, 0] - p[:, 0])) <= OWN_LANE_RAD
        own = np.unique(which[(dist <= OWN_LANE_M) & aligned])
        keep = np.isin(which, own)
        starts.append(p[keep])
        ends.append(q[keep])
    if not starts:
        return np.zeros((0, 2)), np.zeros((0, 2))
    return np.concatenate(starts), np.concatenate(ends)


def _crosses_segments(a_pt: NDArrayF64, b_pt: NDArrayF64, p: NDArrayF64, q: NDArrayF64) -> bool:
    """Whether segment ``a_pt``-``b_pt`` (2,) meets any of the segments ``p``-``q`` (K, 2)."""
    if not len(p):
        return False
    d, e = b_pt - a_pt, q - p  # (2,), (K, 2)
    denom = d[0] * e[:, 1] - d[1] * e[:, 0]
    w = p - a_pt
    with np.errstate(divide="ignore", invalid="ignore"):
        t = (w[:, 0] * e[:, 1] - w[:, 1] * e[:, 0]) / denom  # along a-b
        u = (w[:, 0] * d[1] - w[:, 1] * d[0]) / denom  # along p-q
    hit = (np.abs(denom) > 1e-12) & (t >= 0.0) & (t <= 1.0) & (u >= 0.0) & (u <= 1.0)
    return bool(hit.any())


def _active_lines(
    ctx: DrivingContext,
) -> list[tuple[NDArrayF64, NDArrayF64, NDArrayF64, float, int, float, float, float]]:
    """The red and yellow stop lines the ego approaches: (start point a (2,), unit direction u
    (2,) along the line, its normal n (2,) pointing back at an ego approaching along +x,
    length m, state code, side0: the distance of the ego's front at t = 0 before the line, m,
    >= 0, and how far the line counts beyond its start and its end, m: the ego's half width
    less ``STOP_LINE_OVERLAP_M`` at an open end, ``STOP_LINE_MARGIN`` where another stop line
    continues the bar, :func:`_open_ends`); lines behind the front, turned more than 60 degrees
    from facing it, of zero length, or that neither a route line nor a lane the ego is in
    crosses (extended by ``STOP_LINE_MARGIN`` at each end; the route lines by
    ``ROUTE_EXTEND_M`` beyond their ends; :func:`_route_segments`) are left out. The last rule
    keeps the stop line of an oncoming lane beside the ego's exit from binding: turning right
    mid-junction 0.35 rad off its exit, the ego saw that line "facing" it, its extended end
    reached the exit lane, and the ego stood in the junction until a car hit it (closed loop,
    ``generated`` seed 89). The lanes the ego is in count as well as the route lines: with the
    route lines alone, an ego two lanes from its route line ran its own lane's red line
    (``random`` seed 8)."""
    out = []
    active = np.isin(ctx.light_states, (RED, YELLOW))
    if not active.any():
        return out
    rp, rq = _route_segments(ctx)
    front0 = np.array([float(ctx.ego_size[0]) / 2, 0.0])
    wide = max(STOP_LINE_MARGIN, float(ctx.ego_size[1]) / 2 - STOP_LINE_OVERLAP_M)
    for k in np.flatnonzero(active):
        a_pt, b_pt, state = ctx.stop_lines[k, 0], ctx.stop_lines[k, 1], ctx.light_states[k]
        seg = b_pt - a_pt
        length = float(np.linalg.norm(seg))
        if length < 1e-6:
            continue
        u = seg / length
        nrm = np.array([-u[1], u[0]])
        if nrm[0] > 0:  # point the normal back towards an ego approaching along +x
            nrm = -nrm
        if -nrm[0] < STOP_LINE_MIN_FACING:
            continue  # a line along the ego's heading governs crossing traffic, not the ego
        side0 = float(nrm @ (front0 - a_pt))
        if side0 < (-PAST_LINE_HOLD_M if ctx.ego_speed < STOP_HOLD_SPEED else 0.0):
            continue  # the ego's front is already past it: a line behind never binds
        if not _crosses_segments(a_pt - STOP_LINE_MARGIN * u, b_pt + STOP_LINE_MARGIN * u, rp, rq):
            continue  # no route line passes it: another lane's line
        others = np.delete(ctx.stop_lines, k, axis=0)
        open_lo, open_hi = _open_ends(a_pt, u, length, others, wide)
        m_lo = wide if open_lo else STOP_LINE_MARGIN
        m_hi = wide if open_hi else STOP_LINE_MARGIN
        out.append((a_pt, u, nrm, length, int(state), side0, m_lo, m_hi))
    return out


def _binds(ctx: DrivingContext, state: int, side0: float, emergency: float) -> bool:
    """Whether a red (``emergency``: :func:`emergency_stop_distance` of the ego now) or yellow
    line ``side0`` m ahead of the front binds (module constants)."""
    if state == RED:
        return emergency <= side0
    room0 = side0 - max(min(STOP_LINE_BUFFER_M, side0 - STOP_LINE_CREEP_M), 0.0)
    return ctx.ego_speed**2 <= 2 * COMFORT_DECEL * max(room0, 0.0)


def binding_stop_lines(ctx: DrivingContext) -> list[tuple[float, bool]]:
    """(side0 m, binds) of every red or yellow stop line ahead of the ego's front
    (:func:`light_distance`'s rule)."""
    emergency = emergency_stop_distance(ctx.ego_speed, ctx.ego_accel)
    return [
        (max(side0, 0.0), side0 < 0.0 or _binds(ctx, state, side0, emergency))
        for _, _, _, _, state, side0, _, _ in _active_lines(ctx)
    ]  # a line just behind a slow ego's front holds it: at 0 m, binding


def light_distance(
    ctx: DrivingContext, xy: NDArrayF64, yaw: NDArrayF64, speed: NDArrayF64
) -> tuple[NDArrayF64, NDArrayBool]:
    """d_tl (S, T) and crosses (S,): stop lines of red/yellow lights on each sample's way.

    The line's positive side faces an ego approaching along its heading (+x); lines behind the
    ego's front at t = 0, or turned more than 60 degrees from facing it, are ignored. A red line
    binds (its crossing is a hard constraint) while the ego can still stop before it braking as
    hard as it may (:func:`emergency_stop_distance`), a yellow one while it can stop at
    ``COMFORT_DECEL``; a binding line's ``crosses`` is True for samples that cross it, bring the
    front within ``STOP_LINE_BUFFER_M`` of it (an ego already that near: move the front on by
    more than ``STOP_LINE_CREEP_M``), or at any step need a harder stop before that buffer than
    the one possible now (``STOP_DECEL_SLACK`` times it, at least ``COMFORT_DECEL``): a stop
    that has begun is never given up, and is never left to get harder. The buffer keeps a
    stopped ego from creeping onto the line over many cycles (each replanned stop covers a
    little ground) and absorbs centimetres of disagreement between the planner's box and the
    vehicle's. Lines that do not bind are still measured (the risk channel's cost).

    Args:
        xy: (S, T, 2) ego centres; yaw: (S, T) rad (ego frame); speed: (S, T) m/s.
    """
    S, T = yaw.shape
    d_tl = np.full((S, T), D_TL_NONE)
    crosses = np.zeros(S, dtype=bool)
    lines = _active_lines(ctx)
    if not lines:
        return d_tl, crosses
    half_len = float(ctx.ego_size[0]) / 2
    front = xy + half_len * np.stack((np.cos(yaw), np.sin(yaw)), axis=-1)  # (S, T, 2)
    v0 = ctx.ego_speed
    emergency = emergency_stop_distance(v0, ctx.ego_accel)
    for a_pt, u, nrm, length, state, side0, m_lo, m_hi in lines:
        rel = front - a_pt
        delta = rel @ nrm  # (S, T) signed distance to the line
        along = rel @ u
        within = (along >= -m_lo) & (along <= length + m_hi)
        # crossing between consecutive points (the first step crosses from the t = 0 front)
        prev = np.concatenate((np.full((S, 1), side0), delta[:, :-1]), axis=1)
        crossing = (prev >= 0) & (delta < 0) & within
        crossed = np.maximum.accumulate(crossing, axis=1)
        on_way = within & ((delta >= 0) | crossed)
        d_tl = np.where(on_way, np.minimum(d_tl, delta), d_tl)
        if side0 < 0.0:
            # a slow ego just past the line (a creep, or 0.1 m of position noise that put the
            # front over it: the line was then "behind" and a replanned creep crossed on red,
            # closed loop turns seed 3 under lag): no sample moves the front on by more than
            # STOP_LINE_CREEP_M, speeds up or ends moving
            here = np.any(within, axis=1)
            moved_on = np.any(within & (delta < side0 - STOP_LINE_CREEP_M), axis=1)
            speeding = np.any(speed > max(v0, 0.05) + 1e-3, axis=1) | (speed[:, -1] > 0.05)
            crosses |= here & (moved_on | speeding)
            continue
        floor = min(STOP_LINE_BUFFER_M, side0 - STOP_LINE_CREEP_M)
        room0 = side0 - max(floor, 0.0)
        if not _binds(ctx, state, side0, emergency):
            continue
        # the deceleration a stop before the buffer needs now, and what the samples may leave
        need0 = v0**2 / (2 * room0) if room0 > 0.0 else 0.0
        allowed = max(COMFORT_DECEL, STOP_DECEL_SLACK * need0)
        if state == YELLOW:
            allowed = COMFORT_DECEL
        # crossing within the horizon, entering the buffer (or, inside it, creeping on),
        # or ending too fast to stop before the buffer within the allowed deceleration
        enters = np.any(on_way & (delta < floor), axis=1)
        room = delta - max(floor, 0.0)  # (S, T)
        too_fast = np.any(on_way & (delta >= 0) & (speed**2 > 2 * allowed * room), axis=1)
        crosses |= crossed[:, -1] | enters | too_fast
        if v0 < STOP_HOLD_SPEED and room0 < STOP_HOLD_M:  # hold: no speeding up, end stopped
            # only samples whose front comes before the line's span: a red line of another
            # lane beside the ego's held it on a green lane (a city network, 19 s)
            held = np.any(on_way, axis=1)
            crosses |= held & (np.any(speed > max(v0, 0.05) + 1e-3, axis=1) | (speed[:, -1] > 0.05))
    return d_tl, crosses


# --------------------------------------------------------------------------------------------
# Gaussian mass of a convex polygon: a signed sum of wedge masses, read from one table
# --------------------------------------------------------------------------------------------
WEDGE_H_MAX = 6.0  # whitened distance beyond which a wedge's mass is its angle / 2 pi (< 1e-9 off)
WEDGE_SEG_Z = 5.0  # an edge this far from the mean (whitened) is skipped: < 2e-6 of mass
WEDGE_NH, WEDGE_NW = 241, 257  # table nodes in h (0 ... WEDGE_H_MAX) and in w (0 ... 1)
_WEDGE_PHI_NODES = 4096  # nodes of the cumulative integral behind the table


@functools.cache
def wedge_table() -> NDArrayF32:
    """Owen's T function, tabulated: (WEDGE_NH, WEDGE_NW) float32.

    Entry (i, j) is T(h_i, u_j) = (1 / 2 pi) * integral from 0 to psi of
    exp(-h^2 / (2 cos^2 phi)) d phi with psi = arctan(u): the standard-normal mass of the wedge
    between the rays at angles 0 and psi from the normal of a line at distance h from the
    origin, *beyond* that line. The angle is mapped to w = u / (1 + u) (w = t / (h + t) for the
    point at signed distance t along the line from the foot of the normal), so no trigonometry
    is needed per edge. h_i = i * WEDGE_H_MAX / (WEDGE_NH - 1), w_j = j / (WEDGE_NW - 1); T is
    odd in w and below 5e-10 beyond ``WEDGE_H_MAX``. Built once (~50 ms) by a trapezoid rule on
    a grid dense towards psi = pi / 2, where the integrand of a small h changes fastest;
    bilinear reads are within ~1e-4 of the exact value.
    """
    h = np.linspace(0.0, WEDGE_H_MAX, WEDGE_NH)
    x = np.linspace(0.0, 1.0, _WEDGE_PHI_NODES + 1)
    phi = 0.5 * np.pi * (1.0 - (1.0 - x) ** 2)  # denser towards pi / 2
    cos = np.maximum(np.cos(phi), 1e-300)
    f = np.exp(-0.5 * (h[:, None] / cos[None]) ** 2)  # (NH, nodes)
    f[0] = 1.0  # h = 0: the whole wedge lies beyond the line
    steps = 0.5 * (f[:, 1:] + f[:, :-1]) * np.diff(phi)[None]
    cum = np.concatenate((np.zeros((WEDGE_NH, 1)), np.cumsum(steps, axis=1)), axis=1)
    w = np.linspace(0.0, 1.0, WEDGE_NW)
    psi = np.arctan2(w, 1.0 - w)
    rows = [np.interp(psi, phi, row) for row in cum]  # WEDGE_NH rows of WEDGE_NW
    return (np.asarray(rows) / (2.0 * np.pi)).astype(np.float32)


def gaussian_mass_in_polygons(
    mean: NDArrayF64, cov: NDArrayF64, vertices: NDArrayF64
) -> NDArrayF64:
    """Probability mass of bivariate Gaussians inside convex polygons.

    The polygon is whitened with the Gaussian's Cholesky factor. In polar coordinates around
    the mean, the standard-normal mass of the triangle (origin, edge start, edge end) is the
    edge's angle / 2 pi minus the mass of the same wedge beyond the edge's line (Owen's T, read
    from :func:`wedge_table`); the signed angles of a convex polygon's edges add up to 2 pi when
    it contains the origin and to 0 otherwise, so the polygon's mass is 1 or 0 minus the signed
    sum of the wedges beyond its edges, and only edges that pass within ``WEDGE_SEG_Z`` of the
    origin are read. Within ~1e-4 of Monte-Carlo on random boxes and
    covariances (see tests); whitened coordinates are float32.

    Args:
        mean: (K, 2) means; cov: (K, 2, 2) covariances; vertices: (K, V, 2) convex polygons,
            counter-clockwise (repeated vertices allowed), same frame as ``mean``.

    Returns:
        (K,) probabilities in [0, 1].
    """
    mean = np.asarray(mean, dtype=np.float64)
    cov = np.asarray(cov, dtype=np.float64)
    vertices = np.asarray(vertices, dtype=np.float64)
    return _polygon_mass(
        vertices[..., 0] - mean[:, None, 0],
        vertices[..., 1] - mean[:, None, 1],
        cov[:, 0, 0],
        cov[:, 1, 0],
        cov[:, 1, 1],
    )


def _polygon_mass(
    rx: NDArrayF64, ry: NDArrayF64, cxx: NDArrayF64, cxy: NDArrayF64, cyy: NDArrayF64
) -> NDArrayF64:
    """Mass (K,) of centred Gaussians (covariance entries (K,), m^2) in convex polygons given
    by their vertices relative to the mean, rx, ry (K, V) counter-clockwise, m."""
    K, V = rx.shape
    l11 = np.sqrt(cxx)
    l21 = cxy / l11
    l22 = np.sqrt(np.maximum(cyy - l21**2, 1e-12))
    inv11 = (1.0 / l11).astype(np.float32)[:, None]
    inv22 = (1.0 / l22).astype(np.float32)[:, None]
    z1 = rx.astype(np.float32) * inv11
    z2 = (ry.astype(np.float32) - l21.astype(np.float32)[:, None] * z1) * inv22
    b1, b2 = np.roll(z1, -1, axis=1), np.roll(z2, -1, axis=1)
    cross = z1 * b2 - z2 * b1  # > 0: the origin lies left of the edge (inside its half plane)
    inside = np.all(cross >= 0.0, axis=1)
    e1, e2 = b1 - z1, b2 - z2
    length = np.sqrt(e1 * e1 + e2 * e2)
    real = length > 1e-6  # repeated vertices make empty edges, which add nothing
    length = np.maximum(length, np.float32(1e-6))
    h = np.abs(cross) / length
    t_a = (z1 * e1 + z2 * e2) / length  # the edge's start along its line, from the foot
    t_b = t_a + length
    # the wedge beyond an edge lies beyond the edge itself: at least the segment's distance
    # from the origin, so one farther than WEDGE_SEG_Z holds < exp(-WEDGE_SEG_Z^2 / 2) / 2
    seg2 = np.where(
        (t_a <= 0.0) & (t_b >= 0.0), h * h, np.minimum(z1 * z1 + z2 * z2, b1 * b1 + b2 * b2)
    )
    near = np.flatnonzero(real & (seg2 < np.float32(WEDGE_SEG_Z**2)) & (h < WEDGE_H_MAX))
    h, cross = h.ravel()[near], cross.ravel()[near]
    t_a, t_b = t_a.ravel()[near], t_b.ravel()[near]
    # an edge through the origin counts as seen from inside, as in ``inside`` (cross >= 0)
    sign = np.where(cross >= 0.0, np.float32(1.0), np.float32(-1.0))
    beyond = sign * _owen_t(h, np.stack((t_b, t_a)))
    total = inside - np.bincount(near // V, weights=beyond, minlength=K)
    return np.clip(total, 0.0, 1.0)


@functools.cache
def _owen_t_cells() -> NDArrayF32:
    """Bilinear coefficients of every cell of :func:`wedge_table`: (NH * NW, 4) float32 rows
    [v00, v01 - v00, v10 - v00, v11 - v10 - v01 + v00] (v_ij: the corner i in h, j in w), so
    that one row gather reads a cell (the last row and column are padding)."""
    v = wedge_table()
    v00 = v
    v01 = np.concatenate((v[:, 1:], v[:, -1:]), axis=1)
    v10 = np.concatenate((v[1:], v[-1:]), axis=0)
    v11 = np.concatenate((v10[:, 1:], v10[:, -1:]), axis=1)
    cells = np.stack((v00, v01 - v00, v10 - v00, v11 - v10 - v01 + v00), axis=-1)
    return np.ascontiguousarray(cells.reshape(-1, 4), dtype=np.float32)


def _owen_t(h: NDArrayF32, t: NDArrayF32) -> NDArrayF32:
    """T(h, t_end / h) - T(h, t_start / h) (E,) for edge lines at distances h (E,) < WEDGE_H_MAX
    and positions t (2, E) [end, start] along them (whitened units), from :func:`wedge_table`."""
    cells = _owen_t_cells()
    nh, nw = WEDGE_NH, WEDGE_NW
    hi = h * np.float32((nh - 1) / WEDGE_H_MAX)
    i0 = np.minimum(hi.astype(np.intp), nh - 2)
    fh = hi - i0
    w = t / (h + np.abs(t) + np.float32(1e-12))
    aw = np.abs(w) * np.float32(nw - 1)
    j0 = np.minimum(aw.astype(np.intp), nw - 2)
    fw = aw - j0
    c = np.take(cells, i0 * nw + j0, axis=0)  # (2, E, 4)
    val = c[..., 0] + fw * c[..., 1] + fh * (c[..., 2] + fw * c[..., 3])
    val = np.copysign(val, w)
    return val[0] - val[1]


def collision_octagon(
    ego_half: tuple[float, float], agent_half: NDArrayF64, rel_yaw: NDArrayF64
) -> NDArrayF64:
    """Agent-centre positions that collide with the ego: the Minkowski sum of the two boxes.

    Args:
        ego_half: (half length, half width) of the ego box, centred at the origin, heading +x.
        agent_half: (K, 2) half extents of agent boxes; rel_yaw: (K,) agent yaw in that frame.

    Returns:
        (K, 8, 2) vertices counter-clockwise (duplicates where the boxes are aligned). Each
        vertex is the support point of the sum in one of 8 directions between edge normals.
    """
    rel_yaw = np.asarray(rel_yaw, dtype=np.float64)
    vx, vy = _octagon(ego_half, np.asarray(agent_half), np.cos(rel_yaw), np.sin(rel_yaw))
    return np.stack((vx, vy), axis=-1)


# Vertex k of the octagon for a relative yaw in [0, pi / 2) is the ego box's support point
# (a EX_k, b EY_k) plus the agent box's corner (SX_k p, SY_k q) rotated by that yaw
_EX = np.array([1.0, 1.0, -1.0, -1.0, -1.0, -1.0, 1.0, 1.0])
_EY = np.array([1.0, 1.0, 1.0, 1.0, -1.0, -1.0, -1.0, -1.0])
_SX = np.array([1.0, 1.0, 1.0, -1.0, -1.0, -1.0, -1.0, 1.0])
_SY = np.array([-1.0, 1.0, 1.0, 1.0, 1.0, -1.0, -1.0, -1.0])


def _octagon(
    ego_half: tuple[float, float], agent_half: NDArrayF64, c: NDArrayF64, s: NDArrayF64
) -> tuple[NDArrayF64, NDArrayF64]:
    """:func:`collision_octagon` from the cosine and sine (K,) of the relative yaw, without
    trigonometry: the vertices x, y (K, 8), m.

    A box turned by a quarter turn is the box with its half extents swapped, so the relative
    yaw is reduced to [0, pi / 2) (swapping the agent's extents for odd quarters); there the
    vertices follow one fixed pattern of support points (``_EX`` ... ``_SY``).
    """
    a, b = ego_half
    q1 = (c > 0) & (s >= 0)
    q2 = (c <= 0) & (s > 0)
    q3 = (c < 0) & (s <= 0)
    cr = np.select((q1, q2, q3), (c, s, -c), -s)  # cos and sin of the reduced yaw
    sr = np.select((q1, q2, q3), (s, -c, -s), c)
    odd = q2 | ~(q1 | q3)
    p = np.where(odd, agent_half[:, 1], agent_half[:, 0])[:, None]
    q = np.where(odd, agent_half[:, 0], agent_half[:, 1])[:, None]
    cr, sr = cr[:, None], sr[:, None]
    pc, ps, qc, qs = p * cr, p * sr, q * cr, q * sr
    vx = a * _EX + pc * _SX - qs * _SY
    vy = b * _EY + ps * _SX + qc * _SY
    return vx, vy


def row_blocks(rows: int, per_row: int, budget: int | None = None) -> list[slice]:
    """Slices of ``range(rows)`` whose ``len * per_row`` stays within ``budget`` elements
    (``BLOCK_ELEMENTS`` if None; one row at least), so that a measurement's temporaries are
    bounded whatever the request holds."""
    step = max(1, (BLOCK_ELEMENTS if budget is None else budget) // max(per_row, 1))
    return [slice(i, min(i + step, rows)) for i in range(0, rows, step)]


def collision_probability(
    ctx: DrivingContext,
    pred: Prediction,
    lat: Lattice,
    skip: NDArrayBool | None = None,
    box: NDArrayBool | None = None,
) -> NDArrayF64:
    """P_col (S, T): probability that the ego box overlaps any agent box at t = 0.1 ... 3.0.

    Every mode is integrated over the exact collision octagon
    (:func:`gaussian_mass_in_polygons`), gated twice: (sample, step, agent) triples farther
    apart than the two boxes' half diagonals plus ``GATE_SIGMAS`` of the widest mode are
    skipped, and so is every mode whose mean lies more than ``PRUNE_Z`` of its own standard
    deviations outside the octagon's bounding box along either ego axis (its mass there is
    below 5e-4). Agents combine as independent: 1 - prod(1 - P_agent). Samples marked in
    ``skip`` (S,) bool (the infeasible ones, which the planner excludes anyway) are not
    evaluated and get 0; ``box`` (S,) bool, the samples whose bounding box pre-gates the
    agents (default: the evaluated ones; a superset gives the same values). The gate runs over
    blocks of samples and the integration over blocks of triples (``BLOCK_ELEMENTS``,
    ``PAIR_BLOCK``), so memory stays bounded (~100 MB) even for 2500 samples among 128 agents.
    Runs the compiled kernel where :mod:`riskmap._kernels` has one (the same values), the numpy
    code otherwise.
    """
    S, T = lat.yaw.shape[0], lat.yaw.shape[1] - 1
    live = np.ones(S, dtype=bool) if skip is None else ~skip
    setup = CollisionSetup.build(ctx, pred, lat, live if box is None else box)
    if setup is None:
        return np.zeros((S, T))
    return -np.expm1(setup.log_free(np.flatnonzero(live)).reshape(S, T))


def collision_half_extents(ctx: DrivingContext) -> NDArrayF64:
    """(N, 2) [half length, half width] of each agent as the collision probability takes it,
    m: its box, plus ``VRU_CLEARANCE_M`` on every side for pedestrians and cyclists."""
    codes = [AGENT_TYPES.index(t) for t in VRU_TYPES]
    vru = np.isin(ctx.agent_types, codes)  # (N,)
    return ctx.agent_sizes / 2 + np.where(vru, VRU_CLEARANCE_M, 0.0)[:, None]


@dataclass
class CollisionSetup:
    """What :func:`collision_probability` prepares once per lattice and prediction: the
    (agent, step) pairs near the samples and the packed rows the integration reads, so that
    samples can be evaluated a few at a time (:meth:`log_free`) with the values of one call.

    Attributes:
        n_i, t_i: (K,) the (agent, step) pairs within reach of the box of the samples;
        c: (K, 2) float32 their mixture centres, m; gate2: (K,) float32 squared gate radii.
        mode_rows: (10, N * M * T) per (agent, mode, step): mean x, y, covariance xx, yy, xy,
            heading cos, sin, half extents, mode probability (ego frame at t = 0, m, rad).
        points: (3, S * T) per sample point: x, y (m), heading (rad); ``point_rows`` (4, S * T)
            adds the heading's cos and sin in place of the heading (numpy path; the compiled
            kernel takes them point by point, only where a pair passes the gate).
        px, py: (S * T,) float32 sample positions (the gate's precision).
        mode_ok: (N, M) the modes worth integrating; ego_half: (half length, half width), m.
    """

    S: int
    T: int
    xy: NDArrayF64
    n_i: NDArrayInt
    t_i: NDArrayInt
    c: NDArrayF32
    gate2: NDArrayF32
    mode_rows: NDArrayF64
    points: NDArrayF64
    px: NDArrayF32
    py: NDArrayF32
    mode_ok: NDArrayBool
    ego_half: tuple[float, float]

    def __post_init__(self) -> None:
        # the compiled kernel's arguments, contiguous and typed once per setup: the mode rows
        # as (N, T, 10, MP), the modes of one (agent, step) side by side and padded to a
        # multiple of 4 (copies of mode 0, never integrated)
        N, M = self.mode_ok.shape
        MP = -(-M // 4) * 4
        modes = self.mode_rows.reshape(10, N, M, self.T).transpose(1, 3, 0, 2)
        modes = np.concatenate((modes, np.repeat(modes[..., :1], MP - M, axis=-1)), axis=-1)
        ok = np.zeros((N, MP), dtype=np.uint8)
        ok[:, :M] = self.mode_ok
        self._c_args = (
            np.ascontiguousarray(self.n_i, dtype=np.int64),
            np.ascontiguousarray(self.t_i, dtype=np.int64),
            np.ascontiguousarray(self.c[:, 0]),
            np.ascontiguousarray(self.c[:, 1]),
            np.ascontiguousarray(self.gate2),
            np.ascontiguousarray(modes),
            np.ascontiguousarray(self.points),
            ok,
            np.ascontiguousarray(wedge_table()),
        )
        self._c_modes = MP

    @classmethod
    def build(
        cls, ctx: DrivingContext, pred: Prediction, lat: Lattice, box: NDArrayBool
    ) -> CollisionSetup | None:
        """The setup for ``lat``'s points t = 0.1 ... 3.0; None when no agent comes within
        reach of the bounding box of the samples in ``box`` (S,) bool (P_col is 0 there)."""
        xy, yaw = lat.xy[:, 1:], lat.yaw[:, 1:]
        S, T = yaw.shape
        N = pred.num_agents
        if N == 0 or not np.any(box):
            return None
        ego_half = (float(ctx.ego_size[0]) / 2, float(ctx.ego_size[1]) / 2)
        agent_half = collision_half_extents(ctx)  # (N, 2)
        reach_geom = np.hypot(*ego_half) + np.hypot(agent_half[:, 0], agent_half[:, 1])  # (N,)
        # mixture-level bounding circle per (agent, step)
        centre = np.einsum("nm,nmtk->ntk", pred.probs, pred.mu)  # (N, T, 2)
        # |mu - centre| + GATE_SIGMAS * max(sigma_x, sigma_y), (N, M, T) (the norm and the max
        # over 2 components written out: numpy's reductions over a length-2 axis are slow)
        off = pred.mu - centre[:, None]
        spread = np.sqrt(off[..., 0] * off[..., 0] + off[..., 1] * off[..., 1])
        spread += GATE_SIGMAS * np.maximum(pred.sigma[..., 0], pred.sigma[..., 1])
        gate = reach_geom[:, None] + spread.max(axis=1)  # (N, T)
        # coarse test against the bounding box of all samples at each step (T, 2)
        inside = xy[np.asarray(box, dtype=bool)]  # (B, T, 2), B >= 1
        lo, hi = inside.min(axis=0), inside.max(axis=0)
        near_box = np.all(
            (centre > lo[None] - gate[..., None]) & (centre < hi[None] + gate[..., None]), axis=-1
        )  # (N, T)
        n_i, t_i = np.nonzero(near_box)
        if len(n_i) == 0:
            return None
        M = pred.num_modes
        # per (agent, mode, step), one row each: mean, covariance entries, heading cos / sin,
        # half extents, mode probability (so that one gather fetches them all)
        sig = pred.sigma
        heading = pred.headings(ctx_agent_yaw(ctx))
        shape = (N, M, T)
        mode_rows = np.stack(
            (
                pred.mu[..., 0],
                pred.mu[..., 1],
                sig[..., 0] ** 2,
                sig[..., 1] ** 2,
                pred.rho * sig[..., 0] * sig[..., 1],
                np.cos(heading),
                np.sin(heading),
                np.broadcast_to(agent_half[:, None, None, 0], shape),
                np.broadcast_to(agent_half[:, None, None, 1], shape),
                np.broadcast_to(pred.probs[..., None], shape),
            ),
        ).reshape(-1, N * M * T)
        return cls(
            S=S,
            T=T,
            xy=xy,
            n_i=n_i,
            t_i=t_i,
            c=centre[n_i, t_i].astype(np.float32),
            gate2=(gate[n_i, t_i] ** 2).astype(np.float32),
            mode_rows=np.ascontiguousarray(mode_rows, dtype=np.float64),
            points=np.stack((xy[..., 0], xy[..., 1], yaw)).reshape(3, S * T),
            px=np.ascontiguousarray(xy[..., 0], dtype=np.float32).reshape(-1),
            py=np.ascontiguousarray(xy[..., 1], dtype=np.float32).reshape(-1),
            mode_ok=pred.probs > 1e-4,
            ego_half=ego_half,
        )

    @functools.cached_property
    def point_rows(self) -> NDArrayF64:
        """(4, S * T) per sample point: x, y, heading cos, sin (the numpy path's rows)."""
        x, y, yaw = self.points
        return np.stack((x, y, np.cos(yaw), np.sin(yaw)))

    def log_free(self, rows: NDArrayInt) -> NDArrayF64:
        """Sum over agents of log(1 - P_agent) (S * T,) at the points of samples ``rows`` (R,)
        (0 elsewhere); a sample's values do not depend on which other rows are evaluated."""
        out = np.zeros(self.S * self.T)
        rows = np.unique(np.asarray(rows, dtype=np.int64))  # sorted, each sample once
        if len(rows) == 0:
            return out
        ext = _kernels.compiled()
        if ext is not None:
            ext.collision_log_free(
                rows, self.px, self.py, *self._c_args, out, self.ego_half[0], self.ego_half[1],
                self.T, self._c_modes, _kernels.simd(),
            )  # fmt: skip
            return out
        xy, T, M = self.xy, self.T, self.mode_ok.shape[1]
        n_i, t_i, c, gate2 = self.n_i, self.t_i, self.c, self.gate2[None]
        for block in row_blocks(len(rows), len(n_i)):
            rb = rows[block]
            gx = xy[rb][:, t_i, 0].astype(np.float32) - c[:, 0]  # (block, K)
            gy = xy[rb][:, t_i, 1].astype(np.float32) - c[:, 1]
            s_c, k_c = np.nonzero(gx * gx + gy * gy < gate2)
            s_c, n_c, t_c = rb[s_c], n_i[k_c], t_i[k_c]
            # blocks of triples end where a sample ends, so that every point's agents are summed
            # in one block (the sum does not depend on which other samples are evaluated)
            for part in sample_aligned(s_c, row_blocks(len(s_c), M, PAIR_BLOCK * M)):
                _add_log_free(
                    out, s_c[part], n_c[part], t_c[part], self.mode_rows, self.point_rows,
                    self.mode_ok, self.ego_half, T,
                )  # fmt: skip
        return out


def sample_aligned(s_c: NDArrayInt, blocks: list[slice]) -> list[slice]:
    """``blocks`` of the sorted sample indices ``s_c`` (C,), each end moved on to where its
    sample's run ends (blocks that become empty are dropped)."""
    out, start = [], 0
    for b in blocks:
        stop = b.stop
        if 0 < stop < len(s_c):
            stop = int(np.searchsorted(s_c, s_c[stop - 1], side="right"))
        if stop > start:
            out.append(slice(start, stop))
            start = stop
    return out


def _add_log_free(
    log_free: NDArrayF64,
    s_c: NDArrayInt,
    n_c: NDArrayInt,
    t_c: NDArrayInt,
    mode_rows: NDArrayF64,
    point_rows: NDArrayF64,
    mode_ok: NDArrayBool,
    ego_half: tuple[float, float],
    T: int,
) -> None:
    """Add log(1 - P_agent) of C distinct (sample, step, agent) triples ``s_c, t_c, n_c`` (C,)
    to ``log_free`` (S * T,), in place. ``mode_rows`` (10, N * M * T) and ``point_rows``
    (4, S * T) are :func:`collision_probability`'s packed agent-mode and sample-point rows
    (ego frame at t = 0, m, rad), ``mode_ok`` (N, M) the modes worth integrating, ``T`` the
    steps per sample."""
    M = mode_ok.shape[1]
    C = len(s_c)
    if C == 0:
        return
    # expand over the modes worth integrating
    take = mode_ok[n_c].ravel()  # (C * M,)
    triple = np.repeat(np.arange(C), M)[take]
    m_m = np.tile(np.arange(M), C)[take]
    s_m, t_m, n_m = s_c[triple], t_c[triple], n_c[triple]
    g = s_m * T + t_m  # into the (S, T) arrays
    mr = np.take(mode_rows, (n_m * M + m_m) * T + t_m, axis=1)  # (10, K)
    pr = np.take(point_rows, g, axis=1)  # (4, K)
    cos_psi, sin_psi = pr[2], pr[3]
    dx, dy = mr[0] - pr[0], mr[1] - pr[1]
    # the mean and covariance in the frame of the ego at that point: R(-psi) (.) R(-psi)^T
    mx = cos_psi * dx + sin_psi * dy
    my = -sin_psi * dx + cos_psi * dy
    vxx, vyy, vxy = mr[2], mr[3], mr[4]
    cc, ss, cs = cos_psi * cos_psi, sin_psi * sin_psi, cos_psi * sin_psi
    cxx = cc * vxx + 2 * cs * vxy + ss * vyy
    cyy = ss * vxx - 2 * cs * vxy + cc * vyy
    cxy = (cc - ss) * vxy + cs * (vyy - vxx)
    # the agent's yaw relative to the ego's: cos and sin by the angle-difference formulas
    c_rel = mr[5] * cos_psi + mr[6] * sin_psi
    s_rel = mr[6] * cos_psi - mr[5] * sin_psi
    ac, as_ = np.abs(c_rel), np.abs(s_rel)
    ext_x = ego_half[0] + mr[7] * ac + mr[8] * as_
    ext_y = ego_half[1] + mr[7] * as_ + mr[8] * ac
    keep = (np.abs(mx) - ext_x < PRUNE_Z * np.sqrt(cxx)) & (
        np.abs(my) - ext_y < PRUNE_Z * np.sqrt(cyy)
    )
    k = np.flatnonzero(keep)
    if len(k) == 0:
        return
    vx, vy = _octagon(ego_half, mr[7:9, k].T, c_rel[k], s_rel[k])
    p = _polygon_mass(vx - mx[k, None], vy - my[k, None], cxx[k], cxy[k], cyy[k]) * mr[9, k]
    # per triple the mixture probability, then log(1 - P_agent) summed per (sample, step)
    per_agent = np.bincount(triple[k], weights=p, minlength=C)
    hit = np.flatnonzero(per_agent)
    lf = np.log1p(-np.minimum(per_agent[hit], 1.0 - 1e-12))
    log_free += np.bincount(s_c[hit] * T + t_c[hit], weights=lf, minlength=log_free.size)


def braking_extrapolation(ctx: DrivingContext) -> tuple[NDArrayF64, NDArrayF64, NDArrayBool]:
    """Where each decelerating agent stops (or is at t = 3 s) if it keeps braking as observed.

    The deceleration is the change of speed over the last ``FOLLOW_BRAKING_WINDOW_S`` of history
    (both ends valid, the agent seen at t = 0); agents slowing by more than
    ``FOLLOW_BRAKING_MIN`` are extrapolated along their current heading at that constant
    deceleration until standstill, within the 3 s horizon.

    Returns:
        end (N, 2) positions m and velocities (N, 2) m/s at t = 3 s (ego frame), and which
        agents (N,) are braking (the others' rows are zeros).
    """
    N = ctx.num_agents
    end, vel = np.zeros((N, 2)), np.zeros((N, 2))
    braking = np.zeros(N, dtype=bool)
    lag = round(FOLLOW_BRAKING_WINDOW_S / DT)
    if N == 0 or ctx.agent_states.shape[1] <= lag:
        return end, vel, braking
    last = ctx.agent_last_index  # (N,)
    rows = np.arange(N)
    before = np.maximum(last - lag, 0)
    ok = ctx.agent_mask[rows, last] & ctx.agent_mask[rows, before] & (last - before == lag)
    ok &= last == ctx.agent_states.shape[1] - 1  # seen now: an older state is not extrapolated
    now, then = ctx.agent_states[rows, last], ctx.agent_states[rows, before]  # (N, 5)
    speed = np.hypot(now[:, 3], now[:, 4])
    accel = (speed - np.hypot(then[:, 3], then[:, 4])) / (lag * DT)
    braking = ok & (accel < -FOLLOW_BRAKING_MIN) & (speed > 0.0)
    horizon = TRAJECTORY_STEPS * DT
    decel = np.where(braking, -accel, 1.0)
    t_stop = np.minimum(speed / decel, horizon)
    dist = speed * t_stop - 0.5 * decel * t_stop**2
    v_end = speed - decel * t_stop
    c, s = np.cos(now[:, 2]), np.sin(now[:, 2])
    end = np.where(braking[:, None], now[:, :2] + dist[:, None] * np.stack((c, s), -1), 0.0)
    vel = np.where(braking[:, None], v_end[:, None] * np.stack((c, s), -1), 0.0)
    return end, vel, braking


def following_violation(
    ctx: DrivingContext, pred: Prediction, lat: Lattice, skip: NDArrayBool | None = None
) -> NDArrayBool:
    """(S,) samples that end the horizon too close behind an agent ahead to stop behind it.

    At the last step (t = 3 s), for every agent mode of probability >= ``FOLLOW_MODE_PROB``,
    in the frame of the sample's end pose: the mode's mean lies ahead, within the corridor (the
    two boxes' half widths across the ego's heading plus ``FOLLOW_LATERAL_MARGIN_M``), and the
    agent moves along the ego's heading (or stands: crossing and oncoming agents are left to
    P_col); the sample is flagged when the bumper gap is below v_ego^2 / (2
    ``FOLLOW_EGO_DECEL``) - v_agent^2 / (2 ``FOLLOW_AGENT_DECEL``) + ``FOLLOW_MIN_GAP_M``
    (v_agent: the mode's last-step velocity along the ego's heading, >= 0), i.e. when the ego
    could not stop behind the agent if it braked hard at the end of the horizon. Agents seen
    braking are also held to where they stop if they keep braking as observed
    (:func:`braking_extrapolation`): a prediction that lets a braking lead roll on must not
    lead the ego into it. A collision
    that far ahead is beyond the horizon of P_col, but no later cycle can avoid it. The gap
    needed is at least ``FOLLOW_STANDSTILL_GAP_M`` (a stop behind a standing car, or a crawl in
    a queue, keeps that much room instead of creeping into contact). Samples that stand still
    (their end within ``FOLLOW_STAND_M`` of the start) are never flagged, nor those in
    ``skip``.
    """
    S = lat.count
    out = np.zeros(S, dtype=bool)
    N = pred.num_agents
    if N == 0 or pred.mu.shape[2] < 2:
        return out
    moved = np.hypot(*(lat.xy[:, -1] - lat.xy[:, 0]).T)
    rows = np.flatnonzero(moved > FOLLOW_STAND_M)
    if skip is not None:
        rows = rows[~skip[rows]]
    n_i, m_i = np.nonzero(pred.probs >= FOLLOW_MODE_PROB)
    if len(rows) == 0:
        return out
    p, yaw, v = lat.xy[rows, -1], lat.yaw[rows, -1], lat.v[rows, -1]  # (R, 2), (R,), (R,)
    end = pred.mu[n_i, m_i, -1]  # (K, 2) ego frame
    vel = (pred.mu[n_i, m_i, -1] - pred.mu[n_i, m_i, -2]) / DT  # (K, 2) m/s
    # and, for agents seen braking, where they stop if they keep braking as observed
    b_end, b_vel, braking = braking_extrapolation(ctx)
    b_i = np.flatnonzero(braking)
    n_i = np.concatenate((n_i, b_i))
    end, vel = np.concatenate((end, b_end[b_i])), np.concatenate((vel, b_vel[b_i]))
    # only ends within reach of some sample's end point matter
    reach = (
        float(v.max()) ** 2 / (2 * FOLLOW_EGO_DECEL)
        + FOLLOW_MIN_GAP_M
        + float(np.hypot(*ctx.ego_size)) / 2
        + np.hypot(*ctx.agent_sizes[n_i].T) / 2
    )  # (K,)
    inside = np.all(
        (end > p.min(axis=0) - reach[:, None]) & (end < p.max(axis=0) + reach[:, None]), axis=1
    )
    n_i, end, vel = n_i[inside], end[inside], vel[inside]
    if len(n_i) == 0:
        return out
    ux, uy = np.cos(yaw)[:, None], np.sin(yaw)[:, None]
    dx, dy = end[None, :, 0] - p[:, None, 0], end[None, :, 1] - p[:, None, 1]  # (R, K)
    lon = dx * ux + dy * uy
    across = -dx * uy + dy * ux
    v_lon = vel[None, :, 0] * ux + vel[None, :, 1] * uy
    v_across = -vel[None, :, 0] * uy + vel[None, :, 1] * ux
    speed = np.hypot(v_lon, v_across)
    along = (v_lon >= 0.7 * speed) | (speed < 1.0)  # same direction (within ~45 deg) or standing
    half = ctx.agent_sizes[n_i] / 2  # (K, 2), the agent taken as aligned with the ego
    ego_half_l, ego_half_w = float(ctx.ego_size[0]) / 2, float(ctx.ego_size[1]) / 2
    corridor = np.abs(across) < ego_half_w + half[None, :, 1] + FOLLOW_LATERAL_MARGIN_M
    gap = lon - ego_half_l - half[None, :, 0]
    need = np.maximum(
        v[:, None] ** 2 / (2 * FOLLOW_EGO_DECEL)
        - np.maximum(v_lon, 0.0) ** 2 / (2 * FOLLOW_AGENT_DECEL)
        + FOLLOW_MIN_GAP_M,
        FOLLOW_STANDSTILL_GAP_M,
    )
    out[rows] = np.any((lon > 0.0) & corridor & along & (gap < need), axis=1)
    return out


def ctx_agent_yaw(ctx: DrivingContext) -> NDArrayF64:
    """Current yaw (N,) of each agent: its last valid history step (0 if never valid), rad."""
    return ctx.agent_current[:, 2]


# --------------------------------------------------------------------------------------------
def measure(
    ctx: DrivingContext,
    lat: Lattice,
    pred: Prediction,
    evaluate: NDArrayBool | None = None,
    collision: bool = True,
    only_evaluated: bool = False,
) -> Measurements:
    """All raw measurements of a lattice (points t = 0.1 ... 3.0).

    ``evaluate`` (S,) bool: the samples whose obstacle distance and collision probability are
    computed (default: the feasible ones; the others read ``D_SDF_MAX`` and 0). ``collision``
    False leaves P_col at 0 everywhere (the lazy selection integrates it where it matters:
    :func:`riskmap.planner.plan_trajectory`). ``only_evaluated``: the other samples are not
    measured at all (d_ref reads their |d|, d_tl ``D_TL_NONE``, crosses_red False): for
    callers that never use them (a sample's values do not depend on which others are
    measured).
    """
    xy, yaw, v = lat.xy[:, 1:], lat.yaw[:, 1:], lat.v[:, 1:]
    live = lat.feasible if evaluate is None else np.asarray(evaluate, dtype=bool)
    skip = ~live
    rows = np.flatnonzero(live) if only_evaluated and not np.all(live) else None
    if rows is None:
        d_tl, crosses = light_distance(ctx, xy, yaw, v)
    else:
        d_tl, crosses = np.full(yaw.shape, D_TL_NONE), np.zeros(lat.count, dtype=bool)
        d_tl[rows], crosses[rows] = light_distance(ctx, xy[rows], yaw[rows], v[rows])
    return Measurements(
        d_ref=reference_distance(ctx, lat, rows),
        d_sdf=obstacle_distance(ctx, xy, yaw, skip=skip),
        d_tl=d_tl,
        p_col=(
            collision_probability(ctx, pred, lat, skip=skip)
            if collision
            else np.zeros(lat.yaw[:, 1:].shape)
        ),
        accel=lat.a[:, 1:],
        yaw_rate=lat.v[:, 1:] * lat.curvature[:, 1:],
        speed=lat.v[:, 1:],
        crosses_red=crosses,
        too_close=following_violation(ctx, pred, lat, skip=skip),
    )
