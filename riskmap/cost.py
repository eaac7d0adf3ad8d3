"""The cost of lattice samples (paper III-E) and the hand-set default parameters.

Per sample point, the three distance channels map into risk ``R_D = beta * exp(lambda * D)``
(beta, lambda per channel, constant or one value per time step), beside the collision risk
``w_col * P_col``. A sample's risk is the mean over its 30 points of their summed risk, and

    cost = risk + w_acc * mean(a^2) + w_yaw * mean(omega^2) + w_d * mean(|v_bar - v|)

with ``v_bar`` the target speed per step (the route's speed limit for the hand-set cost, the
learned decoder's output otherwise). The LN variant of the ablation replaces each
``beta * exp(lambda * D)`` by ``beta * D + lambda`` (a linear scalar and bias).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from riskmap.contract import TRAJECTORY_STEPS
from riskmap.measurements import Measurements
from riskmap.types import NDArrayF64

CHANNELS: tuple[str, ...] = ("reference_lane", "static_obstacle", "traffic_light")
STEPS = TRAJECTORY_STEPS


@dataclass
class CostParams:
    """Cost parameters for one planning cycle.

    Attributes:
        beta, lam: (3,) constant or (3, 30) time-varying, per channel in ``CHANNELS`` order.
        w_col: () or (30,) weight of the collision probability.
        w_smooth: (2,) weights of mean squared acceleration and yaw rate.
        w_d: weight of the mean absolute speed deviation.
        v_target: (30,) target speed per step m/s, or None for each sample's route speed limit.
        form: "risk" (beta * exp(lambda * d)) or "linear" (beta * d + lambda).
    """

    beta: NDArrayF64
    lam: NDArrayF64
    w_col: NDArrayF64
    w_smooth: NDArrayF64
    w_d: float
    v_target: NDArrayF64 | None = None
    form: str = "risk"

    def per_step(self) -> tuple[NDArrayF64, NDArrayF64, NDArrayF64]:
        """beta, lambda as (3, 30) and w_col as (30,), broadcasting constants over time."""
        beta = np.broadcast_to(np.asarray(self.beta, float).reshape(3, -1), (3, STEPS))
        lam = np.broadcast_to(np.asarray(self.lam, float).reshape(3, -1), (3, STEPS))
        w_col = np.broadcast_to(np.asarray(self.w_col, float).reshape(-1), (STEPS,))
        return beta, lam, w_col


# the exponent of a distance channel is capped: risk <= beta * e^10 per point. Far beyond any
# plausible choice (the hand-set reference-lane risk reaches it 16.7 m off the lane), it keeps
# learned lambdas from producing overflowing costs (and their gradients) in training
EXP_CLAMP = 10.0


def default_params() -> CostParams:
    """The documented hand-set cost (docs/planner.md): used until a learned model is loaded.

    reference lane: beta 1.0, lambda 0.6 /m (1.0 on the line, 2.9 half a lane away);
    static obstacles: beta 2.0, lambda -2.0 /m (0.74 at 0.5 m, 0.04 at 2 m);
    traffic lights: beta 5.0, lambda -0.3 /m (2.0 at 3 m, 0.25 at 10 m; grows past the line);
    collision weight 20; smoothness 0.05 (m/s^2)^-2, 2.0 (rad/s)^-2; speed 0.3 per m/s.
    """
    return CostParams(
        beta=np.array([1.0, 2.0, 5.0]),
        lam=np.array([0.6, -2.0, -0.3]),
        w_col=np.array(20.0),
        w_smooth=np.array([0.05, 2.0]),
        w_d=0.3,
    )


@dataclass
class CostBreakdown:
    """Costs of S samples.

    Attributes:
        point_risk: (S, 30) summed risk of the four channels at each point.
        channel_risk: (S, 30, 4) risk per channel [reference_lane, static_obstacle,
            traffic_light, collision].
        components: (S, 4) mean over time of ``channel_risk``.
        risk: (S,) mean of ``point_risk``.  smooth: (S,).  speed: (S,).  cost: (S,).
    """

    point_risk: NDArrayF64
    channel_risk: NDArrayF64
    components: NDArrayF64
    risk: NDArrayF64
    smooth: NDArrayF64
    speed: NDArrayF64
    cost: NDArrayF64 = field(repr=False)


def evaluate_cost(m: Measurements, params: CostParams, v_target: NDArrayF64) -> CostBreakdown:
    """Cost of every sample.

    Args:
        m: measurements of S samples (S, 30).
        params: cost parameters.
        v_target: (S, 30) or (30,) target speed per point, m/s (used when
            ``params.v_target`` is None).
    """
    beta, lam, w_col = params.per_step()
    d = np.stack((m.d_ref, m.d_sdf, m.d_tl), axis=-1)  # (S, T, 3)
    if params.form == "linear":
        ch = beta.T[None] * d + lam.T[None]
    else:
        ch = beta.T[None] * np.exp(np.minimum(lam.T[None] * d, EXP_CLAMP))
    col = w_col[None] * m.p_col
    channel = np.concatenate((ch, col[..., None]), axis=-1)  # (S, T, 4)
    # channel.sum(axis=-1) written out in its order (numpy's reduction over a length-4 axis is
    # slow; the same sums bit for bit)
    point_risk = ((ch[..., 0] + ch[..., 1]) + ch[..., 2]) + col
    components = channel.mean(axis=1)
    risk = point_risk.mean(axis=1)
    w_acc, w_yaw = np.asarray(params.w_smooth, float)
    smooth = w_acc * np.mean(m.accel**2, axis=1) + w_yaw * np.mean(m.yaw_rate**2, axis=1)
    vt = params.v_target if params.v_target is not None else v_target
    speed = params.w_d * np.mean(np.abs(np.asarray(vt) - m.speed), axis=1)
    return CostBreakdown(
        point_risk=point_risk,
        channel_risk=channel,
        components=components,
        risk=risk,
        smooth=smooth,
        speed=speed,
        cost=risk + smooth + speed,
    )
