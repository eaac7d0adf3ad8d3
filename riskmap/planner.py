"""One planning cycle: lattice, measurements, cost, hard constraints, selection, answer.

``plan(ctx, prediction, params)`` is the single implementation used by the command line, the
service, the replay and closed-loop clients and the evaluation. ``plan_request`` runs it on a
plan-v1 document with the hand-set cost and the constant-velocity predictor, and
``build_response`` writes the plan-v1 response document.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from riskmap.context import ContextLimits, DrivingContext
from riskmap.contract import RISK_COMPONENTS, TIMING_STAGES, PlanRequest, parse_request
from riskmap.cost import CostBreakdown, CostParams, default_params, evaluate_cost
from riskmap.geometry.polyline import ReferenceLine
from riskmap.geometry.se2 import wrap_angle
from riskmap.lattice import (
    DT,
    HORIZON_S,
    T_GRID,
    Lattice,
    LatticeConfig,
    heading_offset,
    sample_lattice,
)
from riskmap.lowspeed import lowspeed_states
from riskmap.measurements import D_TL_NONE, CollisionSetup, Measurements, measure
from riskmap.prediction import Prediction, constant_velocity, prediction_document
from riskmap.situation import CURVE_LATERAL_ACCEL
from riskmap.types import NDArrayBool, NDArrayF64, NDArrayInt

P_COL_MAX = 0.5  # samples whose collision probability exceeds this at any step are excluded
FALLBACK_DECEL = 3.0  # m/s^2, comfortable stop
EMERGENCY_DECEL = 8.0  # m/s^2, the fallback's hardest braking (a hazard nearer than a comfy stop)
STOP_MARGIN_M = 1.0  # m left before a hazard by the fallback stop
MAX_EXCESS = 0.5  # a sample over a kinematic limit by more than 50 % is never chosen
# a stop may end on a reference line whose start offset is at most this much more than the
# nearest line's (m): a stop is planned in the lane the ego is in, not into the next one
LANE_CHANGE_STOP_M = 1.0
STANDSTILL_MPS = 0.1  # a sample ending slower than this ends at standstill


@dataclass
class PlanResult:
    """The outcome of one cycle, ego frame.

    Attributes:
        trajectory: (30, 6) [t, x, y, yaw, v, a] at t = 0.1 ... 3.0.
        selected_index: index into the samples, -1 for the fallback stop.
        status: "ok" or "fallback" (the service adds "degraded").
        valid: (S,) bool, samples passing feasibility and the hard constraints.
        exclusions: count of samples excluded by each reason.
    """

    lattice: Lattice
    measurements: Measurements
    costs: CostBreakdown
    valid: NDArrayBool
    selected_index: int
    status: str
    trajectory: NDArrayF64
    exclusions: dict[str, int]
    warnings: list[str] = field(default_factory=list)
    timing_ms: dict[str, float] = field(default_factory=dict)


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
    """(S,) samples that pass, and the count excluded by each reason (a sample may have several).

    Reasons: infeasible (curvature/acceleration limits), static_obstacle (a circle penetrates an
    obstacle, d_sdf < 0), red_light (crosses a binding red/yellow stop line), collision
    (P_col above ``P_COL_MAX`` at some step), lane_change_stop (a stop on a line the ego is
    not on: :func:`lane_change_stops`), following_distance (ends too close behind an agent
    ahead to stop behind it: :func:`riskmap.measurements.following_violation`).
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
    """(S,) samples that fail only the kinematic limits (0 < ``lat.excess`` < inf) and pass
    every safety constraint (static obstacles, red lights, collision, following distance)."""
    return (
        (lat.excess > 0.0)
        & np.isfinite(lat.excess)
        & ~np.any(m.d_sdf < 0.0, axis=1)
        & ~m.crosses_red
        & ~np.any(m.p_col > P_COL_MAX, axis=1)
        & (np.ones(lat.count, dtype=bool) if m.too_close is None else ~m.too_close)
    )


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
        ahead = first[(first > 0.0) & (first < D_TL_NONE)]
        if ahead.size:
            gaps.append(float(ahead.min()) + ctx.ego_speed * 0.1)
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
    return np.sqrt(np.maximum(ahead - 2.0 * CURVE_PREVIEW_DECEL * s, 0.0))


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


