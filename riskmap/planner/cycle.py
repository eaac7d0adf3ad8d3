"""One planning cycle of a validated plan-v1 request, for every caller (the service, the
command line, the kinematic loop): context, inference, the sample count, selection, the
response document, and when each stage ended.

The stages are ``riskmap.contract.TIMING_STAGES`` (decode, context, inference, planning,
encode): the caller decodes (bytes or a dict into a :class:`~riskmap.contract.PlanRequest`)
and encodes, :func:`run_cycle` runs the three in between and returns the clock at the end of
each, so that the service and the command line time the same stages the same way.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from riskmap.context import ContextLimits, DrivingContext
from riskmap.contract import TIMING_STAGES, PlanRequest, parse_request
from riskmap.cost import CostParams
from riskmap.planner.response import HANDSET_MODEL, build_response, stage_ms
from riskmap.planner.result import PlanResult
from riskmap.planner.selection import plan, plan_trajectory
from riskmap.prediction import Prediction, constant_velocity

# ctx -> (the agents' predicted mixtures, the cost parameters; None: the hand-set cost)
InferFn = Callable[[DrivingContext], tuple[Prediction, CostParams | None]]
# (ctx, request, clock after inference) -> (samples to plan with, warnings); fewer samples than
# requested degrade the answer ("deadline")
SampleFn = Callable[[DrivingContext, PlanRequest, float], tuple[int, list[str]]]


def constant_velocity_hand_set(ctx: DrivingContext) -> tuple[Prediction, CostParams | None]:
    """The default inference: the constant-velocity predictor and the hand-set cost."""
    return constant_velocity(ctx), None


@dataclass
class CycleOutcome:
    """What one cycle produced.

    Attributes:
        document: the plan-v1 response document without ``timing_ms`` (the caller adds it once
            its own stages are known), map or ego frame as the request asks.
        result: the planner's :class:`PlanResult` (ego frame at t = 0).
        ctx, prediction: the context and the agents' predicted mixtures it was planned on.
        status: ``document["status"]``: the planner's, or ``degraded`` where the context was
            clipped or fewer samples than requested were planned.
        degraded: why it is degraded (``clipped``, ``deadline``).
        requested, samples: the samples asked for and planned with.
        marks: ``time.perf_counter()`` at the end of the context, inference and planning stages.
    """

    document: dict[str, Any]
    result: PlanResult
    ctx: DrivingContext
    prediction: Prediction
    status: str
    requested: int
    samples: int
    marks: tuple[float, float, float]
    degraded: list[str] = field(default_factory=list)


def run_cycle(
    req: PlanRequest,
    *,
    limits: ContextLimits | None = None,
    infer: InferFn = constant_velocity_hand_set,
    sample_count: SampleFn | None = None,
    model: dict[str, str] | None = None,
) -> CycleOutcome:
    """Plan one validated request: context, ``infer``, the sample count, selection, response.

    ``sample_count`` (the service's real-time budget) may plan with fewer samples than
    ``options.num_samples``; without it every requested sample is planned. ``return:
    "trajectory"`` selects lazily (:func:`plan_trajectory`, the same choice as :func:`plan`,
    which every other return level uses). ``model`` is the response's ``model`` reference
    (default: the hand-set one).

    Raises:
        riskmap.errors.RequestError: the request cannot be planned (from the context).
    """
    ctx = DrivingContext.from_request(req, limits)
    t_context = time.perf_counter()
    prediction, params = infer(ctx)
    t_inference = time.perf_counter()
    opts = req.options
    requested = opts.num_samples
    samples, warnings = (
        (requested, []) if sample_count is None else sample_count(ctx, req, t_inference)
    )
    degraded = ["deadline"] if samples < requested else []
    planner = plan_trajectory if opts.return_ == "trajectory" else plan
    result = planner(ctx, prediction, params, samples)
    t_planning = time.perf_counter()
    if ctx.warnings:
        degraded.append("clipped")
    status = "degraded" if degraded and result.status == "ok" else result.status
    document = build_response(
        result,
        ctx,
        request_id=req.request_id,
        model=model or HANDSET_MODEL,
        return_level=opts.return_,
        frame=opts.output_frame,
        status=status,
        warnings=warnings,
        prediction=prediction if opts.predictions else None,
    )
    document.pop("timing_ms", None)
    return CycleOutcome(
        document=document,
        result=result,
        ctx=ctx,
        prediction=prediction,
        status=status,
        requested=requested,
        samples=samples,
        marks=(t_context, t_inference, t_planning),
        degraded=degraded,
    )


def plan_request(
    doc: PlanRequest | dict[str, Any],
    *,
    limits: ContextLimits | None = None,
    prediction_fn: Callable[[DrivingContext], Prediction] | None = None,
    params: CostParams | None = None,
    model: dict[str, str] | None = None,
) -> dict[str, Any]:
    """Plan a plan-v1 request end to end (:func:`run_cycle`) and return the response document
    with ``timing_ms`` of the stages it ran (no ``encode``: the caller serialises).

    ``prediction_fn(ctx) -> Prediction`` defaults to constant velocity; ``params`` to the
    hand-set cost. Raises :class:`riskmap.errors.RequestError` for a bad request.
    """
    t_start = time.perf_counter()
    req = parse_request(doc)
    t_decode = time.perf_counter()

    def infer(ctx: DrivingContext) -> tuple[Prediction, CostParams | None]:
        pred = prediction_fn(ctx) if prediction_fn is not None else constant_velocity(ctx)
        return pred, params

    out = run_cycle(req, limits=limits, infer=infer, model=model)
    timing = stage_ms(TIMING_STAGES[:4], (t_start, t_decode, *out.marks))
    timing["total"] = (out.marks[-1] - t_start) * 1e3
    out.document["timing_ms"] = timing
    return out.document
