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

from dataclasses import dataclass, fields
from typing import Any

import numpy as np

from riskmap.context import DrivingContext
from riskmap.lattice import Lattice
from riskmap.measurements.blocks import (
    BLOCK_ELEMENTS,
    row_blocks,
)
from riskmap.measurements.collision import (
    GATE_SIGMAS,
    PAIR_BLOCK,
    PRUNE_Z,
    VRU_CLEARANCE_M,
    VRU_TYPES,
    CollisionSetup,
    collision_half_extents,
    collision_octagon,
    collision_probability,
    ctx_agent_yaw,
    sample_aligned,
)
from riskmap.measurements.distances import (
    COMFORT_DECEL,
    D_SDF_MAX,
    D_TL_NONE,
    EMERGENCY_DECEL,
    EMERGENCY_JERK,
    OWN_LANE_M,
    OWN_LANE_RAD,
    PAST_LINE_HOLD_M,
    RED,
    ROUTE_EXTEND_M,
    STOP_BAR_GAP_M,
    STOP_DECEL_SLACK,
    STOP_HOLD_M,
    STOP_HOLD_SPEED,
    STOP_LINE_BUFFER_M,
    STOP_LINE_CREEP_M,
    STOP_LINE_MARGIN,
    STOP_LINE_MIN_FACING,
    STOP_LINE_OVERLAP_M,
    YELLOW,
    binding_stop_lines,
    emergency_stop_distance,
    light_distance,
    obstacle_distance,
    reference_distance,
)
from riskmap.measurements.following import (
    FOLLOW_AGENT_DECEL,
    FOLLOW_BRAKING_MIN,
    FOLLOW_BRAKING_WINDOW_S,
    FOLLOW_EGO_DECEL,
    FOLLOW_LATERAL_MARGIN_M,
    FOLLOW_MIN_GAP_M,
    FOLLOW_MODE_PROB,
    FOLLOW_STAND_M,
    FOLLOW_STANDSTILL_GAP_M,
    braking_extrapolation,
    following_violation,
)
from riskmap.measurements.gaussian import (
    WEDGE_H_MAX,
    WEDGE_NH,
    WEDGE_NW,
    WEDGE_SEG_Z,
    gaussian_mass_in_polygons,
    polygon_mass,
    wedge_table,
)
from riskmap.prediction import Prediction
from riskmap.types import NDArrayBool, NDArrayF64, NDArrayInt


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
        taken: dict[str, Any] = {
            f.name: None if (v := getattr(self, f.name)) is None else v[rows] for f in fields(self)
        }
        return Measurements(**taken)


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


__all__ = [
    "BLOCK_ELEMENTS",
    "COMFORT_DECEL",
    "D_SDF_MAX",
    "D_TL_NONE",
    "EMERGENCY_DECEL",
    "EMERGENCY_JERK",
    "FOLLOW_AGENT_DECEL",
    "FOLLOW_BRAKING_MIN",
    "FOLLOW_BRAKING_WINDOW_S",
    "FOLLOW_EGO_DECEL",
    "FOLLOW_LATERAL_MARGIN_M",
    "FOLLOW_MIN_GAP_M",
    "FOLLOW_MODE_PROB",
    "FOLLOW_STANDSTILL_GAP_M",
    "FOLLOW_STAND_M",
    "GATE_SIGMAS",
    "OWN_LANE_M",
    "OWN_LANE_RAD",
    "PAIR_BLOCK",
    "PAST_LINE_HOLD_M",
    "PRUNE_Z",
    "RED",
    "ROUTE_EXTEND_M",
    "STOP_BAR_GAP_M",
    "STOP_DECEL_SLACK",
    "STOP_HOLD_M",
    "STOP_HOLD_SPEED",
    "STOP_LINE_BUFFER_M",
    "STOP_LINE_CREEP_M",
    "STOP_LINE_MARGIN",
    "STOP_LINE_MIN_FACING",
    "STOP_LINE_OVERLAP_M",
    "VRU_CLEARANCE_M",
    "VRU_TYPES",
    "WEDGE_H_MAX",
    "WEDGE_NH",
    "WEDGE_NW",
    "WEDGE_SEG_Z",
    "YELLOW",
    "CollisionSetup",
    "Measurements",
    "binding_stop_lines",
    "braking_extrapolation",
    "collision_half_extents",
    "collision_octagon",
    "collision_probability",
    "ctx_agent_yaw",
    "emergency_stop_distance",
    "following_violation",
    "gaussian_mass_in_polygons",
    "light_distance",
    "measure",
    "obstacle_distance",
    "polygon_mass",
    "reference_distance",
    "row_blocks",
    "sample_aligned",
    "wedge_table",
]