def _trajectory(lat: Lattice, i: int) -> NDArrayF64:
    """Sample ``i`` of ``lat`` as the answer's rows: (30, 6) [t, x, y, yaw, v, a], ego frame,
    t = 0.1 ... 3.0 s."""
    return np.column_stack((T_GRID[1:], lat.xy[i, 1:], lat.yaw[i, 1:], lat.v[i, 1:], lat.a[i, 1:]))


def plan(
    ctx: DrivingContext,
    prediction: Prediction | None = None,
    params: CostParams | None = None,
    num_samples: int = 400,
    lattice_config: LatticeConfig | None = None,
) -> PlanResult:
    """Plan one cycle.

    Args:
        ctx: the driving context (ego frame).
        prediction: agents' SeqMVN mixtures in the ego frame (constant velocity if None).
        params: cost parameters (the hand-set default if None).
        num_samples: requested lattice size (the actual count is close; see ``lattice``).
    """
    timing: dict[str, float] = {}
    t0 = time.perf_counter()
    pred = prediction if prediction is not None else constant_velocity(ctx)
    pred.check()
    params = params or default_params()
    lat = sample_lattice(ctx, num_samples, lattice_config)
    t1 = time.perf_counter()
    m = measure(ctx, lat, pred)
    t2 = time.perf_counter()
    v_target = target_speeds(ctx, lat)
    costs = evaluate_cost(m, params, v_target)
    valid, exclusions = hard_constraints(lat, m)
    bad = ~np.isfinite(costs.cost)
    if np.any(bad):  # a broken prediction or parameter must exclude, never win the argmin
        exclusions["non_finite"] = int(bad.sum())
        valid &= ~bad
    warnings: list[str] = []
    if not np.any(valid):
        # Nothing within the kinematic limits (e.g. a fast turn on a coarse centreline): rather
        # than brake, take the sample that exceeds them least, among those that pass every
        # safety constraint (obstacles, lights, collision, heading) and stay within
        # ``MAX_EXCESS``.
        near = (lat.excess > 0.0) & (lat.excess <= MAX_EXCESS)
        if np.any(near):  # measure them (infeasible samples are not measured by default)
            m2 = measure(ctx, lat, pred, evaluate=near)
            m.d_sdf[near], m.p_col[near] = m2.d_sdf[near], m2.p_col[near]
            if m.too_close is not None and m2.too_close is not None:
                m.too_close[near] = m2.too_close[near]
            costs = evaluate_cost(m, params, v_target)
            bad = ~np.isfinite(costs.cost)
        soft = near & safe_but_infeasible(lat, m) & ~bad
        if np.any(soft):
            least = float(lat.excess[soft].min())
            valid = soft & (lat.excess <= least + 0.05)
            warnings.append(
                f"no sample within the kinematic limits: chose among the least-exceeding ones "
                f"({100 * least:.0f} % over a limit)"
            )
    if np.any(valid):
        idx = int(np.argmin(np.where(valid, costs.cost, np.inf)))  # valid costs are finite
        traj = _trajectory(lat, idx)
        status = "ok"
    else:
        idx = -1
        decel = stopping_decel(ctx, m)
        traj = stopping_trajectory(ctx, decel)
        status = "fallback"
        why = ", ".join(f"{k} {v}" for k, v in exclusions.items() if v)
        how = "stopping" if decel <= FALLBACK_DECEL else f"braking at {decel:.1f} m/s^2"
        warnings.append(f"no acceptable sample ({why} of {lat.count} excluded): {how}")
    t3 = time.perf_counter()
    timing.update(lattice=(t1 - t0) * 1e3, measurements=(t2 - t1) * 1e3, cost=(t3 - t2) * 1e3)
    return PlanResult(
        lattice=lat,
        measurements=m,
        costs=costs,
        valid=valid,
        selected_index=idx,
        status=status,
        trajectory=traj,
        exclusions=exclusions,
        warnings=warnings,
        timing_ms=timing,
    )


