"""The road ahead of the ego in a few numbers: what decides how fast a driver wants to go.

The risk heads (stage 2) map the stage-1 context feature and these numbers to the cost's
parameters, among them the target speed ``v_bar``. The context feature alone is the ego token
of a network trained to predict the *other* agents; it says little about whether the ego's own
lane is free, so a target speed learnt from it and the current speed stayed the current speed
(a car at 3 m/s on an empty road under a green light kept 3 m/s). Measured here, by the same
numpy code in training and serving:

- ``lead_gap`` (m): bumper gap to the nearest agent ahead in the ego's corridor along its first
  route line (``REACH_M`` when there is none), ``lead_speed`` (m/s) its speed along the line;
- ``stop_gap`` (m): from the ego's front to the nearest binding red or yellow stop line ahead
  (``REACH_M`` when none binds; binding as in :func:`riskmap.measurements.light_distance`);
- ``curve_speed`` (m/s): the speed the first line's sharpest curvature over the next
  ``max(CURVE_LOOKAHEAD_M, 4 s of driving)`` allows at ``CURVE_LATERAL_ACCEL``, at most the
  line's speed limit.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from riskmap.context import DrivingContext
from riskmap.types import NDArrayF32

REACH_M = 60.0  # m: gaps are capped here ("nothing within reach")
CORRIDOR_MARGIN_M = 0.5  # m added to the two half widths
CURVE_LOOKAHEAD_M = 20.0
CURVE_LATERAL_ACCEL = 2.5  # m/s^2
STALE_S = 0.5  # agents last seen longer ago than this are not leads


@dataclass(frozen=True)
class RoadAhead:
    """See the module docstring (metres, m/s)."""

    lead_gap: float
    lead_speed: float
    stop_gap: float
    curve_speed: float


def road_ahead(ctx: DrivingContext) -> RoadAhead:
    """The road ahead of ``ctx``'s ego along its first route line (module docstring)."""
    from riskmap.measurements import binding_stop_lines  # measurements imports the context too

    ref = ctx.routes[0]
    s0, d0 = ref.origin_frenet
    half_l, half_w = 0.5 * float(ctx.ego_size[0]), 0.5 * float(ctx.ego_size[1])
    limit = float(ctx.route_speed_limits[0])
    lead_gap, lead_speed = REACH_M, 0.0
    if ctx.num_agents:
        last = ctx.agent_last_index
        fresh = ctx.agent_mask.any(axis=1) & (
            last >= ctx.agent_mask.shape[1] - 1 - round(STALE_S / 0.1)
        )
        now = ctx.agent_current  # (N, 5) [x, y, yaw, vx, vy] ego frame
        s, d = ref.refine(now[:, 0:2], s0 + now[:, 0], iterations=3)
        _, _, th, _ = ref.interpolate(s)
        along = now[:, 3] * np.cos(th) + now[:, 4] * np.sin(th)
        gap = s - s0 - half_l - 0.5 * ctx.agent_sizes[:, 0]
        lateral = np.abs(d - d0) < half_w + 0.5 * ctx.agent_sizes[:, 1] + CORRIDOR_MARGIN_M
        ahead = fresh & lateral & (s > s0) & (gap > -half_l)
        if ahead.any():
            k = np.flatnonzero(ahead)[np.argmin(gap[ahead])]
            lead_gap = float(np.clip(gap[k], 0.0, REACH_M))
            lead_speed = float(along[k])
    stops = [side for side, binds in binding_stop_lines(ctx) if binds]
    stop_gap = float(min([REACH_M, *stops]))
    look = max(CURVE_LOOKAHEAD_M, 4.0 * ctx.ego_speed)
    _, _, _, k = ref.interpolate(s0 + np.linspace(0.0, look, 41))
    peak = float(np.abs(k).max())
    curve = np.sqrt(CURVE_LATERAL_ACCEL / peak) if peak > 1e-6 else np.inf
    return RoadAhead(lead_gap, lead_speed, stop_gap, float(min(curve, limit)))


# the risk heads' state input, in order; the scales bring each to about unit range
HEAD_STATE_FEATURES: tuple[str, ...] = (
    "speed",
    "speed_limit",
    "accel",
    "lead_gap",
    "lead_speed",
    "stop_gap",
    "curve_speed",
)
HEAD_STATE_SCALES: tuple[float, ...] = (15.0, 20.0, 3.0, REACH_M, 15.0, REACH_M, 20.0)
HEAD_STATE_SCALE: dict[str, float] = dict(zip(HEAD_STATE_FEATURES, HEAD_STATE_SCALES, strict=True))
# the state of the heads exported before the features above (manifests without
# ``risk_heads.state_features``): [speed, speed limit]
LEGACY_HEAD_STATE: tuple[str, ...] = ("speed", "speed_limit")


def check_state_features(features: tuple[str, ...] | list[str]) -> tuple[str, ...]:
    """``features`` as a tuple, checked: known names, no repeats, ``speed`` first (the target
    speed is learnt as an offset from it).

    Raises:
        ValueError: otherwise.
    """
    feats = tuple(features)
    unknown = [f for f in feats if f not in HEAD_STATE_SCALE]
    if unknown or len(set(feats)) != len(feats) or not feats or feats[0] != "speed":
        raise ValueError(
            f"state features must be distinct names of {list(HEAD_STATE_FEATURES)} with "
            f"'speed' first, got {list(feats)}"
        )
    return feats


def head_state(ctx: DrivingContext, features: tuple[str, ...] = HEAD_STATE_FEATURES) -> NDArrayF32:
    """(1, F) float32: the named features of ``ctx`` (m/s, m/s^2, m; unscaled), in order."""
    values: dict[str, float] = {
        "speed": ctx.ego_speed,
        "speed_limit": float(ctx.route_speed_limits[0]) if len(ctx.route_speed_limits) else 0.0,
        "accel": ctx.ego_accel,
    }
    if any(f not in values for f in features):
        ahead = road_ahead(ctx)
        values.update(
            lead_gap=ahead.lead_gap,
            lead_speed=ahead.lead_speed,
            stop_gap=ahead.stop_gap,
            curve_speed=ahead.curve_speed,
        )
    return np.array([[values[f] for f in features]], dtype=np.float32)
