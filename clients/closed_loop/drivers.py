"""Who moves the ego, behind one protocol (:class:`Driver`): the service's plan, SUMO's own
driver, the blind check driver; and how a trajectory row is executed (:func:`command`)."""

from __future__ import annotations

import math
import re
import sys
import time
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Protocol

import numpy as np

from clients.closed_loop.config import BLIND_SPEED, FALLBACK_DECEL, EpisodeConfig
from clients.closed_loop.route import yaw_to_compass
from riskmap.contract import DT
from riskmap.kinematic import tracking_move
from riskmap.types import NDArrayF64

if TYPE_CHECKING:
    from clients.results import PlanAnswer


@dataclass(frozen=True)
class Order:
    """One step to execute: trajectory row ``row`` ``[t, x, y, yaw, v, a]`` (box centre, map
    frame) planned from pose ``origin`` ``[x, y, yaw]`` (the ego as the planner was told it;
    None: the true pose). :func:`command` moves the ego by the row's displacement from
    ``origin``, applied at the ego's true pose, at the row's speed; where the planner was told an
    estimate (``EpisodeConfig.lagged``) and ``speed_step`` (m/s) is given, at the ego's true
    speed changed by it instead: the plan's speed change over one step, as a tracking
    controller executes it. The row's absolute speed would carry the estimate's error into the
    vehicle every step (0.2 m/s speed noise became a random speed command, jerk ~25 m/s^3,
    and braking under a lagging fit fell short of the plan: red lights and rear-end
    collisions in the closed-loop matrix)."""

    row: NDArrayF64
    origin: NDArrayF64 | None = None
    speed_step: float | None = None


class Driver(Protocol):
    """One driver of the ego. ``row`` is called once per 0.1 s step before SUMO steps."""

    name: str
    request: dict[str, Any] | None  # the request of the last row (None: none was built)
    plan: NDArrayF64 | None  # the trajectory (T, 6) that row came from (None: none)
    # the last row's plan, for a recording (all None where the row asked for no plan):
    answer: PlanAnswer | None  # the service's answer to ``request`` (None: none or it failed)
    failure: dict[str, Any] | None  # ``{"status", "detail"}`` where the plan failed
    latency_ms: float | None  # the client's round trip of ``answer``
    build_ms: float | None  # building ``request`` from SUMO's state

    def row(self, ep: Any, step: int) -> Order | None:
        """What to execute this step (see :class:`Order`), or None where SUMO drives the ego
        itself. ``ep`` is the running episode."""
        ...

    def finish(self, ep: Any) -> None:
        """Write the driver's own metrics into ``ep.result`` and release what it holds."""
        ...


class SumoDriver:
    """SUMO's own driver (the reference): the ego is left to SUMO."""

    name = "sumo"

    def __init__(self) -> None:
        self.request: dict[str, Any] | None = None
        self.plan: NDArrayF64 | None = None
        self.answer: PlanAnswer | None = None
        self.failure: dict[str, Any] | None = None
        self.latency_ms: float | None = None
        self.build_ms: float | None = None

    def row(self, ep: Any, step: int) -> Order | None:
        return None

    def finish(self, ep: Any) -> None:
        return None


class BlindDriver(SumoDriver):
    """A check of the checks: BLIND_SPEED m/s along the lane chain, whatever is in the way."""

    name = "blind"

    def row(self, ep: Any, step: int) -> Order | None:
        s = ep.s_near + BLIND_SPEED * DT
        a, b = ep.chain.points_at(np.array([s, s + 0.5]))
        yaw = math.atan2(b[1] - a[1], b[0] - a[0])
        return Order(np.array([DT, a[0], a[1], yaw, BLIND_SPEED, 0.0]))


class HaltDriver(SumoDriver):
    """A check of the standstill metric: brakes at FALLBACK_DECEL m/s^2 along its heading to a
    standstill wherever it is and stays there."""

    name = "halt"

    def row(self, ep: Any, step: int) -> Order | None:
        return Order(fallback_row(ep.ego_hist[-1]))


def fallback_row(state: NDArrayF64, decel: float = FALLBACK_DECEL) -> NDArrayF64:
    """A ``decel`` m/s^2 stop along the heading from box state ``state`` [x, y, yaw, vx, vy]:
    the trajectory row 0.1 s on."""
    x, y, yaw, vx, vy = (float(v) for v in state)
    v0 = float(np.hypot(vx, vy))
    v1 = max(v0 - decel * DT, 0.0)
    ds = 0.5 * (v0 + v1) * DT
    return np.array([DT, x + ds * np.cos(yaw), y + ds * np.sin(yaw), yaw, v1, -decel])