def _costs_of(
    m: Measurements,
    params: CostParams,
    v_target: NDArrayF64,
    rows: NDArrayInt,
    count: int | None = None,
) -> CostBreakdown:
    """:func:`evaluate_cost` of samples ``rows`` (R,) only (v_target (S, 1) or (S, 30) per
    sample): (R,) arrays, or, given ``count`` S, (S,) arrays holding them at ``rows`` and NaN
    elsewhere (a sample's cost does not depend on which others are evaluated)."""
    if count is not None and len(rows) == count:
        return evaluate_cost(m, params, v_target)
    part = evaluate_cost(m.take(rows), params, v_target[rows])
    if count is None:
        return part
    out = {}
    for name in part.__dataclass_fields__:
        v = getattr(part, name)
        out[name] = np.full((count, *v.shape[1:]), np.nan)
        out[name][rows] = v
    return CostBreakdown(**out)


LAZY_FIRST_BATCH = 16  # samples integrated in the lazy selection's first round
LAZY_GROWTH = 1.5  # each later round integrates this many times as many


def plan_trajectory(
    ctx: DrivingContext,
    prediction: Prediction | None = None,
    params: CostParams | None = None,
    num_samples: int = 400,
    lattice_config: LatticeConfig | None = None,
) -> PlanResult:
    """:func:`plan`'s answer (trajectory, selected_index, status, warnings), integrating P_col
    only for the samples that can still win: for answers without per-sample values.

    Exact branch and bound: the cost without its collision term is a lower bound of the cost
    (w_col >= 0, P_col >= 0, and rounding is monotone), and P_col = 0 passes the collision
    constraint, so the samples that pass every other hard constraint are visited by that bound
    (lowest first, ties by index), P_col is integrated for rounds of them (``LAZY_FIRST_BATCH``
    samples, then ``LAZY_GROWTH`` times more each round), and the search stops once the best
    valid cost is below the next bound: no sample left can reach it. During the rounds a cost
    is estimated as its bound plus the mean weighted P_col, with a margin for rounding (1e-9 of
    the magnitudes summed); the evaluated samples' exact costs (:func:`evaluate_cost`) and
    :func:`hard_constraints` then pick the sample, and prove the stop (the best of them must
    cost less than the estimate that stopped the search). A sample's P_col and cost do not
    depend on which other samples are evaluated, so the choice is argmin's in :func:`plan`.
    Where no evaluated sample is valid (or the proof fails), or a weight w_col is negative,
    :func:`plan` answers (its fallbacks need every sample measured). Samples outside the
    kinematic limits can win only there, so they are not measured here (``measure``'s
    ``only_evaluated``; their ``costs`` are NaN), and where no agent comes near the samples
    (no :class:`CollisionSetup`) P_col is 0 everywhere and the bound is the cost: no rounds. In
    the result only the evaluated samples (``valid``, and the rows of ``measurements.p_col``
    and ``costs``) carry full values; the other feasible ones keep their bound and P_col 0, and
    ``exclusions`` counts among the evaluated ones for the collision reason.
    """
    pred = prediction if prediction is not None else constant_velocity(ctx)
    params = params or default_params()
    if np.any(~(params.per_step()[2] >= 0.0)):  # no bound without a non-negative w_col
        return plan(ctx, pred, params, num_samples, lattice_config)
    t0 = time.perf_counter()
    pred.check()
    lat = sample_lattice(ctx, num_samples, lattice_config)
    t1 = time.perf_counter()
    # infeasible samples are never chosen here (plan's fallbacks measure them): not measured
    m = measure(ctx, lat, pred, collision=False, only_evaluated=True)
    t2 = time.perf_counter()
    v_target = target_speeds(ctx, lat)
    live = np.flatnonzero(lat.feasible)
    costs = _costs_of(m, params, v_target, live, lat.count)  # the bound: P_col = 0
    bound = costs.cost
    valid, exclusions = hard_constraints(lat, m)
    cand = np.flatnonzero(valid & np.isfinite(bound))
    setup = CollisionSetup.build(ctx, pred, lat, lat.feasible)  # measure()'s pre-gate box
    if setup is None:  # no agent near: P_col is 0 everywhere, the bound is the cost
        if not len(cand):
            return plan(ctx, pred, params, num_samples, lattice_config)
        best = int(cand[np.argmin(bound[cand])])  # lowest index among ties, as plan's argmin
        t3 = time.perf_counter()
        return PlanResult(
            lattice=lat,
            measurements=m,
            costs=costs,
            valid=valid & np.isfinite(bound),
            selected_index=best,
            status="ok",
            trajectory=_trajectory(lat, best),
            exclusions=exclusions,
            timing_ms={
                "lattice": (t1 - t0) * 1e3,
                "measurements": (t2 - t1) * 1e3,
                "cost": (t3 - t2) * 1e3,
                "evaluated": 0.0,
            },
        )
    order = cand[np.argsort(bound[cand], kind="stable")]
    w_col = params.per_step()[2]
    # the rounds estimate a sample's cost as bound + mean(w_col P_col); evaluated in another
    # order it is off by rounding only, far below 1e-9 of the magnitudes summed
    beta = params.per_step()[0]
    if params.form == "risk" and np.all(beta >= 0.0):  # every risk term >= 0: risk sums them
        scale = np.abs(costs.risk) + np.abs(costs.smooth) + np.abs(costs.speed)
    else:
        scale = np.abs(costs.channel_risk).sum(axis=-1).mean(axis=1) + np.abs(costs.smooth)
        scale += np.abs(costs.speed)
    evaluated = np.zeros(lat.count, dtype=bool)
    best_hi, pos, size = np.inf, 0, LAZY_FIRST_BATCH  # best_hi: above the best valid cost
    while pos < len(order) and not best_hi < bound[order[pos]]:
        rows = np.sort(order[pos : pos + size])
        pos, size = pos + len(rows), int(LAZY_GROWTH * size)
        evaluated[rows] = True
        if setup is not None:
            m.p_col[rows] = -np.expm1(setup.log_free(rows).reshape(m.p_col.shape)[rows])
        col = (w_col * m.p_col[rows]).mean(axis=1)
        high = bound[rows] + col + 1e-9 * (scale[rows] + np.abs(col))
        # the collision constraint as hard_constraints has it; the check after the loop is the
        # proof, so a rule changed there costs rounds here, never the exact choice
        ok = ~np.any(m.p_col[rows] > P_COL_MAX, axis=1) & np.isfinite(high)
        if np.any(ok):
            best_hi = min(best_hi, float(high[ok].min()))
    # the exact costs of the evaluated samples; no other sample can cost less than best_hi
    rows = np.flatnonzero(evaluated)
    part = _costs_of(m, params, v_target, rows)
    for name in costs.__dataclass_fields__:
        getattr(costs, name)[rows] = getattr(part, name)
    valid, exclusions = hard_constraints(lat, m)
    ok = valid[rows] & np.isfinite(part.cost)
    if not np.any(ok) or not part.cost[ok].min() < best_hi:  # no valid sample: plan's fallbacks
        return plan(ctx, pred, params, num_samples, lattice_config)
    best = int(rows[np.argmin(np.where(ok, part.cost, np.inf))])  # lowest index among ties
    traj = _trajectory(lat, best)
    t3 = time.perf_counter()
    return PlanResult(
        lattice=lat,
        measurements=m,
        costs=costs,
        valid=valid & evaluated & np.isfinite(costs.cost),
        selected_index=best,
        status="ok",
        trajectory=traj,
        exclusions=exclusions,
        timing_ms={
            "lattice": (t1 - t0) * 1e3,
            "measurements": (t2 - t1) * 1e3,
            "cost": (t3 - t2) * 1e3,
            "evaluated": float(evaluated.sum()),
        },
    )


