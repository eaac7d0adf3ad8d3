"""Latency benchmark of the planner, ``riskmap.planner.plan``, before and after side by side.

Times one planning cycle (lattice + measurements + cost + hard constraints + selection) for
num_samples 100 / 400 / 900 x agents 0 / 8 / 32 / 64, every agent with a 6-mode SeqMVN
prediction, in up to three variants timed in the same run, call by call in turn (so that the
machine's load weighs on all alike):

- ``numpy``: ``plan`` with the numpy kernels (``RISKMAP_KERNELS=numpy``: the code before #19);
- ``compiled``: ``plan`` with the compiled kernels (every sample evaluated, as for ``summary``
  and ``full`` answers);
- ``lazy``: ``plan_trajectory``, the exact lazy selection (``return: "trajectory"``), compiled.

The numpy variant is slow: it runs every ``--baseline-every``-th round only. Every variant's
choice is checked against the first's (same selected sample, same trajectory). Request parsing
and context building (``DrivingContext.from_request``) are not part of the planner and are
timed separately, as one extra row (32 agents). Building the prediction is not timed (it stands
in for the network's inference).

Usage::

    python bench/planner.py [--runs 200] [--variants numpy compiled lazy] [--quick]
                            [--out bench/results/planner.json]

Scenes are urban and seeded (the same ``--seed`` gives the same scenes): a 3-lane one-way
approach along +x (lanes at y = 0, 3.5, 7 m; the ego in the middle lane at 10 m/s, the route is
the three lane centrelines) with two oncoming lanes to its left (y = 10.5, 14 m), a crossing
street at x = 66.5 ... 73.5 m behind a red light whose stop line is 60 m ahead, a crosswalk just
before the junction, sidewalks on both sides and a parking strip on the right. Per scene seed one
"world" is drawn: vehicles in every lane at plausible gaps (2 m + a 0.8 ... 1.6 s headway + up
to 5 m; vehicles slow down towards the red light and none stands inside the junction), a lead
vehicle 15 ... 25 m (bumper to bumper) ahead of the ego, parked cars as static obstacles and a
pool of pedestrians (sidewalk walkers, some waiting at the corner, some on the crosswalk). A scene
with N agents takes the lead vehicle plus a fixed mix of the others (ego lane 8 %, neighbour lanes
34 %, oncoming 22 %, crossing street 10 %, pedestrians 26 %; vehicles nearest the ego first), so
the scenes of one seed are (nearly) nested across N. No two boxes overlap at t = 0 (checked).

Threads: ``OMP_NUM_THREADS``, ``OPENBLAS_NUM_THREADS`` and ``MKL_NUM_THREADS`` are set to 1 in
``os.environ`` below, before numpy is imported (the BLAS / OpenMP pools read them when they
load), so every number is single-threaded; the output records whether threadpoolctl (if
installed) sees one thread per pool. The garbage collector stays enabled (as in the service);
it is run once before each configuration's timed loop. glibc's malloc thresholds are set as the
service sets them (:func:`riskmap.allocator.tune_malloc`; ``RISKMAP_MALLOC_TUNE=0`` keeps the
defaults, under which the agent-free rows, run first, page-fault their arrays in every plan).
"""

from __future__ import annotations

import os

# Pin the BLAS / OpenMP thread pools to one thread. This has to happen before numpy (or anything
# importing it) is imported, which is why the imports below follow it.
THREAD_VARS = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")
for _var in THREAD_VARS:
    os.environ[_var] = "1"

import argparse  # noqa: E402
import gc  # noqa: E402
import json  # noqa: E402
import math  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from collections.abc import Callable  # noqa: E402
from dataclasses import dataclass, field  # noqa: E402
from pathlib import Path  # noqa: E402
from typing import Any  # noqa: E402

import numpy as np  # noqa: E402

from riskmap import _kernels  # noqa: E402
from riskmap.allocator import tune_malloc  # noqa: E402
from riskmap.context import HISTORY_T, DrivingContext  # noqa: E402
from riskmap.contract import AGENT_TYPES, AgentType  # noqa: E402
from riskmap.machine import latency_summary as summarize  # noqa: E402
from riskmap.machine import machine_info  # noqa: E402
from riskmap.planner import PlanResult, plan, plan_trajectory  # noqa: E402
from riskmap.prediction import FUTURE_T, ConstantVelocityConfig, Prediction  # noqa: E402
from riskmap.synthetic import LANE_WIDTH, straight_road  # noqa: E402
from riskmap.types import NDArrayF64  # noqa: E402

# --- benchmark grid and targets ---------------------------------------------------------------
SAMPLES = (100, 400, 900)
AGENTS = (0, 8, 32, 64)
CONTEXT_AGENTS = 32  # agent count of the extra "context" row
DEFAULT_RUNS, QUICK_RUNS, WARMUP = 200, 20, 5
SCENES_PER_CONFIG = 5
DEFAULT_OUT = Path("bench/results/planner.json")
QUICK_OUT = Path("bench/results/planner-quick.json")
TARGETS = (  # (num_samples, agents, variant, statistic, limit ms): issue #19
    (400, 32, "compiled", "p50", 12.0),
    (400, 32, "lazy", "p50", 5.0),
    (900, 32, "compiled", "p50", 25.0),
    (900, 32, "lazy", "p50", 10.0),
)
# variant -> (RISKMAP_KERNELS choice, planner function, selection)
VARIANTS: dict[str, tuple[str, Callable[..., PlanResult], str]] = {
    "numpy": ("numpy", plan, "full"),
    "compiled": ("auto", plan, "full"),
    "lazy": ("auto", plan_trajectory, "lazy"),
    "numpy-lazy": ("numpy", plan_trajectory, "lazy"),
}
DEFAULT_VARIANTS = ("numpy", "compiled", "lazy")
BASELINE_EVERY = 5  # the numpy variant runs every 5th round

