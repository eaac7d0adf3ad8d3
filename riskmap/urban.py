"""Seeded urban scenes for benchmarks and tests, with a six-mode SeqMVN prediction per agent.

A 3-lane one-way approach along +x (lanes at y = 0, 3.5, 7 m; the ego in the middle lane at 10 m/s,
the route is the three lane centrelines) with two oncoming lanes to its left (y = 10.5, 14 m), a
crossing street at x = 66.5 ... 73.5 m behind a red light whose stop line is 60 m ahead, a
crosswalk just before the junction, sidewalks on both sides and a parking strip on the right. Per
scene seed one "world" is drawn: vehicles in every lane at plausible gaps (2 m + a 0.8 ... 1.6 s
headway + up to 5 m; vehicles slow down towards the red light and none stands inside the
junction), a lead vehicle 15 ... 25 m (bumper to bumper) ahead of the ego, parked cars as static
obstacles and a pool of pedestrians (sidewalk walkers, some waiting at the corner, some on the
crosswalk). A scene with N agents takes the lead vehicle plus a fixed mix of the others (ego lane
8 %, neighbour lanes 34 %, oncoming 22 %, crossing street 10 %, pedestrians 26 %; vehicles
nearest the ego first), so the scenes of one seed are (nearly) nested across N. No two boxes
overlap at t = 0 (checked). Road frame = the request's map frame: metres, m/s, radians.

:func:`build_scenes` gives (request, context, prediction) triples; ``bench/planner.py`` times
the planner on them and the kernel parity tests use them.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, cast

import numpy as np

from riskmap.context import HISTORY_T, DrivingContext
from riskmap.contract import AGENT_TYPES, AgentType
from riskmap.prediction import FUTURE_T, ConstantVelocityConfig, Prediction
from riskmap.synthetic import LANE_WIDTH, SyntheticAgent, straight_road
from riskmap.types import NDArrayBool, NDArrayF64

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
    out: list[tuple[float, float, float, float]] = []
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
    return cast(list[list[float]], np.stack((x, y), axis=-1).tolist())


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
        agents=cast(list[SyntheticAgent], agents),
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
    has = cast(NDArrayBool, mask.any(axis=1))  # (N,)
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