# --------------------------------------------------------------------------------------------
def params_digest(params: CostParams) -> str:
    """sha256 of a cost configuration (so that clients can tell configurations apart)."""
    import hashlib

    parts = [
        np.asarray(x, dtype=np.float64).tobytes()
        for x in (
            params.beta,
            params.lam,
            params.w_col,
            params.w_smooth,
            params.w_d,
        )
    ]
    parts.append(params.form.encode())
    return hashlib.sha256(b"|".join(parts)).hexdigest()


HANDSET_MODEL = {
    "name": "handset-cost+constant-velocity",
    "version": "0",
    "sha256": params_digest(default_params()),
}


def request_route_index(ctx: DrivingContext, route_index: NDArrayInt) -> NDArrayInt:
    """(S,) each sample's line as an index into the request's ``map.route``: ``ctx.routes``
    leaves out degenerate lines (``ctx.route_source`` maps them back), so the lattice's own
    ``route_index`` (S,) is into ``ctx.routes``."""
    src = ctx.route_source
    if len(src) and src.tolist() != list(range(len(ctx.routes))):
        return src[np.asarray(route_index, dtype=np.int64)]
    return np.asarray(route_index, dtype=np.int64)


def build_response(
    result: PlanResult,
    ctx: DrivingContext,
    *,
    request_id: str | None,
    model: dict[str, str],
    return_level: str = "summary",
    frame: str = "map",
    status: str | None = None,
    warnings: list[str] | None = None,
    timing_ms: dict[str, float] | None = None,
    prediction: Prediction | None = None,
) -> dict[str, Any]:
    """The plan-v1 response document (plain lists and floats, ready for JSON or msgpack).

    Positions are returned in the request's map frame unless ``frame == "ego"``. ``prediction``
    (where given, for ``options.predictions``) is answered as ``predictions``.
    """
    traj = result.trajectory.copy()
    if frame == "map":
        traj[:, 1:3] = ctx.pose.transform_points(traj[:, 1:3])
        traj[:, 3] += ctx.pose.yaw
    traj[:, 3] = wrap_angle(traj[:, 3])
    doc: dict[str, Any] = {
        "request_id": request_id,
        "status": status or result.status,
        "warnings": list(ctx.warnings) + list(result.warnings) + list(warnings or []),
        "model": dict(model),
        "frame": frame,
        "trajectory": traj.tolist(),
        "selected_index": result.selected_index,
    }
    if return_level in ("summary", "full"):
        c = result.costs
        samples: dict[str, Any] = {
            "count": result.lattice.count,
            "cost": c.cost.tolist(),
            "risk": c.risk.tolist(),
            "components": {
                name: c.components[:, i].tolist() for i, name in enumerate(RISK_COMPONENTS)
            },
            "valid": result.valid.tolist(),
            "route_index": request_route_index(ctx, result.lattice.route_index).tolist(),
        }
        if return_level == "full":
            pts = result.lattice.xy[:, 1:]
            if frame == "map":
                pts = ctx.pose.transform_points(pts)
            samples["points"] = pts.tolist()
            samples["point_risk"] = c.point_risk.tolist()
        doc["samples"] = samples
    if prediction is not None:
        pose = ctx.pose if frame == "map" else None
        doc["predictions"] = prediction_document(prediction, ctx.agent_ids, pose)
    doc["timing_ms"] = dict(timing_ms or {})
    return doc