# --- scene geometry (road frame: +x along the ego's lane, +y to its left), metres, m/s ----------
EGO_LANE, EGO_SPEED, SPEED_LIMIT = 1, 10.0, 13.9
EGO_HALF = (2.4, 1.0)  # straight_road's ego box is 4.8 x 2.0
ROAD_LENGTH = 250.0  # the route centrelines run from x = -50 to this
STOP_X = 60.0  # the red light's stop line
CROSSWALK_X = (61.0, 65.0)
CROSS_X = (66.5, 73.5)  # the crossing street
JUNCTION_END = CROSS_X[1] + 4.0  # same-direction traffic stands nowhere in (STOP_X - 1, this)
ONCOMING_Y = (3 * LANE_WIDTH, 4 * LANE_WIDTH)
ROAD_Y = (-LANE_WIDTH / 2, ONCOMING_Y[1] + LANE_WIDTH / 2)
PARKING_Y = -3.1
SIDEWALK_Y = (-5.6, ROAD_Y[1] + 1.8)
APPROACH_DECEL = 2.0  # m/s^2, how vehicles slow down towards a red light

# --- the 6-mode prediction --------------------------------------------------------------------
MODE_PROBS = np.array([0.4, 0.2, 0.15, 0.1, 0.1, 0.05])
MODE_NAMES = ("keep", "slower", "faster", "left", "right", "brake")
MODE_LATERAL = np.array([0.0, 0.0, 0.0, 1.0, -1.0, 0.0])  # x one lane (vehicles) / 1 m (walkers)
MODE_SIGMA_SCALE = np.array([1.0, 1.2, 1.2, 1.3, 1.3, 1.5])
BRAKE_DECEL = 3.0  # m/s^2
PULL_AWAY = 0.8  # m/s^2, the "faster" mode's acceleration (lets standing agents start)

MIX = (  # the share of agents (beyond the lead vehicle) per category
    ("ego_lane", 0.08),
    ("neighbour", 0.34),
    ("oncoming", 0.22),
    ("crossing", 0.10),
    ("pedestrian", 0.26),
)
PEDESTRIAN_POOL = 96

Agent = dict[str, Any]  # the agent dicts of riskmap.synthetic.straight_road


# ==============================================================================================
# Scenes
# ==============================================================================================
@dataclass(frozen=True)
class Box:
    """An axis-aligned box in the road frame (centre, half extents)."""

    x: float
    y: float
    hx: float
    hy: float

    def overlaps(self, other: Box, margin: float = 0.0) -> bool:
        """Whether the two boxes come closer than ``margin`` along both axes."""
        return (
            abs(self.x - other.x) < self.hx + other.hx + margin
            and abs(self.y - other.y) < self.hy + other.hy + margin
        )


def agent_box(a: Agent) -> Box:
    """The axis-aligned bounding box of an agent's footprint at t = 0."""
    c, s = abs(math.cos(a["yaw"])), abs(math.sin(a["yaw"]))
    hl, hw = a["length"] / 2, a["width"] / 2
    return Box(a["x"], a["y"], c * hl + s * hw, s * hl + c * hw)


EGO_BOX = Box(0.0, EGO_LANE * LANE_WIDTH, *EGO_HALF)


@dataclass(frozen=True)
class Lane:
    """A lane as a travel coordinate s (increasing in the direction of travel).

    Attributes:
        along_x: the lane runs along the road's x axis (else along y).
        sign: +1 travelling towards +x / +y, -1 towards -x / -y (s = sign * coordinate).
        centre: the other coordinate of the centreline.
        s_range: where vehicles are placed.
        stop_s: a red stop line ahead (vehicles before it slow down to stand at it), or None.
        blocked: s intervals that no vehicle may overlap (the junction behind a red light).
    """

    along_x: bool
    sign: float
    centre: float
    s_range: tuple[float, float]
    stop_s: float | None = None
    blocked: tuple[tuple[float, float], ...] = ()

    @property
    def yaw(self) -> float:
        if self.along_x:
            return 0.0 if self.sign > 0 else math.pi
        return math.pi / 2 if self.sign > 0 else -math.pi / 2

    def agent(self, s: float, lateral: float, speed: float, length: float, width: float) -> Agent:
        """A vehicle centred at travel coordinate ``s``, ``lateral`` m off the centreline."""
        along, v = self.sign * s, self.sign * speed
        if self.along_x:
            x, y, vx, vy = along, self.centre + lateral, v, 0.0
        else:
            x, y, vx, vy = self.centre + lateral, along, 0.0, v
        return {
            "x": x,
            "y": y,
            "vx": vx,
            "vy": vy,
            "yaw": self.yaw,
            "length": length,
            "width": width,
            "type": "vehicle",
        }

    def approach_speed(self, v_free: float, front: float) -> float:
        """The speed of a vehicle whose front is at ``front``: free, or braking for the line."""
        if self.stop_s is None or front > self.stop_s:
            return v_free
        room = max(self.stop_s - 1.0 - front, 0.0)
        v = min(v_free, math.sqrt(2.0 * APPROACH_DECEL * room))
        return v if v > 0.3 else 0.0


def vehicle_size(rng: np.random.Generator) -> tuple[float, float]:
    """(length, width): mostly cars, some vans, a few buses."""
    r = rng.random()
    if r < 0.05:
        return float(rng.uniform(11.5, 12.5)), 2.55
    if r < 0.15:
        return float(rng.uniform(5.2, 6.2)), 2.05
    return float(rng.uniform(4.2, 4.9)), float(rng.uniform(1.75, 1.95))


def headway_gap(rng: np.random.Generator, speed: float) -> float:
    """Bumper-to-bumper gap a vehicle at ``speed`` keeps to the one ahead, m."""
    return 2.0 + speed * float(rng.uniform(0.8, 1.6)) + float(rng.uniform(0.0, 5.0))


def skip_blocked(rear: float, length: float, blocked: tuple[tuple[float, float], ...]) -> float:
    """The first rear position >= ``rear`` whose vehicle overlaps no blocked interval."""
    moved = True
    while moved:
        moved = False
        for lo, hi in blocked:
            if rear < hi and rear + length > lo:
                rear, moved = hi, True
    return rear