class ServiceDriver:
    """Plans from the service each step; a failed plan follows the previous plan one step
    further, or brakes at FALLBACK_DECEL without one. While the episode is recorded
    (``cfg.recording``) every request asks for :data:`clients.recording.RECORD_OPTIONS`."""

    name = "service"

    def __init__(self, cfg: EpisodeConfig, verbose: bool = False) -> None:
        from clients.client import PlanClient

        self.cfg, self.verbose = cfg, verbose
        self.client = PlanClient(
            cfg.url,
            encoding=cfg.encoding,  # type: ignore[arg-type]
            timeout=cfg.timeout_s,
            retries=cfg.retries,
            api_key=cfg.api_key,
            seed=cfg.seed,
        )
        self.timing: dict[str, list[float]] = {"build": [], "latency": [], "server": []}
        self.request: dict[str, Any] | None = None
        self.plan: NDArrayF64 | None = None
        self.plan_age = 0
        self.answer: PlanAnswer | None = None
        self.failure: dict[str, Any] | None = None
        self.latency_ms: float | None = None
        self.build_ms: float | None = None

    def row(self, ep: Any, step: int) -> Order | None:
        from clients.results import PlanClientError

        t0 = time.perf_counter()
        doc = ep.request(step)
        if self.cfg.recording:
            from clients.recording import with_record_options

            doc = with_record_options(doc)
        self.request = doc
        t1 = time.perf_counter()
        self.build_ms = (t1 - t0) * 1e3
        self.timing["build"].append(self.build_ms)
        self.answer = self.failure = self.latency_ms = None
        result = ep.result
        statuses = result.statuses
        try:
            res = self.client.plan(doc)
        except PlanClientError as exc:
            result.plan_errors += 1
            statuses["error"] = statuses.get("error", 0) + 1
            self.failure = failure_record(exc)
            if self.verbose:
                print(f"  seed {self.cfg.seed} step {step}: plan failed: {exc}", file=sys.stderr)
            return self._fallback(ep.ego_hist[-1])
        self.latency_ms = (time.perf_counter() - t1) * 1e3
        self.answer = res
        self.timing["latency"].append(self.latency_ms)
        total = res.timing_ms.get("total")
        if total is not None:
            self.timing["server"].append(float(total))
        statuses[res.status] = statuses.get(res.status, 0) + 1
        if not result.model:
            result.model = str(res.model.name)
        if res.status == "fallback":
            for w in res.warnings or ["(no warning)"]:
                key = re.sub(r"[0-9]+(\.[0-9]+)?", "#", str(w))[:160]
                result.fallback_reasons[key] = result.fallback_reasons.get(key, 0) + 1
        self.plan = np.asarray(res.trajectory, dtype=np.float64)
        self.plan_age = 0
        last = doc["ego"]["states"][-1]  # [t, x, y, yaw, vx, vy]: where the planner started
        return Order(self.plan[0], np.array(last[1:4], dtype=np.float64), self._speed_step(0))

    def _speed_step(self, k: int) -> float | None:
        """The plan's speed change from row ``k`` to ``k + 1`` (m/s; None past its end)."""
        assert self.plan is not None
        return float(self.plan[k + 1, 4] - self.plan[k, 4]) if k + 1 < len(self.plan) else None

    def _fallback(self, state: NDArrayF64) -> Order:
        if self.plan is not None and self.plan_age + 1 < self.plan.shape[0]:
            self.plan_age += 1
            k = self.plan_age
            return Order(self.plan[k], self.plan[k - 1, 1:4], self._speed_step(k))
        return Order(fallback_row(state))

    def finish(self, ep: Any) -> None:
        from clients.closed_loop.report import percentile

        r, timing = ep.result, self.timing
        r.latencies_ms = [round(v, 3) for v in timing["latency"]]
        r.latency_ms_p50 = percentile(timing["latency"], 50)
        r.latency_ms_p99 = percentile(timing["latency"], 99)
        r.server_ms_p50 = percentile(timing["server"], 50)
        r.request_build_ms_p50 = percentile(timing["build"], 50)
        self.client.close()


def failure_record(exc: Exception) -> dict[str, Any]:
    """``{"status", "detail"}`` of a failed plan, as the replay records it: the HTTP status, or
    ``timeout`` / ``invalid_response`` / ``connection``."""
    from clients.results import PlanError, PlanResponseError, PlanTimeoutError

    if isinstance(exc, PlanError):
        return {"status": exc.status, "detail": exc.detail}
    if isinstance(exc, PlanTimeoutError):
        return {"status": "timeout", "detail": str(exc)}
    if isinstance(exc, PlanResponseError):
        return {"status": "invalid_response", "detail": str(exc)}
    return {"status": "connection", "detail": str(exc)}


