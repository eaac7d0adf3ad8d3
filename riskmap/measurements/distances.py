"""Distances of the sample points: to the route lines (d_ref), to static obstacles (d_sdf),
to binding red and yellow stop lines (d_tl); ego frame, t = 0.1 ... 3.0 s.
"""

from __future__ import annotations

import numpy as np

from riskmap import _kernels
from riskmap.context import DrivingContext
from riskmap.contract import DT
from riskmap.geometry.footprint import CircleFootprint
from riskmap.geometry.polygon import pad_polygons, signed_distance
from riskmap.geometry.polyline import segment_distance
from riskmap.lattice import Lattice
from riskmap.measurements import blocks
from riskmap.measurements.blocks import row_blocks
from riskmap.types import NDArrayBool, NDArrayF64, NDArrayInt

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


def reference_distance(
    ctx: DrivingContext, lat: Lattice, rows: NDArrayInt | None = None
) -> NDArrayF64:
    """d_ref: distance of each sample point to the closest route centreline.

    On its own line a sample's distance is its Frenet offset |d|. For every other line the point
    is projected by Newton steps starting from the arc length it would have if the lines were
    parallel (the other line's start arc length plus the distance travelled), which is exact
    for the usual neighbouring lanes and a local projection otherwise. A sample's value does not
    depend on which others are measured.

    Args:
        ctx: the driving context (its route lines, ego frame).
        lat: the S samples.
        rows: (R,) only these samples are projected onto the other lines (the others keep |d|);
            None: all of them.

    Returns:
        (S, T) distances, m, at t = 0.1 ... 3.0 (T = 30).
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
        # (K, V) float64 temporaries
        for part in row_blocks(len(c_k), V, blocks.BLOCK_ELEMENTS // 4):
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
        return float(d + v * t_stop + 0.5 * a * t_stop**2 - j * t_stop**3 / 6)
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
) -> list[tuple[NDArrayF64, NDArrayF64, NDArrayF64, float, int, float, float, float, bool]]:
    """The red and yellow stop lines the ego approaches: (start point a (2,), unit direction u
    (2,) along the line, its normal n (2,) pointing back at an ego approaching along +x,
    length m, state code, side0: the distance of the ego's front at t = 0 before the line, m,
    >= 0, and how far the line counts beyond its start and its end, m: the ego's half width
    less ``STOP_LINE_OVERLAP_M`` at an open end, ``STOP_LINE_MARGIN`` where another stop line
    continues the bar, :func:`_open_ends`; and whether a route line or the ego's lane crosses
    it); lines behind the front, turned more than 60 degrees from facing it or of zero length
    are left out, and those that neither a route line nor a lane the ego is in
    crosses (extended by ``STOP_LINE_MARGIN`` at each end; the route lines by
    ``ROUTE_EXTEND_M`` beyond their ends; :func:`_route_segments`) count only within their own
    span (margins 0: the ego's front itself must cross them). The last rule keeps the stop line
    of an oncoming lane beside the ego's exit from binding: turning right
    mid-junction 0.35 rad off its exit, the ego saw that line "facing" it, its extended end
    reached the exit lane, and the ego stood in the junction until a car hit it (closed loop,
    ``generated`` seed 89). The lanes the ego is in count as well as the route lines: with the
    route lines alone, an ego two lanes from its route line ran its own lane's red line
    (``random`` seed 8)."""
    out: list[tuple[NDArrayF64, NDArrayF64, NDArrayF64, float, int, float, float, float, bool]] = []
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
            # another lane's line: it counts only where the front itself comes within its span
            # (no extension), so that a lane change across it on red is held at it (a straight
            # lane's red line crossed merging into the turn lane at the line, closed loop
            # ``turns`` seed 11), while a line beside the ego's path never reaches it
            out.append((a_pt, u, nrm, length, int(state), side0, 0.0, 0.0, False))
            continue
        others = np.delete(ctx.stop_lines, k, axis=0)
        open_lo, open_hi = _open_ends(a_pt, u, length, others, wide)
        m_lo = wide if open_lo else STOP_LINE_MARGIN
        m_hi = wide if open_hi else STOP_LINE_MARGIN
        out.append((a_pt, u, nrm, length, int(state), side0, m_lo, m_hi, True))
    return out


def _binds(ctx: DrivingContext, state: int, side0: float, emergency: float) -> bool:
    """Whether a red (``emergency``: :func:`emergency_stop_distance` of the ego now) or yellow
    line ``side0`` m ahead of the front binds (module constants)."""
    if state == RED:
        return emergency <= side0
    room0 = side0 - max(min(STOP_LINE_BUFFER_M, side0 - STOP_LINE_CREEP_M), 0.0)
    return ctx.ego_speed**2 <= 2 * COMFORT_DECEL * max(room0, 0.0)


def binding_stop_lines(ctx: DrivingContext) -> list[tuple[float, bool]]:
    """(side0 m, binds) of every red or yellow stop line ahead of the ego's front that a route
    line or the ego's lane crosses (:func:`light_distance`'s rule; another lane's line, which
    binds only where a sample's front crosses it, is not a stop ahead of the ego)."""
    emergency = emergency_stop_distance(ctx.ego_speed, ctx.ego_accel)
    return [
        (max(side0, 0.0), side0 < 0.0 or _binds(ctx, state, side0, emergency))
        for _, _, _, _, state, side0, _, _, crossed in _active_lines(ctx)
        if crossed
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
    for a_pt, u, nrm, length, state, side0, m_lo, m_hi, _ in lines:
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
