"""The planning runtime of one worker: it holds the loaded model (:mod:`service.inference`
loads it), the sample-rate estimate and the plan pipeline.

The model is loaded once at start-up (:func:`service.inference.load_model`, fail closed) and
warmed up with a few real plans of a synthetic scene before ``/readyz`` says ready.

``deadline_ms`` (or the ``budget_ms`` setting) is honoured by lowering the sample density: a
per-process running estimate (EWMAs per agent-count class) of planning milliseconds per sample
unit, learnt from the warm-up and every real request, says how many samples fit in what is left
of the budget.
"""

from __future__ import annotations

import bisect
import math
import threading
import time
from dataclasses import dataclass
from typing import Any

from riskmap import _kernels
from riskmap.allocator import tune_malloc
from riskmap.context import DrivingContext
from riskmap.contract import TIMING_STAGES, PlanRequest
from riskmap.cost import CostParams
from riskmap.errors import MalformedBodyError, RequestError
from riskmap.planner import run_cycle, stage_ms
from riskmap.planner.cycle import SampleFn
from riskmap.prediction import Prediction
from riskmap.synthetic import LANE_WIDTH, SyntheticAgent, straight_road
from riskmap.wire import decode_request
from service import codecs
from service.errors import ServiceError, logger
from service.inference import (
    Inference,
    ModelLoadError,
    PlanningModel,
    load_model,
)
from service.settings import Settings


def _inferred(inference: Inference) -> tuple[Prediction, CostParams | None]:
    """An adapter's :class:`Inference` as :func:`riskmap.planner.run_cycle` takes it."""
    return inference.prediction, inference.params


# ---------------------------------------------------------------------------------------------
# Sample-rate estimate
# ---------------------------------------------------------------------------------------------
AGENT_WEIGHT = 1.0  # prior: planning work per sample grows as 1 + AGENT_WEIGHT * ln(1 + agents)
AGENT_CLASSES = (0, 1, 4, 16, 48)  # lower edges of the agent-count classes learnt apart
HEADROOM = 0.9  # plan for 90 % of what is left of the budget


def agent_factor(agents: int) -> float:
    """Prior cost of one sample with ``agents`` agents, relative to one without any.

    Collision measurement dominates and grows with the agents near the samples, not with their
    count: agents beyond reach are gated out, so the cost saturates. ``1 + ln(1 + N)`` fits
    ``bench/planner.py`` (400 samples: 0 / 8 / 32 / 64 agents took 1 : 2.9 : 4.6 : 5.2 of the
    agent-free p50 on 2026-12-18, 1 : 3.1 : 5.0 : 5.8 in an earlier run; the prior gives
    1 : 3.2 : 4.5 : 5.2); the linear weight it replaces (1 + 0.25 N) said 1 : 3 : 9 : 17.
    """
    return 1.0 + AGENT_WEIGHT * math.log1p(max(agents, 0))


AGENT_CLASS_NAMES = tuple(
    f"{lo}" if hi == lo + 1 else (f"{lo}+" if hi is None else f"{lo}-{hi - 1}")
    for lo, hi in zip(AGENT_CLASSES, (*AGENT_CLASSES[1:], None), strict=True)
)  # "0", "1-3", "4-15", "16-47", "48+"


def agent_class(agents: int) -> int:
    """Index of the class of ``agents`` in ``AGENT_CLASSES`` (0; 1-3; 4-15; 16-47; 48+)."""
    return max(bisect.bisect_right(AGENT_CLASSES, agents) - 1, 0)


