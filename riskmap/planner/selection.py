"""Selection: the lattice of a context measured and costed, the hard constraints applied, the
least-cost valid sample chosen (every sample evaluated: :func:`plan`; only as many as the
choice needs, the same choice: :func:`plan_trajectory`), the fallback stop otherwise.
"""

from __future__ import annotations

import time

import numpy as np

from riskmap.context import DrivingContext
from riskmap.cost import CostBreakdown, CostParams, default_params, evaluate_cost
from riskmap.lattice import (
    T_GRID,
    Lattice,
    LatticeConfig,
    sample_lattice,
)
from riskmap.measurements import CollisionSetup, Measurements, measure
from riskmap.planner.constraints import (
    MAX_EXCESS,
    P_COL_MAX,
    hard_constraints,
    safe_but_infeasible,
)
from riskmap.planner.fallback import (
    FALLBACK_DECEL,
    stopping_decel,
    stopping_trajectory,
)
from riskmap.planner.result import (
    PlanResult,
)
from riskmap.planner.targets import (
    target_speeds,
)
from riskmap.prediction import Prediction, constant_velocity
from riskmap.types import NDArrayF64, NDArrayInt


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
