"""Following: samples that end the horizon too close behind an agent ahead to stop behind it
should it brake hard.
"""

from __future__ import annotations

import numpy as np

from riskmap.context import DrivingContext
from riskmap.contract import DT, TRAJECTORY_STEPS
from riskmap.lattice import Lattice
from riskmap.prediction import Prediction
from riskmap.types import NDArrayBool, NDArrayF64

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
    """The samples that end the horizon too close behind an agent ahead to stop behind it.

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
    lead the ego into it. A collision that far ahead is beyond the horizon of P_col, but no
    later cycle can avoid it. The gap needed is at least ``FOLLOW_STANDSTILL_GAP_M`` (a stop
    behind a standing car, or a crawl in a queue, keeps that much room instead of creeping
    into contact).

    Args:
        ctx: the driving context (ego frame).
        pred: the agents' SeqMVN mixtures, ego frame.
        lat: the S samples.
        skip: (S,) bool, samples never flagged (besides those that stand still: their end
            within ``FOLLOW_STAND_M`` of the start).

    Returns:
        (S,) bool, True where the sample ends too close.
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
