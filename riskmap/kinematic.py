"""A kinematic closed loop: the ego executes each plan's first step, 10 times a second.

For tests and benchmarks of the planner in closed loop without a simulator: every cycle a
plan-v1 request is built from the ego's recorded history and the world at that time, the
planner answers, and the ego's true state becomes the answer's row at t = 0.1 s (position, yaw,
speed, acceleration), exactly as the SUMO closed loop moves its ego. What the planner is *told*
can differ from the truth (:class:`Estimation`): speeds differenced from positions (the mean
speed of the last step, half a step late), Gaussian noise on positions and speeds. The world
(:class:`World`) is plan-v1 map content (map frame) plus scripted agents and light schedules.

Frames and units: one metric map frame, metres, seconds, radians (CCW from +x), m/s.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, cast

import numpy as np

from riskmap.contract import DT, MAX_HISTORY_ROWS
from riskmap.types import NDArrayF64

MAX_CURVATURE = 0.25  # 1/m: the tightest turn a tracking-executed ego makes (4 m radius)
# a plan whose first row stands still is executed as a stop at up to this deceleration: its
# speed change over the next step (0 -> 0) said "keep the speed", and an ego creeping at
# 0.5 m/s onto a red line kept creeping through fallback after fallback (turns seed 3, lag)
STOPPED_MPS = 0.05
STOP_BRAKE_MPS2 = 8.0


def tracking_move(
    x: float,
    y: float,
    yaw: float,
    v: float,
    speed_step: float,
    plan_turn: float,
    plan_dist: float,
    row_speed: float,
) -> tuple[float, float, float, float]:
    """One step (``DT``) of an ego executing a plan as a tracking controller, from its true pose
    ``(x, y, yaw)`` (m, rad) and speed ``v`` (m/s): the speed changed by the plan's
    ``speed_step`` (m/s, at least 0; a plan stopped at its first row, ``row_speed`` at most
    ``STOPPED_MPS``, brakes at up to ``STOP_BRAKE_MPS2``), moved at the mean of the two speeds
    along the plan's path, turning at the plan's curvature ``plan_turn / plan_dist`` (rad over
    m; at most ``MAX_CURVATURE``, 0 when the plan does not move) for the distance it travels: a
    car turns only as it moves. Returns the new ``(x, y, yaw, v)``."""
    v_new = max(v + speed_step, 0.0)
    if row_speed <= STOPPED_MPS:
        v_new = max(v - STOP_BRAKE_MPS2 * DT, 0.0)
    step = 0.5 * (v + v_new) * DT
    curvature = plan_turn / plan_dist if plan_dist > 1e-6 else 0.0
    dyaw = max(-MAX_CURVATURE, min(MAX_CURVATURE, curvature)) * step
    mid = yaw + 0.5 * dyaw
    return x + step * math.cos(mid), y + step * math.sin(mid), yaw + dyaw, v_new


# scripted agent: scene time t (s) -> (x, y, yaw, vx, vy) in the map frame
AgentScript = Callable[[float], tuple[float, float, float, float, float]]
# light schedule: scene time t (s) -> plan-v1 light state
LightSchedule = Callable[[float], str]


def light_schedule(changes: list[tuple[float, str]]) -> LightSchedule:
    """A schedule from (time, state) changes sorted by time; before the first: its state."""

    def state(t: float) -> str:
        current = changes[0][1]
        for when, s in changes:
            if t + 1e-9 >= when:
                current = s
        return current

    return state


@dataclass
class ScriptedAgent:
    """An agent that follows ``script`` (no reaction to the ego)."""

    id: str
    script: AgentScript
    type: str = "vehicle"
    length: float = 4.5
    width: float = 1.9


@dataclass
class World:
    """What the ego plans against, in the map frame.

    Attributes:
        route: plan-v1 ``map.route`` items (dicts with ``id``, ``centerline`` [[x, y], ...] and
            optionally ``speed_limit``).
        lanes, crosswalks, static_obstacles: plan-v1 items of those lists.
        lights: (id, stop line [[x, y], [x, y]], schedule) per traffic light.
        agents: scripted agents.
    """

    route: list[dict[str, Any]]
    lanes: list[dict[str, Any]] = field(default_factory=list)
    crosswalks: list[dict[str, Any]] = field(default_factory=list)
    static_obstacles: list[dict[str, Any]] = field(default_factory=list)
    lights: list[tuple[str, list[list[float]], LightSchedule]] = field(default_factory=list)
    agents: list[ScriptedAgent] = field(default_factory=list)

    def map_at(self, t: float) -> dict[str, Any]:
        """The plan-v1 ``map`` at scene time ``t`` (s)."""
        return {
            "route": self.route,
            "lanes": self.lanes,
            "crosswalks": self.crosswalks,
            "static_obstacles": self.static_obstacles,
            "traffic_lights": [
                {"id": i, "stop_line": line, "state": sched(t)} for i, line, sched in self.lights
            ],
        }

    def agents_at(self, t: float, rows: int = MAX_HISTORY_ROWS) -> list[dict[str, Any]]:
        """plan-v1 ``agents`` at scene time ``t``: ``rows`` history rows each (t <= 0)."""
        rel = np.round(np.arange(-(rows - 1), 1) * DT, 10)
        out = []
        for a in self.agents:
            states = [[float(r), *map(float, a.script(t + float(r)))] for r in rel]
            out.append(
                {
                    "id": a.id,
                    "type": a.type,
                    "length": a.length,
                    "width": a.width,
                    "states": states,
                }
            )
        return out


@dataclass(frozen=True)
class Estimation:
    """What the planner is told about the ego, against the truth.

    Attributes:
        speed_from_positions: the reported velocity of each row is the displacement since the
            previous row over DT (a position-only estimator: the mean velocity of the last
            step, half a step late), from the true positions.
        position_noise: std of Gaussian noise on each reported x and y, m.
        speed_noise: std of Gaussian noise on the reported speed (along the reported
            velocity), m/s.
        seed: noise seed.
    """

    speed_from_positions: bool = False
    position_noise: float = 0.0
    speed_noise: float = 0.0
    seed: int = 0


@dataclass
class LoopTrace:
    """The ego's true states and what each cycle answered.

    Attributes:
        t: (K,) scene times, s. xy: (K, 2) m. yaw: (K,) rad. v: (K,) m/s. a: (K,) m/s^2
            (true states, row k at t[k]; row 0 the initial state).
        status: K - 1 answers' ``status``; first_accel: (K - 1,) the answers' row-1
            acceleration, m/s^2; responses: the answers (when kept).
    """

    t: NDArrayF64
    xy: NDArrayF64
    yaw: NDArrayF64
    v: NDArrayF64
    a: NDArrayF64
    status: list[str]
    first_accel: NDArrayF64
    responses: list[dict[str, Any]] = field(default_factory=list)


def initial_history(
    x: float, y: float, yaw: float, speed: float, accel: float = 0.0, rows: int = MAX_HISTORY_ROWS
) -> NDArrayF64:
    """A straight history ending at (x, y) with ``speed`` and constant ``accel`` (never backwards).

    Returns:
        (rows, 6) [t, x, y, yaw, v, a], t = -(rows - 1) * DT ... 0, map frame.
    """
    t = np.round(np.arange(-(rows - 1), 1) * DT, 10)
    v = np.maximum(speed + accel * t, 0.0)
    # distance from each row to the last, integrating the clipped speed
    dist = np.concatenate(([0.0], np.cumsum(0.5 * (v[1:] + v[:-1]) * DT)))
    back = dist[-1] - dist
    xs, ys = x - back * np.cos(yaw), y - back * np.sin(yaw)
    a = np.where(v > 0.0, accel, 0.0)
    return np.column_stack((t, xs, ys, np.full(rows, yaw), v, a))


def reported_states(
    truth: NDArrayF64, est: Estimation, rng: np.random.Generator
) -> list[list[float]]:
    """plan-v1 ego rows (relative times) from the true history, as the estimator reports them.

    Args:
        truth: (K, 6) [t, x, y, yaw, v, a] true rows, scene time, map frame; the last is now.

    Returns:
        min(K, 16) rows [t, x, y, yaw, vx, vy] with t relative to now (the last row t = 0).
    """
    rows = truth[-MAX_HISTORY_ROWS:]
    t_rel = np.round(rows[:, 0] - rows[-1, 0], 10)
    xy = rows[:, 1:3].copy()
    yaw = rows[:, 3]
    vel = rows[:, 4:5] * np.column_stack((np.cos(yaw), np.sin(yaw)))
    if est.speed_from_positions:
        full = truth[-MAX_HISTORY_ROWS - 1 :]
        disp = np.diff(full[:, 1:3], axis=0) / DT
        if len(disp) < len(rows):  # the first row has no predecessor: keep its velocity
            disp = np.vstack((vel[:1], disp))
        vel = disp[-len(rows) :]
    if est.speed_noise > 0.0:
        speed = np.hypot(vel[:, 0], vel[:, 1])
        heading = np.where(speed > 1e-6, np.arctan2(vel[:, 1], vel[:, 0]), yaw)
        noisy = np.maximum(speed + rng.normal(0.0, est.speed_noise, len(speed)), 0.0)
        vel = noisy[:, None] * np.column_stack((np.cos(heading), np.sin(heading)))
    if est.position_noise > 0.0:
        xy = xy + rng.normal(0.0, est.position_noise, xy.shape)
    out = np.column_stack((t_rel, xy, yaw, vel))
    return cast(list[list[float]], out.tolist())


PlanFn = Callable[[dict[str, Any]], dict[str, Any]]


def run_loop(
    world: World,
    plan_fn: PlanFn,
    history: NDArrayF64,
    *,
    steps: int,
    ego_size: tuple[float, float] = (4.8, 2.0),
    estimation: Estimation | None = None,
    options: dict[str, Any] | None = None,
    t0: float = 0.0,
    keep_responses: bool = False,
    stop: Callable[[NDArrayF64], bool] | None = None,
    execution: str = "plan",
) -> LoopTrace:
    """Drive ``steps`` cycles of 0.1 s.

    Args:
        world: the map, lights and agents (map frame).
        plan_fn: plan-v1 request document -> response document (map frame answers).
        history: (K, 6) [t_rel, x, y, yaw, v, a] true ego rows before the first cycle (t_rel
            <= 0, the last 0), e.g. :func:`initial_history`.
        ego_size: (length, width) m.
        options: plan-v1 ``options`` (``return`` defaults to ``"trajectory"``).
        t0: scene time of the first cycle, s.
        stop: ``stop(state)`` on the new true row [t, x, y, yaw, v, a] ends the loop early.
        execution: ``"plan"``: the ego's new state is the answer's row at t = 0.1 s (what the
            SUMO closed loop does with ``moveToXY``); ``"tracking"``: the ego executes the
            plan's commands from its *true* state, as a tracking controller would: its speed
            changes by the plan's speed change over one step (rows 1 -> 2), its yaw at the
            plan's curvature over that step (at most ``MAX_CURVATURE``) for the distance
            moved, and it moves along the mean heading. The two agree when the planner is
            told the truth; they differ in how estimation errors act (the first moves the
            vehicle by them, the second only commands from them).
    """
    est = estimation or Estimation()
    rng = np.random.default_rng(est.seed)
    truth = np.asarray(history, dtype=np.float64).copy()
    truth[:, 0] = np.round(truth[:, 0] + t0, 10)
    opts = {"return": "trajectory", **(options or {})}
    statuses: list[str] = []
    first_accel: list[float] = []
    responses: list[dict[str, Any]] = []
    for _ in range(steps):
        now = float(truth[-1, 0])
        request = {
            "request_id": f"t={now:.1f}",
            "ego": {
                "length": ego_size[0],
                "width": ego_size[1],
                "states": reported_states(truth, est, rng),
            },
            "agents": world.agents_at(now),
            "map": world.map_at(now),
            "options": opts,
        }
        response = plan_fn(request)
        row = response["trajectory"][0]  # [t, x, y, yaw, v, a] at t = 0.1
        statuses.append(str(response["status"]))
        first_accel.append(float(row[5]))
        if keep_responses:
            responses.append(response)
        if execution == "tracking":
            nxt = response["trajectory"][1]
            _, x, y, yaw, v, _ = (float(c) for c in truth[-1])
            # the plan's speed change and curvature over one step (rows 1 -> 2)
            x_new, y_new, yaw_new, v_new = tracking_move(
                x, y, yaw, v,
                speed_step=float(nxt[4] - row[4]),
                plan_turn=math.remainder(float(nxt[3] - row[3]), math.tau),
                plan_dist=math.hypot(nxt[1] - row[1], nxt[2] - row[2]),
                row_speed=float(row[4]),
            )  # fmt: skip
            new = np.array([[round(now + DT, 10), x_new, y_new, yaw_new, v_new, row[5]]])
        else:
            new = np.array([[round(now + DT, 10), row[1], row[2], row[3], row[4], row[5]]])
        truth = np.vstack((truth, new))
        if stop is not None and stop(new[0]):
            break
    k0 = len(history) - 1
    return LoopTrace(
        t=truth[k0:, 0],
        xy=truth[k0:, 1:3],
        yaw=truth[k0:, 3],
        v=truth[k0:, 4],
        a=truth[k0:, 5],
        status=statuses,
        first_accel=np.array(first_accel),
        responses=responses,
    )


def straight_world(
    *,
    lanes: int = 1,
    length: float = 400.0,
    speed_limit: float = 13.9,
    lane_width: float = 3.5,
    lights: list[tuple[float, LightSchedule]] | None = None,
    agents: list[ScriptedAgent] | None = None,
    obstacles: list[tuple[float, float, float, float]] | None = None,
) -> World:
    """A straight road along +x from x = -100 to ``length``, lane i at y = i * lane_width.

    Args:
        lights: (x, schedule) stop lines across every lane at x.
        obstacles: (x, y, length, width) axis-aligned boxes.
    """
    xs = np.linspace(-100.0, length, 101)
    route = [
        {
            "id": f"lane{i}",
            "centerline": np.column_stack((xs, np.full_like(xs, i * lane_width))).tolist(),
            "speed_limit": speed_limit,
        }
        for i in range(lanes)
    ]
    half = lane_width / 2
    top = (lanes - 1) * lane_width + half
    lts = [
        (f"T{k}", [[float(x), -half], [float(x), top]], sched)
        for k, (x, sched) in enumerate(lights or [])
    ]
    obs = [
        {
            "id": f"S{k}",
            "polygon": [
                [x - ln / 2, y - wd / 2],
                [x + ln / 2, y - wd / 2],
                [x + ln / 2, y + wd / 2],
                [x - ln / 2, y + wd / 2],
            ],
        }
        for k, (x, y, ln, wd) in enumerate(obstacles or [])
    ]
    return World(route=route, lights=lts, agents=list(agents or []), static_obstacles=obs)