def lane_vehicles(rng: np.random.Generator, lane: Lane, v_free: float) -> list[Agent]:
    """Vehicles along a whole lane, back to front, each keeping a headway gap to the next."""
    out: list[Agent] = []
    rear = lane.s_range[0] + float(rng.uniform(0.0, 8.0))
    while True:
        length, width = vehicle_size(rng)
        rear = skip_blocked(rear, length, lane.blocked)
        front = rear + length
        if front > lane.s_range[1]:
            return out
        speed = lane.approach_speed(v_free * float(rng.uniform(0.92, 1.05)), front)
        lateral = float(np.clip(rng.normal(0.0, 0.15), -0.3, 0.3))
        out.append(lane.agent(rear + length / 2, lateral, speed, length, width))
        rear = front + headway_gap(rng, speed)


def same_direction_lane(index: int, extra_blocked: tuple[tuple[float, float], ...] = ()) -> Lane:
    """One of the three lanes of the ego's direction, towards the red light."""
    return Lane(
        along_x=True,
        sign=1.0,
        centre=index * LANE_WIDTH,
        s_range=(-60.0, ROAD_LENGTH),
        stop_s=STOP_X,
        blocked=((STOP_X - 1.0, JUNCTION_END), *extra_blocked),
    )


def oncoming_lane(y: float) -> Lane:
    """An oncoming lane (towards -x); its red stop line is on the far side of the junction."""
    return Lane(
        along_x=True,
        sign=-1.0,
        centre=y,
        s_range=(-ROAD_LENGTH, 60.0),
        stop_s=-JUNCTION_END,
        blocked=((-JUNCTION_END - 1.0, -(CROSSWALK_X[0] - 2.0)),),
    )


def crossing_lanes() -> tuple[Lane, Lane]:
    """The crossing street's two lanes (green: free flow through the junction)."""
    half = (CROSS_X[1] - CROSS_X[0]) / 4
    north = Lane(along_x=False, sign=1.0, centre=CROSS_X[1] - half, s_range=(-90.0, 110.0))
    south = Lane(along_x=False, sign=-1.0, centre=CROSS_X[0] + half, s_range=(-110.0, 90.0))
    return north, south


def lead_vehicle(rng: np.random.Generator) -> tuple[Agent, float]:
    """The vehicle ahead of the ego, 15 ... 25 m bumper to bumper, and the s it keeps free."""
    lane = same_direction_lane(EGO_LANE)
    length, width = float(rng.uniform(4.2, 4.9)), float(rng.uniform(1.75, 1.95))
    rear = EGO_HALF[0] + float(rng.uniform(15.0, 25.0))
    speed = lane.approach_speed(float(rng.uniform(8.5, 11.0)), rear + length)
    agent = lane.agent(rear + length / 2, 0.0, speed, length, width)
    return agent, rear + length + headway_gap(rng, speed)


def parked_cars(rng: np.random.Generator) -> list[tuple[float, float, float, float]]:
    """(x, y, length, width) boxes along the parking strip on the right, before the crosswalk."""
    out = []
    rear = -45.0 + float(rng.uniform(0.0, 10.0))
    while True:
        length = float(rng.uniform(4.2, 4.9))
        if rear + length > CROSSWALK_X[0] - 8.0:
            return out
        out.append((rear + length / 2, PARKING_Y + float(rng.uniform(-0.1, 0.1)), length, 1.9))
        rear += length + float(rng.uniform(4.0, 35.0))


def pedestrian(rng: np.random.Generator) -> Agent:
    """One pedestrian: on the crosswalk (green for it), waiting at the corner, or on a sidewalk."""
    size = float(rng.uniform(0.5, 0.7))
    r = rng.random()
    side_y = SIDEWALK_Y[int(rng.integers(0, 2))] + float(rng.uniform(-0.6, 0.6))
    if r < 0.15:  # crossing the main road on the crosswalk
        x = float(rng.uniform(CROSSWALK_X[0] + 0.5, CROSSWALK_X[1] - 0.5))
        y = float(rng.uniform(ROAD_Y[0] + 0.5, ROAD_Y[1] - 0.5))
        vy = float(rng.choice([-1.0, 1.0]) * rng.uniform(1.0, 1.6))
        return {"x": x, "y": y, "vx": 0.0, "vy": vy, "yaw": math.copysign(math.pi / 2, vy)}
    if r < 0.25:  # waiting at the corner, facing the road
        x = float(rng.uniform(STOP_X - 3.0, CROSSWALK_X[0] + 0.5))
        yaw = math.pi / 2 if side_y < 0 else -math.pi / 2
        return {"x": x, "y": side_y, "vx": 0.0, "vy": 0.0, "yaw": yaw}
    x = float(rng.uniform(-45.0, 160.0))
    if CROSS_X[0] - 1.0 < x < CROSS_X[1] + 1.0:  # the sidewalk stops at the crossing street
        x += CROSS_X[1] - CROSS_X[0] + 2.0
    speed = 0.0 if rng.random() < 0.2 else float(rng.uniform(0.8, 1.6))
    direction = float(rng.choice([-1.0, 1.0]))
    yaw = 0.0 if direction > 0 else math.pi
    return {"x": x, "y": side_y, "vx": direction * speed, "vy": 0.0, "yaw": yaw, "size": size}


def pedestrian_pool(rng: np.random.Generator, placed: list[Box], count: int) -> list[Agent]:
    """``count`` pedestrians, none within 0.3 m of a placed box or of each other."""
    out: list[Agent] = []
    boxes = list(placed)
    for _ in range(50 * count):
        if len(out) == count:
            break
        p = pedestrian(rng)
        size = p.pop("size", float(rng.uniform(0.5, 0.7)))
        p.update(length=size, width=size, type="pedestrian")
        box = agent_box(p)
        if any(box.overlaps(b, 0.3) for b in boxes):
            continue
        out.append(p)
        boxes.append(box)
    return out


