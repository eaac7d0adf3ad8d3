"""One planning cycle: lattice, measurements, cost, hard constraints, selection, answer.

``plan(ctx, prediction, params)`` (:mod:`~riskmap.planner.selection`) is the single
implementation used by the command line, the service, the replay and closed-loop clients and the
evaluation; :func:`~riskmap.planner.cycle.run_cycle` runs one cycle of a validated request
(context, inference, sample count, selection, the response document of ``build_response``) for
the service and the command line alike, and ``plan_request`` is that cycle on a plan-v1
document with the hand-set cost and the constant-velocity predictor. The modules:
``constraints`` (hard constraints), ``fallback`` (the fallback stop), ``targets`` (hand-set
target speeds), ``selection``, ``response`` (the plan-v1 response document), ``result``
(``PlanResult``), ``cycle``.
"""

from __future__ import annotations

from riskmap.contract import DT
from riskmap.lattice import HORIZON_S
from riskmap.planner.constraints import (
    LANE_CHANGE_STOP_M,
    MAX_EXCESS,
    P_COL_MAX,
    STANDSTILL_MPS,
    hard_constraints,
    lane_change_stops,
    safe_but_infeasible,
)
from riskmap.planner.cycle import CycleOutcome, plan_request, run_cycle
from riskmap.planner.fallback import (
    EMERGENCY_DECEL,
    FALLBACK_DECEL,
    STOP_AGAINST_LINE_RAD,
    STOP_MARGIN_M,
    hazard_gap,
    stopping_decel,
    stopping_trajectory,
)
from riskmap.planner.response import (
    HANDSET_MODEL,
    build_response,
    params_digest,
    request_route_index,
    stage_ms,
)
from riskmap.planner.result import (
    PlanResult,
)
from riskmap.planner.selection import (
    LAZY_FIRST_BATCH,
    LAZY_GROWTH,
    plan,
    plan_trajectory,
)
from riskmap.planner.targets import (
    CURVE_MIN_SPEED,
    CURVE_PREVIEW_DECEL,
    curve_speed_envelope,
    target_speeds,
)

__all__ = [
    "CURVE_MIN_SPEED",
    "CURVE_PREVIEW_DECEL",
    "DT",
    "EMERGENCY_DECEL",
    "FALLBACK_DECEL",
    "HANDSET_MODEL",
    "HORIZON_S",
    "LANE_CHANGE_STOP_M",
    "LAZY_FIRST_BATCH",
    "LAZY_GROWTH",
    "MAX_EXCESS",
    "P_COL_MAX",
    "STANDSTILL_MPS",
    "STOP_AGAINST_LINE_RAD",
    "STOP_MARGIN_M",
    "CycleOutcome",
    "PlanResult",
    "build_response",
    "curve_speed_envelope",
    "hard_constraints",
    "hazard_gap",
    "lane_change_stops",
    "params_digest",
    "plan",
    "plan_request",
    "plan_trajectory",
    "request_route_index",
    "run_cycle",
    "safe_but_infeasible",
    "stage_ms",
    "stopping_decel",
    "stopping_trajectory",
    "target_speeds",
]
