"""The fallback stop: how hard to brake for the nearest hazard and the stopping trajectory
along the ego's heading and the first route line.
"""

from __future__ import annotations

import numpy as np

from riskmap.context import DrivingContext
from riskmap.lattice import (
    T_GRID,
    heading_offset,
)
from riskmap.lowspeed import lowspeed_states
from riskmap.measurements import D_TL_NONE, Measurements
from riskmap.types import NDArrayF64

FALLBACK_DECEL = 3.0  # m/s^2, comfortable stop
EMERGENCY_DECEL = 8.0  # m/s^2, the fallback's hardest braking (a hazard nearer than a comfy stop)
STOP_MARGIN_M = 1.0  # m left before a hazard by the fallback stop


def hazard_gap(ctx: DrivingContext, m: Measurements | None = None) -> float:
    """Free distance ahead of the ego's front (m, ego frame) to the nearest hazard in its
    corridor at t = 0: a vehicle or person (box), a static obstacle (its polygon's edges), or a red
    or yellow stop line on a sample's way (``m.d_tl`` of the samples' first point); ``inf`` when
    there is none. A moving lead vehicle counts by the distance it needs to stop at
    ``FALLBACK_DECEL`` added to its gap."""
    half_l, half_w = 0.5 * float(ctx.ego_size[0]), 0.5 * float(ctx.ego_size[1])
    gaps = [np.inf]
    if len(ctx.agent_ids):
        now = ctx.agent_states[:, -1]  # (N, 5) [x, y, yaw, vx, vy]
        seen = ctx.agent_mask[:, -1]
        lateral = np.abs(now[:, 1]) < half_w + 0.5 * ctx.agent_sizes[:, 1] + 0.3
        ahead = seen & lateral & (now[:, 0] > 0.0)
        if ahead.any():
            u = np.maximum(now[ahead, 3], 0.0)  # lead speed along the ego's heading
            gap = now[ahead, 0] - half_l - 0.5 * ctx.agent_sizes[ahead, 0]
            gaps.append(float(np.min(gap + u**2 / (2 * FALLBACK_DECEL))))
    frac = np.linspace(0.0, 1.0, 41)[None, :, None]
    for poly in ctx.obstacles:
        corners = np.asarray(poly, dtype=np.float64)
        edges = np.roll(corners, -1, axis=0) - corners  # closed polygon, (P, 2)
        pts = (corners[:, None] + frac * edges[:, None]).reshape(-1, 2)  # points along the edges
        inside = (np.abs(pts[:, 1]) < half_w + 0.3) & (pts[:, 0] > 0.0)
        if inside.any():
            gaps.append(float(pts[inside, 0].min()) - half_l)
    if m is not None and m.d_tl.size:
        first = m.d_tl[:, 0]
        line_gaps = first[(first > 0.0) & (first < D_TL_NONE)]
        if line_gaps.size:
            gaps.append(float(line_gaps.min()) + ctx.ego_speed * 0.1)
    return float(min(gaps))


def stopping_decel(ctx: DrivingContext, m: Measurements | None = None) -> float:
    """Deceleration of the fallback stop (m/s^2): ``FALLBACK_DECEL``, or what stops
    ``STOP_MARGIN_M`` short of :func:`hazard_gap` when that is more, at most
    ``EMERGENCY_DECEL``."""
    v = max(ctx.ego_speed, 0.0)
    room = hazard_gap(ctx, m) - STOP_MARGIN_M
    need = v**2 / (2.0 * room) if room > 0.0 else EMERGENCY_DECEL
    return float(np.clip(need, FALLBACK_DECEL, EMERGENCY_DECEL))


STOP_AGAINST_LINE_RAD = 1.6  # past this off the first line's heading the stop ignores the line


def stopping_trajectory(ctx: DrivingContext, decel: float = FALLBACK_DECEL) -> NDArrayF64:
    """A stop: (30, 6) [t, x, y, yaw, v, a], ego frame.

    Decelerates at ``decel`` m/s^2 (``FALLBACK_DECEL``, comfortable, unless the planner needs
    more: :func:`stopping_decel`) until standstill, along a path that starts along the ego's
    heading with its current curvature and merges into the first route line at the current
    lateral offset (:func:`riskmap.lowspeed.lowspeed_states`, the low-speed lattice's paths):
    the first row turns no more than the car can in 0.1 s. (The stop used to follow the line
    with the line's heading from its first row whenever the ego was within 0.3 rad of it: a yaw
    jump of up to 17 degrees at no distance, which a closed-loop ego creeping into a queue was
    turned by, fallback after fallback.) More than ``STOP_AGAINST_LINE_RAD`` off the line
    (facing against it), along the ego's own heading on an arc of its current curvature.
    """
    ref = ctx.routes[0]
    t = T_GRID
    v0 = max(ctx.ego_speed, 0.0)
    t_stop = v0 / decel
    tc = np.minimum(t, t_stop)
    s = v0 * tc - 0.5 * decel * tc**2  # (31,) arc length travelled, m
    s_d = np.maximum(v0 - decel * t, 0.0)
    s_dd = np.where(t < t_stop, -decel, 0.0)
    k = float(np.clip(ctx.ego_yaw_rate / max(v0, 1.0), -0.25, 0.25))
    if heading_offset(ref) <= STOP_AGAINST_LINE_RAD:
        _, d0 = ref.origin_frenet
        xy, yaw, _, _, _ = lowspeed_states(ref, np.array([d0]), s[None], k)
        return np.column_stack((t[1:], xy[0, 1:], yaw[0, 1:], s_d[1:], s_dd[1:]))
    yaw = k * s
    if abs(k) > 1e-9:
        x, y = np.sin(k * s) / k, (1.0 - np.cos(k * s)) / k
    else:
        x, y = s, np.zeros_like(s)
    return np.column_stack((t[1:], x[1:], y[1:], yaw[1:], s_d[1:], s_dd[1:]))