@dataclass
class World:
    """Everything one scene seed places; a scene with N agents takes a subset of it.

    Attributes:
        origin, heading: where the road frame lies in the map frame.
        lead: the vehicle ahead of the ego.
        pools: agents per category of ``MIX``: vehicles nearest the ego first, pedestrians in the
            order drawn.
        parked: (x, y, length, width) parked cars (static obstacles).
    """

    origin: tuple[float, float]
    heading: float
    lead: Agent
    pools: dict[str, list[Agent]]
    parked: list[tuple[float, float, float, float]] = field(default_factory=list)


def nearest_first(agents: list[Agent]) -> list[Agent]:
    """Agents sorted by the distance of their centres to the ego's."""
    return sorted(agents, key=lambda a: math.hypot(a["x"] - EGO_BOX.x, a["y"] - EGO_BOX.y))


def build_world(seed: int, scene: int) -> World:
    """The seeded world of one scene (independent of the agent count)."""
    rng = np.random.default_rng([seed, scene])
    origin = (float(rng.uniform(3.0e5, 7.0e5)), float(rng.uniform(4.0e6, 6.0e6)))  # UTM-sized
    heading = float(rng.uniform(-math.pi, math.pi))
    lead, lead_keep = lead_vehicle(rng)
    ego_rear = -EGO_HALF[0]
    ego_lane = same_direction_lane(EGO_LANE, ((ego_rear - 10.0, lead_keep),))

    def v_free() -> float:
        return float(rng.uniform(9.0, 12.5))

    north, south = crossing_lanes()
    vehicles = {
        "ego_lane": lane_vehicles(rng, ego_lane, v_free()),
        "neighbour": [
            *lane_vehicles(rng, same_direction_lane(EGO_LANE - 1), v_free()),
            *lane_vehicles(rng, same_direction_lane(EGO_LANE + 1), v_free()),
        ],
        "oncoming": [a for y in ONCOMING_Y for a in lane_vehicles(rng, oncoming_lane(y), v_free())],
        "crossing": [
            *lane_vehicles(rng, north, v_free()),
            *lane_vehicles(rng, south, v_free()),
        ],
    }
    pools = {k: nearest_first(v) for k, v in vehicles.items()}
    parked = parked_cars(rng)
    placed = [EGO_BOX, agent_box(lead)]
    placed += [agent_box(a) for v in pools.values() for a in v]
    placed += [Box(x, y, ln / 2, wd / 2) for x, y, ln, wd in parked]
    pools["pedestrian"] = pedestrian_pool(rng, placed, PEDESTRIAN_POOL)
    return World(origin=origin, heading=heading, lead=lead, pools=pools, parked=parked)


def allocate(n: int) -> dict[str, int]:
    """Agents per category for N agents: the lead vehicle, then ``MIX`` by largest remainder."""
    if n <= 0:
        return {"lead": 0, **{k: 0 for k, _ in MIX}}
    raw = {k: w * (n - 1) for k, w in MIX}
    out = {k: int(v) for k, v in raw.items()}
    left = (n - 1) - sum(out.values())
    for k in sorted(raw, key=lambda k: raw[k] - out[k], reverse=True)[:left]:
        out[k] += 1
    return {"lead": 1, **out}


def select_agents(world: World, n: int) -> tuple[list[Agent], dict[str, int]]:
    """N agents of the world (short pools spill over to the pedestrians) and the counts taken."""
    want = allocate(n)
    agents: list[Agent] = [dict(world.lead, id="lead")] if want["lead"] else []
    taken = {"lead": want["lead"]}
    spill = 0
    for k, _ in MIX:
        need = want[k] + (spill if k == "pedestrian" else 0)
        got = world.pools[k][:need]
        spill += need - len(got) if k != "pedestrian" else 0
        agents += [dict(a, id=f"{k}{i}") for i, a in enumerate(got)]
        taken[k] = len(got)
    if len(agents) != n:
        raise RuntimeError(f"the world holds only {len(agents)} of {n} agents")
    return agents, taken


def check_no_overlap(agents: list[Agent], parked: list[tuple[float, float, float, float]]) -> None:
    """Raise if any two boxes (ego, agents, parked cars) overlap at t = 0."""
    boxes = [("ego", EGO_BOX)] + [(a["id"], agent_box(a)) for a in agents]
    boxes += [(f"parked{i}", Box(x, y, ln / 2, wd / 2)) for i, (x, y, ln, wd) in enumerate(parked)]
    for i, (name_i, b_i) in enumerate(boxes):
        for name_j, b_j in boxes[i + 1 :]:
            if b_i.overlaps(b_j):
                raise RuntimeError(f"scene generator bug: {name_i} overlaps {name_j} at t = 0")


def map_points(pts: NDArrayF64, world: World) -> list[list[float]]:
    """Road-frame points (..., 2) in the world's map frame, as lists."""
    c, s = math.cos(world.heading), math.sin(world.heading)
    x = world.origin[0] + c * pts[..., 0] - s * pts[..., 1]
    y = world.origin[1] + s * pts[..., 0] + c * pts[..., 1]
    return np.stack((x, y), axis=-1).tolist()


def rectangle(x0: float, x1: float, y0: float, y1: float) -> NDArrayF64:
    """A counter-clockwise axis-aligned rectangle (4, 2)."""
    return np.array([[x0, y0], [x1, y0], [x1, y1], [x0, y1]])


def extra_map(world: World) -> tuple[list[dict[str, Any]], list[dict[str, Any]]]:
    """The map beyond straight_road's: oncoming and crossing lanes, and the crosswalk."""
    xs = np.linspace(ROAD_LENGTH, -50.0, 51)
    ys = np.linspace(-90.0, 110.0, 41)
    north, south = crossing_lanes()
    lines = [
        ("oncoming0", np.stack((xs, np.full_like(xs, ONCOMING_Y[0])), -1)),
        ("oncoming1", np.stack((xs, np.full_like(xs, ONCOMING_Y[1])), -1)),
        ("cross_north", np.stack((np.full_like(ys, north.centre), ys), -1)),
        ("cross_south", np.stack((np.full_like(ys, south.centre), ys[::-1]), -1)),
    ]
    lanes = [{"id": k, "centerline": map_points(p, world)} for k, p in lines]
    walk = rectangle(CROSSWALK_X[0], CROSSWALK_X[1], ROAD_Y[0], ROAD_Y[1])
    crosswalks = [{"id": "CW0", "polygon": map_points(walk, world)}]
    return lanes, crosswalks