class SampleRateEstimator:
    """EWMAs of the milliseconds one sample costs, for choosing the sample count under a budget.

    Planning is kept as ms per *sample unit* (one sample weighted by :func:`agent_factor`),
    separately for each agent-count class (``AGENT_CLASSES``), because how much the agents cost
    depends on the scenes a client sends (how many of them come near the samples), which the
    prior cannot know. A class without an observation yet borrows the rate of the nearest class
    that has one (the prior's factor carries it over). Building and encoding the response is
    kept per sample and return level. Thread-safe.
    """

    def __init__(self, alpha: float = 0.2) -> None:
        self.alpha = alpha
        self._lock = threading.Lock()
        self._plan: dict[int, float] = {}  # agent class -> ms per sample unit
        self._last: float | None = None  # the rate of any class, for the gauge
        self._post: dict[str, float] = {}

    @staticmethod
    def units(samples: int, agents: int) -> float:
        return samples * agent_factor(agents)

    @property
    def plan_ms_per_unit(self) -> float:
        """Planning estimate of the class last updated, ms per sample unit (NaN before the
        first observation)."""
        return math.nan if self._last is None else self._last

    def rates(self) -> dict[str, float]:
        """ms per sample unit per learnt agent class, keyed by ``AGENT_CLASS_NAMES``."""
        with self._lock:
            return {AGENT_CLASS_NAMES[c]: r for c, r in sorted(self._plan.items())}

    def update(self, plan_ms: float, post_ms: float, samples: int, agents: int, level: str) -> None:
        if samples <= 0:
            return
        rate = plan_ms / self.units(samples, agents)
        post = post_ms / samples
        c = agent_class(agents)
        with self._lock:
            a = self.alpha
            old = self._plan.get(c)
            self._plan[c] = rate if old is None else (1 - a) * old + a * rate
            self._last = self._plan[c]
            old = self._post.get(level)
            self._post[level] = post if old is None else (1 - a) * old + a * post

    def _rate(self, agents: int) -> float | None:
        if not self._plan:
            return None
        c = agent_class(agents)
        if c in self._plan:
            return self._plan[c]
        nearest = min(self._plan, key=lambda k: (abs(k - c), -k))  # ties: the busier class
        return self._plan[nearest]

    def ms_per_sample(self, agents: int, level: str) -> float | None:
        """Estimated ms of planning plus encoding per sample for this many agents."""
        with self._lock:
            rate = self._rate(agents)
            if rate is None:
                return None
            post = self._post.get(level, max(self._post.values(), default=0.0))
            return rate * agent_factor(agents) + post

    def affordable(
        self, requested: int, agents: int, level: str, available_ms: float, floor: int
    ) -> tuple[int, float | None]:
        """Samples to plan within ``available_ms``: ``requested`` where it fits, else fewer
        but never below ``min(floor, requested)``; and the per-sample estimate used."""
        per = self.ms_per_sample(agents, level)
        if per is None or per <= 0.0:
            return requested, per
        fit = math.floor(max(available_ms, 0.0) * HEADROOM / per)
        return max(min(requested, fit), min(floor, requested)), per


# ---------------------------------------------------------------------------------------------
# The pipeline
# ---------------------------------------------------------------------------------------------
@dataclass
class PlanOutcome:
    """One answered plan: the encoded body and what the metrics need."""

    body: bytes
    media_type: str
    timing_ms: dict[str, float]
    status: str
    requested_samples: int
    samples: int
    budget_ms: float
    degraded: list[str]

    @property
    def over_budget(self) -> bool:
        return self.timing_ms["total"] > self.budget_ms


def warmup_request(num_samples: int = 400) -> dict[str, Any]:
    """The synthetic scene of the warm-up: three lanes, traffic, a parked car, a green light."""
    agents: list[SyntheticAgent] = [
        {"id": "lead", "x": 25.0, "y": LANE_WIDTH, "vx": 9.0},
        {"id": "left", "x": -12.0, "y": 0.0, "vx": 11.0},
        {"id": "right", "x": 40.0, "y": 2 * LANE_WIDTH, "vx": 8.0},
        {"id": "ped", "x": 45.0, "y": -4.0, "vx": 0.0, "vy": 1.2, "type": "pedestrian"},
    ]
    doc = straight_road(
        lanes=3,
        ego_lane=1,
        agents=agents,
        obstacles=[(70.0, -3.2, 4.5, 1.9)],
        lights=[(90.0, "green")],
        num_samples=num_samples,
    )
    doc["request_id"] = "warm-up"
    return doc