def stage_ms(names: tuple[str, ...], marks: tuple[float, ...]) -> dict[str, float]:
    """Milliseconds between consecutive ``time.perf_counter()`` marks, one per stage name
    (``len(marks) == len(names) + 1``)."""
    return {n: (marks[i + 1] - marks[i]) * 1e3 for i, n in enumerate(names)}


def plan_request(
    doc: PlanRequest | dict[str, Any],
    *,
    limits: ContextLimits | None = None,
    prediction_fn: Any = None,
    params: CostParams | None = None,
    model: dict[str, str] | None = None,
) -> dict[str, Any]:
    """Plan a plan-v1 request end to end and return the response document.

    ``prediction_fn(ctx) -> Prediction`` defaults to constant velocity; ``params`` to the
    hand-set cost. Raises :class:`riskmap.errors.RequestError` for a bad request.
    """
    t0 = time.perf_counter()
    req = parse_request(doc)
    t1 = time.perf_counter()
    ctx = DrivingContext.from_request(req, limits)
    t2 = time.perf_counter()
    pred = prediction_fn(ctx) if prediction_fn is not None else constant_velocity(ctx)
    t3 = time.perf_counter()
    result = plan(ctx, pred, params, req.options.num_samples)
    t4 = time.perf_counter()
    timing = stage_ms(TIMING_STAGES[:4], (t0, t1, t2, t3, t4))  # no encode stage here
    timing["total"] = (t4 - t0) * 1e3
    return build_response(
        result,
        ctx,
        request_id=req.request_id,
        model=model or HANDSET_MODEL,
        return_level=req.options.return_,
        frame=req.options.output_frame,
        timing_ms=timing,
        prediction=pred if req.options.predictions else None,
    )


__all__ = [
    "DT",
    "HORIZON_S",
    "P_COL_MAX",
    "PlanResult",
    "build_response",
    "hard_constraints",
    "plan",
    "plan_request",
    "plan_trajectory",
    "stopping_decel",
    "stopping_trajectory",
]