def scene_request(world: World, agents: list[Agent]) -> dict[str, Any]:
    """The plan-v1 request of a world with the given agents."""
    doc = straight_road(
        lanes=3,
        ego_lane=EGO_LANE,
        ego_speed=EGO_SPEED,
        speed_limit=SPEED_LIMIT,
        length=ROAD_LENGTH,
        agents=agents,
        obstacles=world.parked,
        lights=[(STOP_X, "red")],
        origin=world.origin,
        heading=world.heading,
    )
    lanes, crosswalks = extra_map(world)
    doc["map"]["lanes"] += lanes
    doc["map"]["crosswalks"] += crosswalks
    doc["request_id"] = f"bench-{len(agents)}"
    return doc


# ==============================================================================================
# The 6-mode prediction
# ==============================================================================================
def smoothstep(r: NDArrayF64) -> NDArrayF64:
    """3 r^2 - 2 r^3 on [0, 1] (clipped)."""
    r = np.clip(r, 0.0, 1.0)
    return r * r * (3.0 - 2.0 * r)


def mode_progress(speed: NDArrayF64, h: NDArrayF64) -> NDArrayF64:
    """(N, 6, 30) distance along the heading per mode (keep, slower, faster, left, right, brake).

    Args:
        speed: (N,) current speeds; h: (N, 30) horizon since the last observation, s.
    """
    v = speed[:, None]
    hb = np.minimum(h, v / BRAKE_DECEL)
    return np.stack(
        (
            v * h,
            0.75 * v * h,
            1.15 * v * h + 0.5 * PULL_AWAY * h**2,
            v * h,
            v * h,
            v * hb - 0.5 * BRAKE_DECEL * hb**2,
        ),
        axis=1,
    )


def mode_covariance(
    mu: NDArrayF64, yaw: NDArrayF64, h: NDArrayF64
) -> tuple[NDArrayF64, NDArrayF64]:
    """sigma (N, 6, 30, 2) and rho (N, 6, 30) aligned with each mode's direction of motion.

    Standard deviations along / across the motion grow with the horizon as in the constant
    velocity predictor, scaled per mode; modes that turn (lane changes) get rho != 0.
    """
    cfg = ConstantVelocityConfig()
    scale = MODE_SIGMA_SCALE[None, :, None]
    s_lon = scale * (cfg.sigma_lon0 + cfg.sigma_lon_rate * h[:, None])
    s_lat = scale * (cfg.sigma_lat0 + cfg.sigma_lat_rate * h[:, None])
    steps = np.gradient(mu, axis=2)
    moving = np.hypot(steps[..., 0], steps[..., 1]) > 0.05
    ang = np.where(moving, np.arctan2(steps[..., 1], steps[..., 0]), yaw[:, None, None])
    c, s = np.cos(ang), np.sin(ang)
    var_x = (c * s_lon) ** 2 + (s * s_lat) ** 2
    var_y = (s * s_lon) ** 2 + (c * s_lat) ** 2
    cov = c * s * (s_lon**2 - s_lat**2)
    sx, sy = np.sqrt(var_x), np.sqrt(var_y)
    rho = np.clip(cov / (sx * sy), -0.95, 0.95)
    return np.stack((sx, sy), axis=-1), rho


def six_mode_prediction(ctx: DrivingContext) -> Prediction:
    """Constant velocity fanned out into 6 modes (ego frame, ``MODE_PROBS``).

    Modes: keep the velocity, 25 % slower, 15 % faster plus a gentle acceleration (standing
    agents pull away), a lane change left / right (one lane for vehicles, 1 m for pedestrians,
    scaled down for slow agents), and braking to a stop at 3 m/s^2. Agents without a valid
    history step are placed far away, as in ``constant_velocity``.
    """
    n, m, t = ctx.num_agents, len(MODE_PROBS), len(FUTURE_T)
    if n == 0:
        return Prediction(
            mu=np.zeros((0, m, t, 2)),
            sigma=np.ones((0, m, t, 2)),
            rho=np.zeros((0, m, t)),
            probs=np.zeros((0, m)),
        )
    mask = ctx.agent_mask
    has = mask.any(axis=1)
    last = np.where(has, mask.shape[1] - 1 - np.argmax(mask[:, ::-1], axis=1), 0)
    st = ctx.agent_states[np.arange(n), last]  # (N, 5) [x, y, yaw, vx, vy]
    h = FUTURE_T[None, :] - HISTORY_T[last][:, None]  # (N, 30)
    speed = np.hypot(st[:, 3], st[:, 4])
    yaw = np.where(speed > 0.5, np.arctan2(st[:, 4], st[:, 3]), st[:, 2])
    along = np.stack((np.cos(yaw), np.sin(yaw)), axis=-1)[:, None, None]  # (N, 1, 1, 2)
    across = np.stack((-np.sin(yaw), np.cos(yaw)), axis=-1)[:, None, None]
    walker = ctx.agent_types == AGENT_TYPES.index(AgentType.pedestrian)
    amp = np.where(walker, 1.0, LANE_WIDTH) * np.minimum(speed / 3.0, 1.0)  # (N,)
    lateral = MODE_LATERAL[None, :, None] * amp[:, None, None] * smoothstep(h / 3.0)[:, None]
    progress = mode_progress(speed, h)
    mu = st[:, None, None, 0:2] + progress[..., None] * along + lateral[..., None] * across
    mu = np.where(has[:, None, None, None], mu, 1e6)
    sigma, rho = mode_covariance(mu, yaw, h)
    probs = np.broadcast_to(MODE_PROBS, (n, m)).copy()
    return Prediction(mu=mu, sigma=sigma, rho=rho, probs=probs)


# ==============================================================================================
# Timing
# ==============================================================================================
@dataclass
class Scene:
    """One benchmark scene: its request, context and prediction."""

    seed: int
    scene: int
    doc: dict[str, Any]
    ctx: DrivingContext
    pred: Prediction
    composition: dict[str, int]
    parked: int