def make_driver(cfg: EpisodeConfig, verbose: bool = False) -> Driver:
    """The driver ``cfg.driver`` names."""
    if cfg.driver == "service":
        return ServiceDriver(cfg, verbose)
    return {"blind": BlindDriver, "halt": HaltDriver}.get(cfg.driver, SumoDriver)()


def command(ep: Any, order: Order) -> tuple[NDArrayF64, float]:
    """Move episode ``ep``'s ego for the next step as ``order`` says: the row's pose, taken
    relative to ``order.origin`` and applied at the ego's true pose (the same pose where the
    planner was told the truth; with an estimate, a controller executing the plan's motion, not
    its absolute coordinates in the estimate's frame), and the row's speed. SUMO gets the front
    bumper ``centre + length/2 (cos yaw, sin yaw)`` and compass angle through
    ``moveToXY(keepRoute=3)`` (keepRoute=2 where SUMO refuses, counted in ``move_errors``) and
    ``setSpeed``. Returns the new box state [x, y, yaw, vx, vy] and speed (m/s)."""
    ls, ego = ep.ls, ep.ego
    if order.speed_step is not None and order.origin is not None and ep.cfg.lagged:
        x, y, yaw, v = tracking_step(order, ep.ego_hist[-1, :5])
    else:
        x, y, yaw = relative_pose(order.row[1:4], order.origin, ep.ego_hist[-1, :3])
        v = float(order.row[4])
    half = 0.5 * float(ep.ego_size[0])
    fx, fy = x + half * math.cos(yaw), y + half * math.sin(yaw)
    angle = yaw_to_compass(yaw)
    try:
        ls.vehicle.moveToXY(ego, "", -1, fx, fy, angle=angle, keepRoute=3)
    except ls.TraCIException:
        ep.result.move_errors += 1
        ls.vehicle.moveToXY(ego, "", -1, fx, fy, angle=angle, keepRoute=2)
    speed = max(v, 0.0)
    ls.vehicle.setSpeed(ego, speed)
    return np.array([x, y, yaw, v * math.cos(yaw), v * math.sin(yaw)]), speed


def tracking_step(order: Order, state: NDArrayF64) -> tuple[float, float, float, float]:
    """The next pose and speed ``(x, y, yaw, v)`` (m, rad, m/s) of an ego at true ``state``
    ``[x, y, yaw, vx, vy]`` executing ``order`` as a tracking controller
    (:func:`riskmap.kinematic.tracking_move`, the kinematic loop's executor too): its speed
    changed by ``order.speed_step``, turning at the plan's curvature from ``order.origin`` to
    the row for the distance it travels, braking when the plan is stopped at its first row. A
    car turns only as it moves: the plan's yaw change applied as such turned a creeping ego by
    whatever a plan's first row said (a fallback's 0.28 rad at 4 cm of travel; closed loop
    ``random`` seed 8)."""
    assert order.origin is not None and order.speed_step is not None
    tx, ty, tyaw, tvx, tvy = (float(c) for c in state[:5])
    return tracking_move(
        tx, ty, tyaw, math.hypot(tvx, tvy),
        speed_step=order.speed_step,
        plan_turn=math.remainder(float(order.row[3]) - float(order.origin[2]), math.tau),
        plan_dist=math.hypot(
            float(order.row[1]) - order.origin[0], float(order.row[2]) - order.origin[1]
        ),
        row_speed=float(order.row[4]),
    )  # fmt: skip


def relative_pose(
    pose: NDArrayF64, origin: NDArrayF64 | None, actual: NDArrayF64
) -> tuple[float, float, float]:
    """Pose ``pose`` [x, y, yaw] (m, rad) given relative to ``origin`` [x, y, yaw], moved to
    ``actual`` [x, y, yaw]: the same displacement in the same body frame, the same turn.
    ``origin`` None (or equal to ``actual``) returns ``pose`` itself."""
    x, y, yaw = (float(v) for v in pose)
    if origin is None:
        return x, y, yaw
    ox, oy, oyaw = (float(v) for v in origin)
    ax_, ay, ayaw = (float(v) for v in actual)
    dyaw = ayaw - oyaw
    c, s = math.cos(dyaw), math.sin(dyaw)
    dx, dy = x - ox, y - oy
    return ax_ + c * dx - s * dy, ay + s * dx + c * dy, yaw + dyaw
