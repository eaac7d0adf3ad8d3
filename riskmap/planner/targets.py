"""The hand-set cost's target speed per sample point: the limit, less where a curve of the
sample's route line asks for less (previewed at a comfortable deceleration).
"""

from __future__ import annotations

from typing import cast

import numpy as np

from riskmap.context import DrivingContext
from riskmap.contract import DT
from riskmap.geometry.polyline import ReferenceLine
from riskmap.lattice import (
    T_GRID,
    Lattice,
)
from riskmap.situation import CURVE_LATERAL_ACCEL
from riskmap.types import NDArrayF64

CURVE_PREVIEW_DECEL = 2.0  # m/s^2: the target speed falls towards a curve ahead at this rate
# the curve target never asks for less than a turning speed (16 km/h): at 2.5 m/s^2 a 6 m
# junction turn asked for 3.3 m/s, the ego came into it below the low-speed lattice's 3 m/s,
# whose paths there ran wide of the turning line, and it stood mid-turn (generated seed 89)
CURVE_MIN_SPEED = 4.5  # m/s


def curve_speed_envelope(ref: ReferenceLine) -> NDArrayF64:
    """(P,) m/s at the line's points (station ``i * ref.spacing``): the highest speed from which
    a stop-free deceleration of ``CURVE_PREVIEW_DECEL`` reaches every later point no faster than
    its curve speed ``max(sqrt(CURVE_LATERAL_ACCEL / |curvature|), CURVE_MIN_SPEED)``:
    ``v(s)^2 = min over s' >= s of (v_curve(s')^2 + 2 D (s' - s))``, a reverse running minimum.
    """
    s = np.arange(len(ref.curvature)) * ref.spacing
    v2 = np.maximum(
        CURVE_LATERAL_ACCEL / np.maximum(np.abs(ref.curvature), 1e-9), CURVE_MIN_SPEED**2
    )  # (P,) m^2/s^2
    ahead = np.minimum.accumulate((v2 + 2.0 * CURVE_PREVIEW_DECEL * s)[::-1])[::-1]
    return cast(NDArrayF64, np.sqrt(np.maximum(ahead - 2.0 * CURVE_PREVIEW_DECEL * s, 0.0)))


def target_speeds(ctx: DrivingContext, lat: Lattice) -> NDArrayF64:
    """The hand-set cost's target speed ``v_bar`` per step, one profile per route line: the
    line's speed limit, or less before and in a curve of it. The profile is a reference drive
    along the line from the ego's station, at each step as fast as the line's
    :func:`curve_speed_envelope` allows where the reference is then (the curve speed at
    ``CURVE_LATERAL_ACCEL``, 2.5 m/s^2 of lateral acceleration, falling towards a curve ahead
    at ``CURVE_PREVIEW_DECEL``, so that slowing starts before the curve is inside the 3 s
    horizon). One profile for all the line's samples: a target read at each sample's own
    station made a car standing in a curve cheaper than one moving on (its target stayed low),
    and a closed-loop ego stood 12 s after a turn (``random`` seed 1). With the limit alone a
    25 m left turn was entered at 12-13 m/s (5.6-7 m/s^2 against the lattice's hard 6 m/s^2)
    and the ego left its route (``city`` seed 3).

    Args:
        lat: the lattice (``route_index`` (S,)).

    Returns:
        (S, 30) m/s at t = 0.1 ... 3.0 s.
    """
    t = T_GRID[1:]  # (30,)
    profiles = np.empty((len(ctx.routes), len(t)))
    for r, ref in enumerate(ctx.routes):
        limit = float(ctx.route_speed_limits[r])
        grid = np.arange(len(ref.curvature)) * ref.spacing
        env = np.minimum(curve_speed_envelope(ref), limit)  # (P,)
        s0 = ref.origin_frenet[0]
        v = np.full(len(t), limit)
        for _ in range(4):  # fixed point of s(t) = s0 + integral of env(s(t)) dt
            s_ref = s0 + np.cumsum(v) * DT
            v = np.interp(s_ref, grid, env)
        profiles[r] = v
    return profiles[lat.route_index]