def build_scenes(seed: int, n_agents: int, count: int) -> list[Scene]:
    """``count`` seeded scenes with ``n_agents`` agents (the same seed, the same scenes)."""
    out = []
    for k in range(count):
        world = build_world(seed, k)
        agents, taken = select_agents(world, n_agents)
        check_no_overlap(agents, world.parked)
        doc = scene_request(world, agents)
        ctx = DrivingContext.from_request(doc)
        if ctx.warnings:
            raise RuntimeError(f"scene {k}: the context clipped inputs: {ctx.warnings}")
        pred = six_mode_prediction(ctx)
        out.append(Scene(seed, k, doc, ctx, pred, taken, len(world.parked)))
    return out


def time_calls(fn: Callable[[int], Any], runs: int, warmup: int) -> tuple[list[float], list[Any]]:
    """Call ``fn(i)`` ``warmup`` times untimed, then ``runs`` times timed (ms) with results."""
    for i in range(warmup):
        fn(i)
    gc.collect()
    times, results = [], []
    for i in range(runs):
        t0 = time.perf_counter()
        r = fn(i)
        times.append((time.perf_counter() - t0) * 1e3)
        results.append(r)
    return times, results


def bench_plan(
    scenes: list[Scene],
    num_samples: int,
    runs: int,
    warmup: int,
    variants: tuple[str, ...],
    baseline_every: int,
) -> list[dict[str, Any]]:
    """One row per variant: ``runs`` rounds cycling through the scenes, each round timing the
    variants one after the other (``numpy`` variants every ``baseline_every``-th round)."""
    times: dict[str, list[float]] = {v: [] for v in variants}
    results: dict[str, list[PlanResult]] = {v: [] for v in variants}
    mismatches = {v: 0 for v in variants}
    for i in range(warmup + runs):
        sc = scenes[i % len(scenes)]
        first: PlanResult | None = None
        for v in variants:
            choice, fn, _ = VARIANTS[v]
            if choice == "numpy" and len(variants) > 1 and i % baseline_every:
                continue
            with _kernels.use(choice):
                if i == warmup:
                    gc.collect()
                t0 = time.perf_counter()
                r = fn(sc.ctx, sc.pred, None, num_samples)
                dt = (time.perf_counter() - t0) * 1e3
            if first is None:
                first = r
            elif r.selected_index != first.selected_index or not np.array_equal(
                r.trajectory, first.trajectory
            ):
                mismatches[v] += 1
            if i >= warmup:
                times[v].append(dt)
                results[v].append(r)
    rows = []
    for v in variants:
        res = results[v]
        counts = sorted({r.lattice.count for r in res})
        stage_p50 = {
            k: float(np.median([r.timing_ms[k] for r in res]))
            for k in ("lattice", "measurements", "cost")
        }
        evaluated = [
            r.timing_ms["evaluated"] / r.lattice.count for r in res if "evaluated" in r.timing_ms
        ]
        rows.append(
            {
                "stage": "plan",
                "variant": v,
                "kernels": _kernels_backend(VARIANTS[v][0]),
                "selection": VARIANTS[v][2],
                "num_samples": num_samples,
                "actual_samples": counts[0] if len(counts) == 1 else counts,
                "agents": scenes[0].ctx.num_agents,
                "modes": scenes[0].pred.num_modes,
                "runs": len(times[v]),
                **summarize(times[v]),
                "stage_p50_ms": stage_p50,
                "evaluated_share_p50": float(np.median(evaluated)) if evaluated else 1.0,
                "fallback_share": float(np.mean([r.status == "fallback" for r in res])),
                "choice_differs_from_first": mismatches[v],
            }
        )
    return rows


def _kernels_backend(choice: str) -> str:
    with _kernels.use(choice) as backend:
        return backend


def bench_context(scenes: list[Scene], runs: int, warmup: int) -> dict[str, Any]:
    """The extra row: request validation + context building (``DrivingContext.from_request``)."""
    times, _ = time_calls(
        lambda i: DrivingContext.from_request(scenes[i % len(scenes)].doc), runs, warmup
    )
    return {
        "stage": "context",
        "variant": "-",
        "kernels": "-",
        "selection": "-",
        "num_samples": None,
        "actual_samples": None,
        "agents": scenes[0].ctx.num_agents,
        "modes": None,
        "runs": runs,
        **summarize(times),
        "stage_p50_ms": None,
        "evaluated_share_p50": None,
        "fallback_share": None,
        "choice_differs_from_first": None,
    }


# ==============================================================================================
# Reporting
# ==============================================================================================
def thread_report() -> dict[str, Any]:
    """The thread pinning as set, and what threadpoolctl (if installed) sees."""
    out: dict[str, Any] = {"env": {k: os.environ.get(k) for k in THREAD_VARS}}
    try:
        from threadpoolctl import threadpool_info  # type: ignore[import-not-found]
    except ImportError:
        out["threadpoolctl"] = {"installed": False, "agrees": None}
        return out
    pools = [
        {k: p.get(k) for k in ("user_api", "internal_api", "num_threads", "filepath")}
        for p in threadpool_info()
    ]
    agrees = all(p["num_threads"] == 1 for p in pools)
    out["threadpoolctl"] = {"installed": True, "agrees": agrees, "pools": pools}
    return out


def thread_line(threads: dict[str, Any]) -> str:
    """One line on the thread pinning."""
    env = ", ".join(f"{k}={v}" for k, v in threads["env"].items())
    tpc = threads["threadpoolctl"]
    if not tpc["installed"]:
        return f"threads: {env}; threadpoolctl: not installed (cannot confirm)"
    seen = ", ".join(f"{p['internal_api']}={p['num_threads']}" for p in tpc["pools"])
    return f"threads: {env}; threadpoolctl {'agrees' if tpc['agrees'] else 'DISAGREES'}: {seen}"


def fmt_samples(row: dict[str, Any]) -> str:
    """The actual sample count(s) of a row."""
    s = row["actual_samples"]
    if s is None:
        return "-"
    return str(s) if isinstance(s, int) else f"{min(s)}-{max(s)}"