class PlanningRuntime:
    """Everything one worker needs to plan: settings, model, estimator, readiness."""

    def __init__(self, settings: Settings) -> None:
        self.settings = settings
        self.limits = settings.context_limits
        self.estimator = SampleRateEstimator()
        self.model: PlanningModel | None = None
        self.warmup_ms: list[float] = []
        self.warmup_error: str | None = None
        self._ready = threading.Event()
        self._closed = threading.Event()  # set by close(): a warm-up still running stops

    # -- life cycle -------------------------------------------------------------------------
    @property
    def ready(self) -> bool:
        return self._ready.is_set()

    @property
    def alive(self) -> bool:
        """False once the warm-up failed: the worker will never be ready (liveness fails, so
        that an orchestrator restarts it rather than wait forever)."""
        return self.warmup_error is None or self._closed.is_set()

    def load(self) -> None:
        """Load the model (raises :class:`ModelLoadError`: the worker must not start)."""
        self.model = load_model(self.settings)
        logger.info("model loaded: %s (%s)", self.model.ref, self.model.kind)
        k = _kernels.status()
        log = logger.info if k["backend"] != "numpy" else logger.warning
        log("planner kernels: %s (%s)", k["backend"], k["reason"])
        logger.info("malloc: %s", tune_malloc())  # the planner's arrays stay mapped

    def warm_up(self) -> None:
        """Run ``warmup_runs`` real plans (both encodings) and then mark the runtime ready.

        Stops early, without marking ready, once :meth:`close` was called (the server shut down
        during the warm-up, e.g. because its port could not be bound).
        """
        doc = warmup_request()
        try:
            for i in range(self.settings.warmup_runs):
                if self._closed.is_set():
                    break
                neg = codecs.JSON if i % 2 == 0 else codecs.MSGPACK
                raw = codecs.encode(doc, neg.encoding)
                learn = i > 0 or self.settings.warmup_runs == 1  # the first run is cold
                out = self.process(raw, neg, neg, time.perf_counter(), budget=False, learn=learn)
                self.warmup_ms.append(round(out.timing_ms["total"], 3))
        except Exception as exc:
            self.warmup_error = f"{type(exc).__name__}: {exc}"
            if not self._closed.is_set():
                logger.exception("warm-up failed; the worker stays not ready and /healthz fails")
                return
        if self._closed.is_set():
            logger.info("warm-up stopped: the worker is shutting down")
            return
        self._ready.set()
        logger.info("warm-up done (%s ms); ready", self.warmup_ms)

    def close(self) -> None:
        self._closed.set()
        self._ready.clear()
        if self.model is not None:
            self.model.close()

    # -- one request ------------------------------------------------------------------------
    def process(
        self,
        raw: bytes,
        request: codecs.Negotiated,
        response: codecs.Negotiated,
        t_start: float,
        *,
        budget: bool = True,
        learn: bool = True,
    ) -> PlanOutcome:
        """Decode, validate, build the context, infer, plan and encode one request.

        ``t_start`` (``time.perf_counter()``) is when the request arrived: the budget counts
        from there. Blocking: call it off the event loop.

        Raises:
            ServiceError: 400 (malformed body) or 422 (invalid request, the bad fields named, at
                most ``riskmap.errors.MAX_ISSUES``), its body encoded here (off the event loop).
        """
        model = self.model
        if model is None:
            raise ServiceError(503, "the model is not loaded", headers=self._retry_after())
        s = self.settings
        t0 = time.perf_counter()
        try:
            req = decode_request(raw, request.encoding)
            t1 = time.perf_counter()
            opts = req.options
            # deadline_ms tightens the real-time budget for this request; it never loosens it
            budget_ms = (
                s.budget_ms if opts.deadline_ms is None else min(s.budget_ms, opts.deadline_ms)
            )
            cycle = run_cycle(
                req,
                limits=self.limits,
                infer=lambda ctx: _inferred(model.infer(ctx)),
                sample_count=self._sample_budget(budget_ms, t_start) if budget else None,
                model=model.ref,
            )
        except MalformedBodyError as exc:
            raise ServiceError(400, str(exc)).encoded(response) from None
        except RequestError as exc:
            raise ServiceError.from_request_error(exc).encoded(response) from None
        t2, t3, t4 = cycle.marks
        out, result, status, requested = cycle.document, cycle.result, cycle.status, cycle.requested
        degraded = cycle.degraded
        ctx = cycle.ctx
        head = codecs.encode_open(out, response.encoding)
        t5 = time.perf_counter()
        timing = stage_ms(TIMING_STAGES, (t0, t1, t2, t3, t4, t5))
        timing["total"] = (t5 - t_start) * 1e3
        timing = {k: round(v, 3) for k, v in timing.items()}
        body = codecs.close_document(head, "timing_ms", timing)
        count = result.lattice.count
        if learn:
            self.estimator.update(
                timing["planning"], timing["encode"], count, ctx.num_agents, opts.return_
            )
        return PlanOutcome(
            body=body,
            media_type=response.media_type,
            timing_ms=timing,
            status=status,
            requested_samples=requested,
            samples=count,
            budget_ms=budget_ms,
            degraded=degraded,
        )

    def _sample_budget(self, budget_ms: float, t_start: float) -> SampleFn:
        """The samples a request can afford: what ``budget_ms`` leaves after the stages so far
        (counted from ``t_start``, the request's arrival), at the estimator's rate for its agent
        count and return level, never below ``min_samples`` nor above the request's count."""
        s = self.settings

        def sample_count(
            ctx: DrivingContext, req: PlanRequest, t_inference: float
        ) -> tuple[int, list[str]]:
            opts = req.options
            requested = opts.num_samples
            left_ms = budget_ms - (t_inference - t_start) * 1e3
            samples, per = self.estimator.affordable(
                requested, ctx.num_agents, opts.return_, left_ms, s.min_samples
            )
            if samples >= requested:
                return requested, []
            return samples, [
                f"deadline: planned with {samples} of the {requested} requested samples to "
                f"fit the {budget_ms:g} ms budget ({max(left_ms, 0.0):.1f} ms were left "
                f"before planning, an estimated {per:.3f} ms per sample with "
                f"{ctx.num_agents} agents; floor {s.min_samples})"
            ]

        return sample_count

    def _retry_after(self) -> dict[str, str]:
        return {"Retry-After": str(self.settings.retry_after_s)}

    # -- introspection ----------------------------------------------------------------------
    def describe(self) -> dict[str, Any]:
        """The ``/v1/model`` document: the model, its state and the planning limits."""
        s = self.settings
        info: dict[str, Any] = self.model.describe() if self.model is not None else {}
        rate = self.estimator.plan_ms_per_unit
        info.update(
            ready=self.ready,
            alive=self.alive,
            warmup={"runs": s.warmup_runs, "total_ms": self.warmup_ms, "error": self.warmup_error},
            planning_ms_per_sample_unit=None if math.isnan(rate) else round(rate, 5),
            planning_ms_per_sample_unit_by_agents={
                k: round(v, 5) for k, v in self.estimator.rates().items()
            },
            agent_factor=f"1 + {AGENT_WEIGHT:g} * ln(1 + agents)",
            budget_ms=s.budget_ms,
            min_samples=s.min_samples,
            threads=s.threads,
            kernels=_kernels.status(),
            limits={
                "max_agents": s.max_agents,
                "max_polylines": s.max_polylines,
                "max_points": s.max_points,
                "max_body_bytes": s.max_body_bytes,
                "body_timeout_s": s.body_timeout_s,
                "max_connections": s.max_connections,
            },
        )
        return info


__all__ = [
    "AGENT_CLASSES",
    "AGENT_WEIGHT",
    "Inference",
    "ModelLoadError",
    "PlanOutcome",
    "PlanningModel",
    "PlanningRuntime",
    "SampleRateEstimator",
    "agent_class",
    "agent_factor",
    "load_model",
    "warmup_request",
]
