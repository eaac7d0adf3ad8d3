"""Hard constraints: which samples may be chosen (feasibility, collision probability, red
lines, following distance, stops on another lane's line), and which are safe but infeasible.
"""

from __future__ import annotations

from typing import cast

import numpy as np

from riskmap.lattice import (
    Lattice,
)
from riskmap.measurements import Measurements
from riskmap.types import NDArrayBool

P_COL_MAX = 0.5  # samples whose collision probability exceeds this at any step are excluded
MAX_EXCESS = 0.5  # a sample over a kinematic limit by more than 50 % is never chosen
# a stop may end on a reference line whose start offset is at most this much more than the
# nearest line's (m): a stop is planned in the lane the ego is in, not into the next one
LANE_CHANGE_STOP_M = 1.0
STANDSTILL_MPS = 0.1  # a sample ending slower than this ends at standstill


def lane_change_stops(lat: Lattice) -> NDArrayBool:
    """(S,) samples that end at standstill on a reference line the ego is not on.

    A line's start offset is ``|lat.d[:, 0]|``, the ego's lateral distance from it (m); a
    sample ends at standstill when its last speed is below ``STANDSTILL_MPS``. Such a sample is
    flagged when its line starts more than ``LANE_CHANGE_STOP_M`` farther from the ego than the
    nearest line: a stop stays in the ego's lane (or, half-way across, in either). Braking into
    a queue while changing lanes left a closed-loop ego standing 0.2 rad across the lane line,
    its rear in the next lane, where traffic from behind hit it (``grid`` seed 9 under lag).
    Lines that branch from the ego's lane (d0 alike) are all allowed.

    Args:
        lat: the lattice (``d`` (S, 31) m, ``v`` (S, 31) m/s).

    Returns:
        (S,) bool.
    """
    if lat.count == 0:
        return np.zeros(0, dtype=bool)
    start = np.abs(lat.d[:, 0])  # (S,) m
    return (lat.v[:, -1] < STANDSTILL_MPS) & (start > float(start.min()) + LANE_CHANGE_STOP_M)


def hard_constraints(lat: Lattice, m: Measurements) -> tuple[NDArrayBool, dict[str, int]]:
    """The samples that pass every hard constraint.

    Reasons: infeasible (curvature/acceleration limits), static_obstacle (a circle penetrates an
    obstacle, d_sdf < 0), red_light (crosses a binding red/yellow stop line), collision
    (P_col above ``P_COL_MAX`` at some step), lane_change_stop (a stop on a line the ego is
    not on: :func:`lane_change_stops`), following_distance (ends too close behind an agent
    ahead to stop behind it: :func:`riskmap.measurements.following_violation`).

    Args:
        lat: the S samples.
        m: their measurements.

    Returns:
        (S,) bool, the samples that pass, and the count excluded by each reason (a sample may
        have several).
    """
    reasons = {
        "infeasible": ~lat.feasible,
        "static_obstacle": np.any(m.d_sdf < 0.0, axis=1),
        "red_light": m.crosses_red,
        "collision": np.any(m.p_col > P_COL_MAX, axis=1),
        "lane_change_stop": lane_change_stops(lat),
    }
    if m.too_close is not None:
        reasons["following_distance"] = m.too_close
    bad = np.zeros(lat.count, dtype=bool)
    for r in reasons.values():
        bad |= r
    return ~bad, {k: int(v.sum()) for k, v in reasons.items()}


def safe_but_infeasible(lat: Lattice, m: Measurements) -> NDArrayBool:
    """The samples that fail only the kinematic limits.

    Args:
        lat: the S samples.
        m: their measurements.

    Returns:
        (S,) bool, True where 0 < ``lat.excess`` < inf and every safety constraint passes
        (static obstacles, red lights, collision, following distance).
    """
    return cast(
        NDArrayBool,
        (lat.excess > 0.0)
        & np.isfinite(lat.excess)
        & ~np.any(m.d_sdf < 0.0, axis=1)
        & ~m.crosses_red
        & ~np.any(m.p_col > P_COL_MAX, axis=1)
        & (np.ones(lat.count, dtype=bool) if m.too_close is None else ~m.too_close),
    )