def table(rows: list[dict[str, Any]]) -> str:
    """An aligned text table of the rows."""
    head = (
        "stage",
        "variant",
        "req",
        "S",
        "agents",
        "runs",
        "p50",
        "p90",
        "p99",
        "max",
        "mean",
        "lattice",
        "meas.",
        "cost",
        "eval",
        "fallback",
        "same",
    )
    lines = []
    for r in rows:
        st = r["stage_p50_ms"] or {}
        fb = r["fallback_share"]
        ev, diff = r["evaluated_share_p50"], r["choice_differs_from_first"]
        lines.append(
            (
                r["stage"],
                r["variant"],
                "-" if r["num_samples"] is None else str(r["num_samples"]),
                fmt_samples(r),
                str(r["agents"]),
                str(r["runs"]),
                *(f"{r[k]:.2f}" for k in ("p50_ms", "p90_ms", "p99_ms", "max_ms", "mean_ms")),
                *(f"{st[k]:.2f}" if k in st else "-" for k in ("lattice", "measurements", "cost")),
                "-" if ev is None else f"{100 * ev:.0f}%",
                "-" if fb is None else f"{100 * fb:.0f}%",
                "-" if diff is None else ("yes" if diff == 0 else f"NO ({diff})"),
            )
        )
    widths = [max(len(h), *(len(line[i]) for line in lines)) for i, h in enumerate(head)]

    def join(cells: tuple[str, ...]) -> str:
        return "  ".join(
            c.ljust(w) if i == 0 else c.rjust(w)
            for i, (c, w) in enumerate(zip(cells, widths, strict=True))
        )

    rule = "-" * len(join(head))
    note = (
        "times in ms; p50 ... mean: whole plan() call; lattice / meas. / cost: per-stage p50 "
        "(lazy: meas. without P_col, cost includes the lazy P_col rounds); eval: share of the "
        "samples whose P_col was integrated; same: the choice equals the first variant's"
    )
    return "\n".join([join(head), rule, *(join(line) for line in lines), rule, note])


def find(
    rows: list[dict[str, Any]], num_samples: int, agents: int, variant: str | None = None
) -> dict[str, Any] | None:
    """The plan row of one configuration and variant (default: the first variant run)."""
    for r in rows:
        same = r["stage"] == "plan" and r["num_samples"] == num_samples and r["agents"] == agents
        if same and (variant is None or r["variant"] == variant):
            return r
    return None


def side_by_side(rows: list[dict[str, Any]], variants: tuple[str, ...]) -> list[str]:
    """p50 of every variant per configuration, with the speed-up over the first variant."""
    lines = [f"p50 ms side by side ({' / '.join(variants)}; x: speed-up over {variants[0]}):"]
    for n in AGENTS:
        for num_samples in SAMPLES:
            got = [find(rows, num_samples, n, v) for v in variants]
            if not all(got):
                continue
            base = got[0]["p50_ms"]  # type: ignore[index]
            cells = [
                f"{r['variant']} {r['p50_ms']:.2f}"  # type: ignore[index]
                + ("" if i == 0 else f" (x{base / r['p50_ms']:.1f})")  # type: ignore[index]
                for i, r in enumerate(got)
            ]
            lines.append(f"  S={num_samples:<4d} N={n:<3d} " + "  ".join(cells))
    return lines


def scaling(rows: list[dict[str, Any]], variant: str) -> dict[str, Any]:
    """p50 growth of one variant with samples (at 32 agents) and with agents (at 400 samples),
    as ratios."""
    by_s = [r for s in SAMPLES if (r := find(rows, s, 32, variant))]
    by_n = [r for n in AGENTS if (r := find(rows, 400, n, variant))]
    out: dict[str, Any] = {
        "variant": variant,
        "samples_at_32_agents": [],
        "agents_at_400_samples": [],
    }
    for r in by_s:
        s0 = by_s[0]
        out["samples_at_32_agents"].append(
            {
                "num_samples": r["num_samples"],
                "actual_samples": r["actual_samples"],
                "p50_ms": r["p50_ms"],
                "samples_ratio": _count(r) / _count(s0),
                "p50_ratio": r["p50_ms"] / s0["p50_ms"],
            }
        )
    for r in by_n:
        out["agents_at_400_samples"].append(
            {
                "agents": r["agents"],
                "p50_ms": r["p50_ms"],
                "p50_ratio": r["p50_ms"] / by_n[0]["p50_ms"],
            }
        )
    if len(by_n) >= 2 and by_n[-1]["agents"] > by_n[1]["agents"]:
        a, b = by_n[1], by_n[-1]
        out["ms_per_agent_at_400_samples"] = (b["p50_ms"] - a["p50_ms"]) / (
            b["agents"] - a["agents"]
        )
    return out


def _count(row: dict[str, Any]) -> float:
    s = row["actual_samples"]
    return float(s if isinstance(s, int) else np.mean(s))


def scaling_lines(sc: dict[str, Any]) -> list[str]:
    """The two sentences on how p50 scales."""
    lines = []
    s = sc["samples_at_32_agents"]
    if len(s) >= 2:
        counts = " -> ".join(str(int(_count(r))) for r in s)
        p50s = " -> ".join(f"{r['p50_ms']:.2f}" for r in s)
        ratios = "; ".join(
            f"S x{r['samples_ratio']:.1f} -> p50 x{r['p50_ratio']:.2f}" for r in s[1:]
        )
        lines.append(
            f"p50 vs samples ({sc['variant']}, 32 agents): S {counts}, p50 {p50s} ms ({ratios})"
        )
    n = sc["agents_at_400_samples"]
    if len(n) >= 2:
        agents = " -> ".join(str(r["agents"]) for r in n)
        p50s = " -> ".join(f"{r['p50_ms']:.2f}" for r in n)
        ratios = ", ".join(f"x{r['p50_ratio']:.2f}" for r in n[1:])
        per = sc.get("ms_per_agent_at_400_samples")
        tail = f"; +{per:.3f} ms per agent beyond {n[1]['agents']}" if per is not None else ""
        lines.append(
            f"p50 vs agents (400 samples): N {agents}, p50 {p50s} ms "
            f"({ratios} of the {n[0]['agents']}-agent p50{tail})"
        )
    return lines


def check_targets(rows: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """PASS / MISS per latency target (never raises)."""
    out = []
    for num_samples, agents, variant, stat, limit in TARGETS:
        r = find(rows, num_samples, agents, variant)
        value = None if r is None else r[f"{stat}_ms"]
        verdict = "n/a" if value is None else ("PASS" if value <= limit else "MISS")
        out.append(
            {
                "num_samples": num_samples,
                "agents": agents,
                "variant": variant,
                "statistic": stat,
                "limit_ms": limit,
                "value_ms": value,
                "verdict": verdict,
            }
        )
    return out


def target_lines(targets: list[dict[str, Any]]) -> list[str]:
    """One line per target."""
    lines = []
    for t in targets:
        v = "-" if t["value_ms"] is None else f"{t['value_ms']:.2f} ms"
        lines.append(
            f"target {t['num_samples']} samples / {t['agents']} agents, {t['variant']}: "
            f"{t['statistic']} {v} <= {t['limit_ms']:g} ms  {t['verdict']}"
        )
    return lines


# ==============================================================================================
# Main
# ==============================================================================================
def parse_args(argv: list[str] | None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--runs", type=int, default=None, help=f"timed runs per row ({DEFAULT_RUNS})")
    p.add_argument(
        "--out",
        type=Path,
        default=None,
        help=f"JSON output ({DEFAULT_OUT}; with --quick {QUICK_OUT})",
    )
    p.add_argument("--quick", action="store_true", help=f"smoke test: {QUICK_RUNS} runs per row")
    p.add_argument("--seed", type=int, default=0, help="scene seed (0)")
    p.add_argument("--scenes", type=int, default=SCENES_PER_CONFIG, help="scenes per row (5)")
    p.add_argument("--warmup", type=int, default=WARMUP, help="untimed runs per row (5)")
    p.add_argument(
        "--variants",
        nargs="+",
        choices=list(VARIANTS),
        default=list(DEFAULT_VARIANTS),
        help="variants timed side by side, the first is the reference (numpy compiled lazy)",
    )
    p.add_argument(
        "--baseline-every",
        type=int,
        default=BASELINE_EVERY,
        help="numpy variants run every N-th round only (5)",
    )
    p.add_argument("--samples", type=int, nargs="+", default=list(SAMPLES), help="(100 400 900)")
    p.add_argument("--agents", type=int, nargs="+", default=list(AGENTS), help="(0 8 32 64)")
    return p.parse_args(argv)


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    malloc = tune_malloc()  # as the service does at start-up (riskmap.allocator)
    print(f"malloc: {malloc}")
    runs = args.runs or (QUICK_RUNS if args.quick else DEFAULT_RUNS)
    out_path = args.out or (QUICK_OUT if args.quick else DEFAULT_OUT)
    threads = thread_report()
    print(thread_line(threads))
    rows: list[dict[str, Any]] = []
    start_load = [round(x, 2) for x in os.getloadavg()]
    ctx_row: dict[str, Any] | None = None
    scenes_info = []
    started = time.perf_counter()
    variants = tuple(args.variants)
    for n in args.agents:
        scenes = build_scenes(args.seed, n, args.scenes)
        scenes_info.append(
            {
                "agents": n,
                "scenes": [
                    {"scene": s.scene, "composition": s.composition, "parked_cars": s.parked}
                    for s in scenes
                ],
            }
        )
        for num_samples in args.samples:
            t0 = time.perf_counter()
            rows += bench_plan(
                scenes, num_samples, runs, args.warmup, variants, args.baseline_every
            )
            print(
                f"  plan  S={num_samples:<4d} N={n:<3d} {runs} rounds of {'/'.join(variants)} in "
                f"{time.perf_counter() - t0:.1f} s",
                file=sys.stderr,
            )
        if n == CONTEXT_AGENTS:
            ctx_row = bench_context(scenes, runs, args.warmup)
    if ctx_row is not None:
        rows.append(ctx_row)
    sc = scaling(rows, "compiled" if "compiled" in variants else variants[0])
    targets = check_targets(rows)
    machine = machine_info()
    print(table(rows))
    for line in [*side_by_side(rows, variants), *scaling_lines(sc), *target_lines(targets)]:
        print(line)
    print(
        f"machine: {machine['processor']}, {machine['usable_cpus']} usable CPUs; kernels "
        f"{machine['kernels']['backend']}; load average (1/5/15 min) at start "
        f"{start_load} and end {machine['load_avg_1_5_15']}"
    )
    if args.quick:
        print(f"(--quick: {runs} runs per row, the tail percentiles are rough)")
    doc = {
        "benchmark": "riskmap.planner.plan / plan_trajectory, variants side by side",
        "machine": {**machine, "load_avg_at_start": start_load},
        "settings": {
            "runs": runs,
            "warmup": args.warmup,
            "quick": args.quick,
            "seed": args.seed,
            "scenes_per_config": args.scenes,
            "samples": list(args.samples),
            "agents": list(args.agents),
            "variants": {v: list(VARIANTS[v][::2]) for v in variants},
            "baseline_every": args.baseline_every,
            "modes": len(MODE_PROBS),
            "mode_names": list(MODE_NAMES),
            "mode_probs": MODE_PROBS.tolist(),
            "threads": threads,
            "gc": "enabled; collected before each row's timed loop",
            "malloc": malloc,
            "timed": "plan / plan_trajectory(ctx, prediction, None, num_samples); context row: "
            "DrivingContext.from_request(doc) (validation + context building)",
            "scenes": scenes_info,
        },
        "rows": rows,
        "scaling": sc,
        "targets": targets,
        "elapsed_s": time.perf_counter() - started,
    }
    out_path.parent.mkdir(parents=True, exist_ok=True)
    out_path.write_text(json.dumps(doc, indent=2) + "\n")
    print(f"wrote {out_path}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
