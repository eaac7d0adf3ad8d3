"""Closed-loop driving in SUMO through the planning service (``riskmap-client sumo``).

Each **episode** is one seeded SUMO world: a network (:func:`riskmap.sim.make_network`, the
same generator as the training data), random traffic (:func:`riskmap.sim.traffic.make_trips`)
with parked cars (:func:`riskmap.sim.traffic.choose_parking`), run by libsumo with the options
of :mod:`riskmap.sim.simulate` (plus ``--collision.mingap-factor 0``, so that SUMO reports
physical contact only, not a gap under ``minGap``). libsumo holds one simulation per process:
every episode runs in its own spawned process.

Seeds: the network seed of an episode is a **test-split seed** (``s % 10 == 9``, see
:func:`riskmap.dataset.sumo_split`): :func:`episode_seeds` ``(first, n)`` lists the first ``n``
of them at or above ``first`` (9, 19, 29, ... from 0). The training data used networks 0-35 and
trained on the ``s % 10 < 8`` ones, so no episode drives on a network the model was trained
on; 9, 19 and 29 are the dataset's test networks, 39 and above were never generated.

An episode, every 0.1 s of simulated time (synchronous: the simulation waits for the plan):

1. **Warm-up**: ``warmup_s`` (60 s) of SUMO traffic; the last 4 s are recorded.
2. **Ego**: among the passenger cars (``car_*`` vTypes) on a normal lane with 1.5 s of history
   whose next traffic light (``vehicle.getNextTLS``) is 20-150 m ahead and whose route goes on
   at least 60 m past it, one is drawn with ``numpy.random.default_rng([seed, 0x65676F])``
   (those with a route long enough not to end within the episode first). The same ego is taken
   by every driver (the simulation is deterministic up to here).
3. **Route**: the lane chain of the ego's remaining route edges (:func:`lane_chain`: through
   junction-internal lanes, on each edge the lane that leads furthest along the route); the
   goal is 25 m past the stop line of the first signalised junction on it.
4. **Request** (driver ``service``): a rolling Scene of the last 16 frames of every vehicle
   and person (box centres from SUMO's front bumper back along the front's own path and its
   compass angle, as :mod:`riskmap.sim.simulate` converts them; velocity = SUMO's speed along
   the box heading; no smoothing, which would need the future), the map from
   :func:`riskmap.sim.netmap.read_net_map` (lanes, crosswalks, stop lines with this step's light
   states as :mod:`riskmap.sim.simulate` assigns them per lane, parked cars as static
   obstacles), and :func:`riskmap.extract.extract_request` builds the plan-v1 request from it at
   the last frame (agents, lanes, crosswalks and lights within ``radius_m``, 60 m). The ego's
   future frames of that Scene are points along the lane chain ahead (10 m/s or faster), so
   the route lines that ``extract_request`` chooses follow the navigation route, as they follow
   the logged future of a recorded scene.
5. **Control**: the plan's state at t = 0.1 s becomes the ego's pose: SUMO's front bumper
   ``centre + length/2 (cos yaw, sin yaw)`` and compass angle ``90 - degrees(yaw)`` through
   ``vehicle.moveToXY(keepRoute=3)`` (exact position, mapped onto the route's edges) and
   ``vehicle.setSpeed(v)``, with ``setSpeedMode(0)`` and ``setLaneChangeMode(0)``: SUMO's car
   following and lane changing never move it. A failed plan (after the client's retries)
   follows the previous plan one step further, or brakes at 3 m/s^2 without one.
6. **Checks** after each step (the same for every driver): SUMO's collisions involving the ego
   (``simulation.getCollisions``), a box-overlap test (:func:`riskmap.metrics.boxes_overlap`)
   of the ego box against every vehicle, person and parked car within 20 m; a stop-line
   crossing of the ego's front-bumper centre (the segment it moved along this step against each
   signalled lane's stop line, forwards only) while the light of the movement it makes (the
   link from that lane to the ego's next route edge; the lane's own state where the ego left
   its route) was red when the step began (a red-light violation; yellow is counted apart);
   progress along the lane chain.

Driver ``sumo`` runs the same episode with SUMO's own driver (the ego is not controlled): the
reference for progress. Driver ``blind`` checks the checks: the ego follows its lane chain at a
constant 8 m/s through lights and traffic (it should show red-light violations and collisions).

Episode metrics (:data:`EPISODE_KEYS`; metres, seconds, m/s, m/s^3, ms): see
:class:`EpisodeResult`. :func:`summarize` aggregates episodes, :func:`progress_ratio` compares
progress with SUMO's driver on the same seeds.

Command line (``riskmap-client sumo ...`` or ``python -m clients.sumo_loop ...``)::

    riskmap-client sumo --url http://127.0.0.1:8000 --episodes 5 --seed 0 --duration 20 \
        --samples 100 [--reference] [--json OUT]
    riskmap-client sumo --driver sumo --episodes 5        # SUMO's own driver, no service

Exit status: 0 done; 1 the service could not be reached (or every episode failed); 2 a usage
error.

Private helpers of other modules used here (imported, not copied): ``riskmap.extract._concat``,
``_project``, ``_slice`` (polylines), ``riskmap.sim.simulate._sumo_args`` (SUMO's options),
``_lights`` (per-lane light states), ``_obstacles`` (parked-car boxes), ``_LIGHT_LUT``. The
parked cars are inserted with the same four libsumo calls as ``simulate._run_sumo`` (inline
there, so repeated here).
"""

from __future__ import annotations

import argparse
import json
import math
import multiprocessing as mp
import os
import platform
import re
import sys
import tempfile
import time
from collections.abc import Callable, Iterable, Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import numpy as np

from riskmap.extract import _concat, _project, _slice, extract_request
from riskmap.metrics import boxes_overlap
from riskmap.scene import Lane, Scene, SceneError, SceneMap, StaticObstacle, Tracks, TrafficLight
from riskmap.sim._tools import SimError, import_libsumo
from riskmap.sim.netmap import NetMap, SignalGroup, read_net_map
from riskmap.sim.network import NetworkConfig, make_network
from riskmap.sim.simulate import (
    _LIGHT_LUT,
    JUMP_M,
    PEDESTRIAN,
    RED,
    UNKNOWN,
    VCLASS_TYPE,
    VEHICLE,
    YELLOW,
    SimConfig,
    _lights,
    _obstacles,
    _sumo_args,
    compass_to_yaw,
    rear_from_path,
)
from riskmap.sim.traffic import PARKED, choose_parking, make_trips
from riskmap.types import NDArrayBool, NDArrayF64, NDArrayInt

DEFAULT_URL = "http://127.0.0.1:8000"
DRIVERS: tuple[str, ...] = ("service", "sumo", "blind")
BLIND_SPEED = 8.0  # m/s: the "blind" driver's constant speed along the lane chain
DT = 0.1  # s, the simulation step and the planning period
HISTORY = 16  # frames of history in a request (1.5 s)
BUFFER = 40  # frames kept per object (4 s): the path behind the front for the box rear
HINT_FRAMES = 60  # future frames of the ego in the request's Scene: the route ahead
HINT_MIN_SPEED = 10.0  # m/s: the hint points are spaced at least this fast (>= 60 m ahead)
LANE_CROP_M = 120.0  # m beyond the radius: lanes kept for the route lines' successors
DIVERGE_ROOM_M = 60.0  # m: a lane leaving the route is a reference line while its end is further
TLS_MIN_M, TLS_MAX_M = 20.0, 150.0  # m: the ego's next traffic light is this far ahead
AFTER_TLS_M = 60.0  # m: the ego's route goes on at least this far past that light
GOAL_PAST_M = 25.0  # m: the goal lies this far past the first signalised stop line
ON_ROUTE_M = 6.5  # m: farther from the lane chain counts as off the route (two lanes over)
BOX_CHECK_M = 20.0  # m: objects whose front is this close to the ego's are box-checked
SELECT_WINDOW_S = 30.0  # s after the warm-up within which an ego must be found
FALLBACK_DECEL = 3.0  # m/s^2: braking without any plan
EGO_SEED_TAG = 0x65676F  # "ego"
PARK_SEED_TAG = 0x7061726B  # "park", as riskmap.sim.simulate draws the parked cars

EPISODE_KEYS: tuple[str, ...] = (
    "seed",
    "driver",
    "ego_id",
    "ego_type",
    "steps",
    "steps_planned",
    "ran_all_steps",
    "ego_arrived",
    "ego_lost",
    "collision",
    "collisions_sumo",
    "collision_steps_box",
    "first_collision_s",
    "red_light_violations",
    "yellow_crossings",
    "stop_lines_crossed",
    "progress_m",
    "progress_before_collision_m",
    "goal_m",
    "route_completion",
    "route_completed",
    "off_route_steps",
    "off_road_steps",
    "mean_speed_mps",
    "mean_abs_jerk",
    "p95_abs_jerk",
    "max_abs_jerk",
    "latency_ms_p50",
    "latency_ms_p99",
    "server_ms_p50",
    "request_build_ms_p50",
    "plan_errors",
    "move_errors",
    "statuses",
    "setup_s",
    "wall_s",
)
"""Keys of every successful episode's metrics dict (see :class:`EpisodeResult`)."""


class EpisodeSetupError(RuntimeError):
    """An episode could not start (network, traffic, or no suitable ego): it is skipped."""


# ---------------------------------------------------------------------------------------------
# Configuration and results
# ---------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class EpisodeConfig:
    """One episode (seconds, metres).

    Attributes:
        seed: the network seed (also SUMO's, the traffic's and the ego draw's); a test-split seed
            unless the caller knows better.
        driver: ``"service"`` (plans from ``url``), ``"sumo"`` (SUMO's own driver) or
            ``"blind"`` (a check of the checks: the ego follows its lane chain at a constant
            8 m/s, blind to lights and traffic).
        duration_s: controlled time; ``round(duration_s / 0.1)`` steps.
        url, encoding, timeout_s, retries, api_key: the service and the client's settings.
        samples: ``options.num_samples`` of every request.
        warmup_s: SUMO traffic before the ego is chosen.
        radius_m: agents, lanes, crosswalks, lights and obstacles within this of the ego go into
            each request.
        workdir: keep the SUMO files under ``workdir/seed-<seed>`` (a temporary folder if None).
    """

    seed: int
    driver: str = "service"
    duration_s: float = 20.0
    url: str = DEFAULT_URL
    encoding: str = "msgpack"
    timeout_s: float = 10.0
    retries: int = 2
    api_key: str | None = None
    samples: int = 100
    warmup_s: float = 60.0
    radius_m: float = 60.0
    workdir: str | None = None

    def __post_init__(self) -> None:
        if self.driver not in DRIVERS:
            raise ValueError(f"driver must be one of {DRIVERS}, got {self.driver!r}")
        if not 0.0 < self.duration_s <= 600.0:
            raise ValueError(f"duration_s must be in (0, 600], got {self.duration_s}")
        if self.warmup_s < 5.0:
            raise ValueError(f"warmup_s must be >= 5 s, got {self.warmup_s}")


@dataclass
class EpisodeResult:
    """The metrics of one episode (all in SUMO's network frame; m, s, m/s, m/s^3, ms).

    Attributes:
        seed, driver, ego_id, ego_type: the episode, who drove, the ego vehicle and its vType.
        steps, steps_planned: 0.1 s steps run and asked for; ``ran_all_steps`` when equal.
        ego_arrived: the ego reached the end of its route and SUMO removed it (the episode ended);
            ``ego_lost``: it disappeared otherwise (e.g. SUMO could not place it).
        collision: SUMO reported a collision of the ego, or the ego box overlapped another box.
        collisions_sumo: distinct (collider, victim) pairs SUMO reported with the ego.
        collision_steps_box: steps at which the ego box overlapped any other box.
        first_collision_s: time of the first collision of either kind (None: none).
        collision_partners: ids of what the ego touched (either check).
        collision_events: ``[t, collider, victim, kind]`` of each pair SUMO reported (the
            collider is the follower in a rear-end collision).
        red_light_violations: stop lines the ego's front crossed while its movement had red.
        yellow_crossings: the same on yellow (not a violation).
        stop_lines_crossed: signalled stop lines crossed in all.
        light_events: ``[t, lane id, state]`` of every crossing.
        progress_m: distance along the route's lane chain made good (while within 6.5 m of it).
        goal_m: distance from the start to the goal (25 m past the first signalised stop line).
        route_completion: ``min(progress_m / goal_m, 1)``; ``route_completed`` when it is 1.
        progress_before_collision_m: the same up to the first collision.
        off_route_steps: steps with the ego more than 6.5 m from the lane chain;
            ``off_road_steps``: steps where SUMO had the ego on no lane at all.
        mean_speed_mps: mean executed speed.
        mean_abs_jerk, p95_abs_jerk, max_abs_jerk: |second difference of the executed speed| /
            0.1 s^2 (the longitudinal jerk actually driven).
        latency_ms_p50, latency_ms_p99: client-side round trip of each plan (None for ``sumo``);
            ``latencies_ms`` every one of them.
        server_ms_p50: the service's own ``timing_ms.total``.
        request_build_ms_p50: building each request from SUMO's state (client side).
        plan_errors: plans that failed after the client's retries.
        move_errors: ``moveToXY`` calls SUMO refused with keepRoute=3 (retried with 2).
        statuses: counts of plan statuses (``ok``, ``degraded``, ``fallback``, ``error``);
            ``fallback_reasons`` counts the fallbacks' warnings (numbers replaced by ``#``).
        setup_s: network, traffic, warm-up and ego choice; ``wall_s`` the whole episode.
    """

    seed: int
    driver: str
    ego_id: str = ""
    ego_type: str = ""
    steps: int = 0
    steps_planned: int = 0
    ran_all_steps: bool = False
    ego_arrived: bool = False
    ego_lost: bool = False
    collision: bool = False
    collisions_sumo: int = 0
    collision_steps_box: int = 0
    first_collision_s: float | None = None
    collision_partners: list[str] = field(default_factory=list)
    collision_events: list[list[Any]] = field(default_factory=list)
    red_light_violations: int = 0
    yellow_crossings: int = 0
    stop_lines_crossed: int = 0
    light_events: list[list[Any]] = field(default_factory=list)
    progress_m: float = 0.0
    progress_before_collision_m: float = 0.0
    goal_m: float = 0.0
    route_completion: float = 0.0
    route_completed: bool = False
    off_route_steps: int = 0
    off_road_steps: int = 0
    mean_speed_mps: float = 0.0
    mean_abs_jerk: float = 0.0
    p95_abs_jerk: float = 0.0
    max_abs_jerk: float = 0.0
    latency_ms_p50: float | None = None
    latency_ms_p99: float | None = None
    server_ms_p50: float | None = None
    request_build_ms_p50: float | None = None
    latencies_ms: list[float] = field(default_factory=list)
    plan_errors: int = 0
    move_errors: int = 0
    statuses: dict[str, int] = field(default_factory=dict)
    fallback_reasons: dict[str, int] = field(default_factory=dict)
    setup_s: float = 0.0
    wall_s: float = 0.0

    def as_dict(self) -> dict[str, Any]:
        return asdict(self)


def episode_seeds(first: int, n: int) -> list[int]:
    """The first ``n`` test-split network seeds (``s % 10 == 9``) at or above ``first``."""
    start = int(first) + (9 - int(first) % 10) % 10
    return [start + 10 * i for i in range(int(n))]


# ---------------------------------------------------------------------------------------------
# Geometry helpers (vectorised; SUMO's network frame, metres)
# ---------------------------------------------------------------------------------------------
def yaw_to_compass(yaw: float) -> float:
    """Yaw (rad, CCW from +x) -> SUMO compass degrees (0 north, clockwise) in [0, 360)."""
    return float((90.0 - math.degrees(yaw)) % 360.0)


def segment_crossings(
    p: NDArrayF64, q: NDArrayF64, a: NDArrayF64, b: NDArrayF64
) -> tuple[NDArrayBool, NDArrayF64]:
    """Where the moving point's step p -> q (2,) crosses segments a -> b (G, 2).

    Returns (G,) bool, True where the step reaches or passes the segment (0 < t <= 1 along the
    step, 0 <= u <= 1 along the segment), and (G,) the dot product of the step with each
    segment's forward normal ``rot90(a - b)`` (positive: crossing forwards, for stop lines given
    as [left end, right end] seen in the driving direction).
    """
    r = q - p  # (2,)
    s = b - a  # (G, 2)
    denom = r[0] * s[:, 1] - r[1] * s[:, 0]
    ap = a - p
    ok = np.abs(denom) > 1e-12
    safe = np.where(ok, denom, 1.0)
    t = (ap[:, 0] * s[:, 1] - ap[:, 1] * s[:, 0]) / safe
    u = (ap[:, 0] * r[1] - ap[:, 1] * r[0]) / safe
    hit = ok & (t > 0.0) & (t <= 1.0) & (u >= 0.0) & (u <= 1.0)
    forward = np.stack([-s[:, 1], s[:, 0]], axis=1)  # rot90 of (right - left)
    return hit, forward @ r


def _edge_of(lane_id: str) -> str:
    return lane_id.rsplit("_", 1)[0]


def _lanes_by_edge(lanes: dict[str, Lane]) -> dict[str, list[str]]:
    """Normal vehicle lane ids (not bus or bike lanes: the ego is a car) per edge id, rightmost
    (index 0) first."""
    on_edge: dict[str, list[str]] = {}
    for lid, ln in lanes.items():
        if not lid.startswith(":") and ln.lane_type == "vehicle":
            on_edge.setdefault(_edge_of(lid), []).append(lid)
    for ids in on_edge.values():
        ids.sort(key=lambda lid: int(lid.rsplit("_", 1)[1]))
    return on_edge


def _links(lanes: dict[str, Lane], lid: str, target: str) -> list[list[str]]:
    """Paths ``[internal lane ..., lane on target]`` from lane ``lid`` into edge ``target``
    (through up to 4 junction-internal ``:``-lanes)."""
    out: list[list[str]] = []
    stack: list[tuple[str, list[str]]] = [(lid, [])]
    while stack:
        cur, path = stack.pop()
        for nxt in lanes[cur].successors:
            if nxt not in lanes or nxt in path:
                continue
            if nxt.startswith(":"):
                if len(path) < 4:
                    stack.append((nxt, [*path, nxt]))
            elif _edge_of(nxt) == target:
                out.append([*path, nxt])
    return out


def lane_chain(
    lanes: dict[str, Lane], route_edges: Sequence[str], start_lane: str, max_edges: int = 12
) -> list[str]:
    """The lane ids to follow along ``route_edges`` (the first one holds ``start_lane``).

    Successor chains run through junction-internal lanes (``:``-ids, up to 4 in a row). On each
    edge the chain takes the lane from which the route can be followed furthest without a lane
    change (dynamic programming backwards over at most ``max_edges`` edges); where its current
    lane cannot go on, it switches to the best lane of that edge (the chain then jumps sideways
    by a lane width). ``start_lane`` is kept where it is as good as any.
    """
    edges = list(route_edges[:max_edges])
    on_edge = _lanes_by_edge(lanes)
    n = len(edges)
    reach: list[dict[str, int]] = [{} for _ in range(n)]
    for i in range(n - 1, -1, -1):
        for lid in on_edge.get(edges[i], []):
            if i == n - 1:
                reach[i][lid] = 0
                continue
            nxt = [p[-1] for p in _links(lanes, lid, edges[i + 1])]
            reach[i][lid] = 1 + max((reach[i + 1].get(x, 0) for x in nxt), default=-1)

    def best_on(i: int, near: str | None) -> str | None:
        cands = reach[i]
        if not cands:
            return None
        top = max(cands.values())
        good = [lid for lid, r in cands.items() if r == top]
        if near in good:
            return near
        idx = int(near.rsplit("_", 1)[1]) if near and not near.startswith(":") else 0
        return min(good, key=lambda lid: abs(int(lid.rsplit("_", 1)[1]) - idx))

    chain: list[str] = []
    cur = best_on(0, start_lane if start_lane in reach[0] else None) if n else None
    if cur is None:
        return [start_lane] if start_lane in lanes else []
    chain.append(cur)
    for i in range(n - 1):
        paths = _links(lanes, cur, edges[i + 1])
        if not paths:  # a lane change is needed: switch to the best lane of this edge
            alt = best_on(i, cur)
            paths = _links(lanes, alt, edges[i + 1]) if alt is not None else []
            if alt is None or not paths:
                break
            chain[-1] = alt
        path = max(paths, key=lambda p: reach[i + 1].get(p[-1], -1))
        chain.extend(path)
        cur = path[-1]
    return chain


@dataclass
class RouteLanes:
    """Which lanes may carry the ego's reference lines along its route.

    Attributes:
        following: lanes that follow the route: normal lanes of a route edge with a connection
            into the next route edge (every lane of the last edge), and the junction-internal
            lanes of those connections.
        diverging: lane id -> edge id of the normal lanes of route edges that do not connect
            into the next route edge (a turn lane the route does not take): usable to pass
            something while the edge's end is still far ahead.
    """

    following: set[str]
    diverging: dict[str, str]

    @classmethod
    def build(cls, lanes: dict[str, Lane], route_edges: Sequence[str]) -> RouteLanes:
        on_edge = _lanes_by_edge(lanes)
        following: set[str] = set()
        diverging: dict[str, str] = {}
        edges = list(route_edges)
        for i, e in enumerate(edges):
            for lid in on_edge.get(e, []):
                if i == len(edges) - 1:
                    following.add(lid)
                    continue
                paths = _links(lanes, lid, edges[i + 1])
                if paths:
                    following.add(lid)
                    following.update(x for p in paths for x in p[:-1])
                else:
                    diverging[lid] = e
        return cls(following, diverging)


@dataclass
class RouteChain:
    """The ego's route as one polyline: ``line`` (P, 2) m, ``stations`` (P,) m of arc length.

    ``lane_ids`` and ``lane_end`` (L,) m: each chain lane and the station where it ends.
    """

    lane_ids: list[str]
    line: NDArrayF64
    stations: NDArrayF64
    lane_end: NDArrayF64

    @classmethod
    def build(cls, lanes: dict[str, Lane], ids: list[str]) -> RouteChain:
        lines = [lanes[i].centerline for i in ids]
        lengths = np.array([np.linalg.norm(np.diff(ln, axis=0), axis=1).sum() for ln in lines])
        line = _concat(lines)
        st = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(line, axis=0), axis=1))])
        # chain joins may add a short lateral jump; scale lane ends onto the joined length
        ends = np.cumsum(lengths) * (st[-1] / max(float(lengths.sum()), 1e-9))
        return cls(ids, line, st, ends)

    @property
    def length(self) -> float:
        return float(self.stations[-1])

    def locate(self, xy: NDArrayF64, near: float, behind: float = 5.0, ahead: float = 40.0):
        """(station m, distance m) of point ``xy`` (2,) on the chain within [near - behind,
        near + ahead] (a window, so that a route passing itself cannot jump)."""
        s0 = max(near - behind, 0.0)
        part = _slice(self.line, s0, min(near + ahead, self.length))
        if part.shape[0] < 2 or np.linalg.norm(part[-1] - part[0]) < 1e-6:
            d = float(np.linalg.norm(self.line[-1] - xy))
            return self.length, d
        dist, station, _ = _project(xy[None], part)
        return s0 + float(station[0]), float(dist[0])

    def points_at(self, s: NDArrayF64) -> NDArrayF64:
        """Points (M, 2) at stations ``s`` (M,) m (clipped to the chain)."""
        s = np.clip(s, 0.0, self.length)
        return np.stack(
            [
                np.interp(s, self.stations, self.line[:, 0]),
                np.interp(s, self.stations, self.line[:, 1]),
            ],
            axis=1,
        )


# ---------------------------------------------------------------------------------------------
# Rolling record of every vehicle and person
# ---------------------------------------------------------------------------------------------
class Tracker:
    """The last ``frames`` steps of every SUMO vehicle and person (front bumper, as SUMO gives).

    Arrays (one row per slot, time along axis 1, the newest frame last): ``front`` (S, F, 2) m,
    ``angle`` (S, F) compass degrees, ``speed`` (S, F) m/s, ``valid`` (S, F) bool; per slot
    ``size`` (S, 2) [length, width] m, ``kind`` (S,) AGENT_TYPES code, ``vtype``. A row's valid
    frames are always one run ending at the newest frame (an object missing for a step, or
    jumping more than ``JUMP_M`` in one, starts afresh), as :func:`rear_from_path` expects.
    """

    def __init__(self, frames: int = BUFFER, capacity: int = 256) -> None:
        self.frames = frames
        self.slot: dict[str, int] = {}
        self.ids: list[str | None] = [None] * capacity
        self.front = np.zeros((capacity, frames, 2))
        self.angle = np.zeros((capacity, frames))
        self.speed = np.zeros((capacity, frames))
        self.valid = np.zeros((capacity, frames), dtype=bool)
        self.size = np.ones((capacity, 2))
        self.kind = np.zeros(capacity, dtype=np.int64)
        self.vtype: list[str] = [""] * capacity
        self._free: list[int] = list(range(capacity - 1, -1, -1))

    def _grow(self) -> None:
        cap = len(self.ids)
        self.ids += [None] * cap
        self.vtype += [""] * cap
        self.front = np.concatenate([self.front, np.zeros_like(self.front)])
        self.angle = np.concatenate([self.angle, np.zeros_like(self.angle)])
        self.speed = np.concatenate([self.speed, np.zeros_like(self.speed)])
        self.valid = np.concatenate([self.valid, np.zeros_like(self.valid)])
        self.size = np.concatenate([self.size, np.ones_like(self.size)])
        self.kind = np.concatenate([self.kind, np.zeros_like(self.kind)])
        self._free = list(range(2 * cap - 1, cap - 1, -1)) + self._free

    def push(
        self,
        records: dict[str, tuple[float, float, float, float]],
        describe: Callable[[str], tuple[float, float, int, str]],
    ) -> None:
        """Append one frame: ``records`` id -> (x, y, compass angle, speed) of the front bumper;
        ``describe(id)`` -> (length, width, type code, vType) for objects seen first."""
        for arr in (self.front, self.angle, self.speed, self.valid):
            arr[:, :-1] = arr[:, 1:]
        self.valid[:, -1] = False
        for oid, (x, y, ang, spd) in records.items():
            s = self.slot.get(oid)
            if s is None:
                if not self._free:
                    self._grow()
                s = self._free.pop()
                self.slot[oid] = s
                self.ids[s] = oid
                length, width, kind, vtype = describe(oid)
                self.size[s] = (length, width)
                self.kind[s] = kind
                self.vtype[s] = vtype
                self.valid[s] = False
            self.front[s, -1] = (x, y)
            self.angle[s, -1] = ang
            self.speed[s, -1] = spd
            self.valid[s, -1] = True
        # runs must end at the newest frame and not jump
        prev = self.valid[:, -2] & self.valid[:, -1]
        jump = prev & (np.linalg.norm(self.front[:, -1] - self.front[:, -2], axis=1) > JUMP_M)
        restart = self.valid[:, -1] & (~self.valid[:, -2] | jump)
        self.valid[restart, :-1] = False
        gone = [s for s in np.flatnonzero(~self.valid.any(axis=1)) if self.ids[s] is not None]
        for s in gone:
            del self.slot[self.ids[s]]  # type: ignore[arg-type]
            self.ids[s] = None
            self._free.append(int(s))

    def present(self) -> NDArrayInt:
        """Slots valid at the newest frame (M,)."""
        return np.flatnonzero(self.valid[:, -1])

    def boxes(self, slots: NDArrayInt, last: int) -> tuple[NDArrayF64, NDArrayBool]:
        """Box states of ``slots`` (M,) over the newest ``last`` frames.

        Returns (M, last, 5) ``[x, y, yaw, vx, vy]`` (box centre m, rad CCW from +x, m/s) and
        (M, last) valid: the rear is ``length`` m back along the front's own path (straight back
        along SUMO's heading before the path is that long), the centre the midpoint, the heading
        rear -> front, the velocity SUMO's speed along it.
        """
        if slots.size == 0:
            return np.zeros((0, last, 5)), np.zeros((0, last), dtype=bool)
        front = self.front[slots]
        valid = self.valid[slots]
        yaw_sumo = compass_to_yaw(self.angle[slots])
        heading = np.stack([np.cos(yaw_sumo), np.sin(yaw_sumo)], axis=-1)
        rear = rear_from_path(front, heading, valid, self.size[slots, 0])
        chord = front - rear
        norm = np.linalg.norm(chord, axis=-1, keepdims=True)
        head = np.where(norm > 1e-6, chord / np.maximum(norm, 1e-12), heading)
        centre = 0.5 * (front + rear)
        yaw = np.arctan2(head[..., 1], head[..., 0])
        vel = self.speed[slots][..., None] * head
        states = np.concatenate([centre, yaw[..., None], vel], axis=-1)[:, -last:]
        ok = valid[:, -last:]
        return np.where(ok[..., None], states, 0.0), ok


# ---------------------------------------------------------------------------------------------
# One episode (runs inside its own process)
# ---------------------------------------------------------------------------------------------
def _percentile(values: Sequence[float], q: float) -> float | None:
    return float(np.percentile(np.asarray(values, dtype=np.float64), q)) if values else None


def _jerk_stats(speed: NDArrayF64, dt: float = DT) -> tuple[float, float, float]:
    """(mean, p95, max) |jerk| m/s^3 of a speed series (T,) m/s sampled every ``dt`` s."""
    if speed.size < 3:
        return 0.0, 0.0, 0.0
    jerk = np.abs(np.diff(speed, n=2)) / dt**2
    return float(jerk.mean()), float(np.percentile(jerk, 95)), float(jerk.max())


class _Episode:
    """Set-up, loop and checks of one episode (libsumo: one per process)."""

    def __init__(self, cfg: EpisodeConfig, workdir: Path) -> None:
        self.cfg = cfg
        self.work = workdir
        self.result = EpisodeResult(seed=cfg.seed, driver=cfg.driver)
        self.result.steps_planned = round(cfg.duration_s / DT)

    # -- set-up ---------------------------------------------------------------------------
    def _setup(self) -> None:
        cfg, seed = self.cfg, self.cfg.seed
        net_cfg = NetworkConfig.sample(seed)
        self.sim_cfg = SimConfig(
            warmup_s=cfg.warmup_s, duration_s=cfg.duration_s + SELECT_WINDOW_S + 5.0
        )
        net = make_network(seed, self.work, net_cfg)
        self.netmap: NetMap = read_net_map(net)
        vtypes, routes = make_trips(
            net,
            self.netmap,
            self.work,
            seed,
            self.sim_cfg.warmup_s + self.sim_cfg.duration_s,
            self.sim_cfg.traffic,
            self.sim_cfg.car_follow_model,
            pedestrians=net_cfg.sidewalks,
            kind=net_cfg.kind,
        )
        rng = np.random.default_rng([int(seed), PARK_SEED_TAG])
        parking = choose_parking(self.netmap, self.sim_cfg.parked, rng)
        self.lanes = {ln.id: ln for ln in self.netmap.lanes}
        self._map_index()

        ls = self.ls = import_libsumo()
        import traci.constants as tc

        self.tc = tc
        args = _sumo_args(self.sim_cfg, seed, net, vtypes, routes, self.work, len(parking))
        ls.start([*args, "--collision.mingap-factor", "0"])
        self.started = True
        self.parked_ids: list[str] = []
        for i, (edge, lane, pos) in enumerate(parking):  # as riskmap.sim.simulate._run_sumo
            vid, rid = f"parked{i}", f"parked_route{i}"
            ls.route.add(rid, [edge])
            ls.vehicle.add(
                vid,
                rid,
                typeID=PARKED.id,
                depart="now",
                departLane=str(lane),
                departPos=f"{pos:.2f}",
                departSpeed="0",
            )
            ls.vehicle.setStop(vid, edge, pos=pos, laneIndex=lane, duration=1e6)
            self.parked_ids.append(vid)
        variables = [tc.VAR_POSITION, tc.VAR_ANGLE, tc.VAR_SPEED]
        self.j_veh, self.j_per = self.netmap.junction_ids[0], self.netmap.junction_ids[-1]
        ls.junction.subscribeContext(self.j_veh, tc.CMD_GET_VEHICLE_VARIABLE, 1e7, variables)
        ls.junction.subscribeContext(self.j_per, tc.CMD_GET_PERSON_VARIABLE, 1e7, variables)
        self.tracker = Tracker()
        self.tls_state: dict[str, str] = {}
        self.prev_tls_state: dict[str, str] = {}
        self.controlled_links = {
            tls: ls.trafficlight.getControlledLinks(tls) for tls in self.netmap.tls_ids
        }

        n_warm = round(cfg.warmup_s / DT)
        for k in range(n_warm):
            ls.simulationStep()
            if k >= n_warm - BUFFER:
                self._record()
        self.parked_boxes = self._parked()
        ego = self._select_ego()
        waited = 0
        while ego is None and waited < round(SELECT_WINDOW_S / DT):
            for _ in range(10):
                ls.simulationStep()
                self._record()
            waited += 10
            ego = self._select_ego()
        if ego is None:
            raise EpisodeSetupError(f"seed {seed}: no car approaching a traffic light")
        self._take_ego(ego)

    def _map_index(self) -> None:
        """Bounding boxes of lanes and crosswalks, stop lines as arrays (for cheap crops)."""
        nm = self.netmap
        self.lane_box = np.array(
            [[*ln.centerline.min(axis=0), *ln.centerline.max(axis=0)] for ln in nm.lanes]
        ).reshape(-1, 4)
        self.cross_box = np.array(
            [[*c.polygon.min(axis=0), *c.polygon.max(axis=0)] for c in nm.crosswalks]
        ).reshape(-1, 4)
        self.signals: list[SignalGroup] = nm.signals
        self.stop_a = np.array([g.stop_line[0] for g in nm.signals]).reshape(-1, 2)
        self.stop_b = np.array([g.stop_line[1] for g in nm.signals]).reshape(-1, 2)

    def _record(self) -> None:
        """Read the subscriptions and light states of the step just simulated."""
        ls, tc = self.ls, self.tc
        POS, ANG, SPD = tc.VAR_POSITION, tc.VAR_ANGLE, tc.VAR_SPEED
        recs: dict[str, tuple[float, float, float, float]] = {}
        persons: set[str] = set()
        parked = set(self.parked_ids)
        for j, is_person in ((self.j_veh, False), (self.j_per, True)):
            for oid, d in ls.junction.getContextSubscriptionResults(j).items():
                if oid in parked:
                    continue
                x, y = d[POS]
                if abs(x) > 1e7 or abs(y) > 1e7:
                    continue
                recs[oid] = (x, y, d[ANG], d[SPD])
                if is_person:
                    persons.add(oid)
        ego = getattr(self, "ego", None)
        if ego is not None and ego not in recs and ego in ls.vehicle.getIDList():
            # placed off every lane (moveToXY keeps it, the lane-based subscription drops it)
            x, y = ls.vehicle.getPosition(ego)
            recs[ego] = (x, y, ls.vehicle.getAngle(ego), ls.vehicle.getSpeed(ego))

        def describe(oid: str) -> tuple[float, float, int, str]:
            if oid in persons:
                p = ls.person
                return p.getLength(oid), p.getWidth(oid), PEDESTRIAN, p.getTypeID(oid)
            v = ls.vehicle
            kind = VCLASS_TYPE.get(v.getVehicleClass(oid), VEHICLE)
            return v.getLength(oid), v.getWidth(oid), kind, v.getTypeID(oid)

        self.tracker.push(dict(sorted(recs.items())), describe)
        self.prev_tls_state = self.tls_state
        self.tls_state = {t: ls.trafficlight.getRedYellowGreenState(t) for t in self.netmap.tls_ids}

    def _parked(self) -> list[StaticObstacle]:
        ls = self.ls
        alive = set(ls.vehicle.getIDList())
        rows = []
        for vid in self.parked_ids:
            if vid in alive:
                x, y = ls.vehicle.getPosition(vid)
                rows.append(
                    (
                        vid,
                        x,
                        y,
                        ls.vehicle.getAngle(vid),
                        ls.vehicle.getLength(vid),
                        ls.vehicle.getWidth(vid),
                    )
                )
        return _obstacles(SimpleNamespace(parked=rows))

    def _select_ego(self) -> str | None:
        ls, tr = self.ls, self.tracker
        parked = set(self.parked_ids)
        long_route = self.cfg.duration_s * 13.0 + 20.0
        cands: list[tuple[str, bool]] = []
        for v in sorted(ls.vehicle.getIDList()):
            if v in parked or ls.vehicle.getVehicleClass(v) != "passenger":
                continue
            if not ls.vehicle.getTypeID(v).startswith("car_"):
                continue
            lane = ls.vehicle.getLaneID(v)
            if not lane or lane.startswith(":") or lane not in self.lanes:
                continue
            s = tr.slot.get(v)
            if s is None or not tr.valid[s, -HISTORY:].all():
                continue
            tls = ls.vehicle.getNextTLS(v)
            if not tls or not TLS_MIN_M <= tls[0][2] <= TLS_MAX_M:
                continue
            route = ls.vehicle.getRoute(v)
            last_len = ls.lane.getLength(f"{route[-1]}_0")
            remaining = ls.vehicle.getDrivingDistance(v, route[-1], 0.0) + last_len
            if remaining < tls[0][2] + AFTER_TLS_M:
                continue
            cands.append((v, remaining >= long_route))
        if not cands:
            return None
        preferred = [v for v, ok in cands if ok] or [v for v, _ in cands]
        rng = np.random.default_rng([int(self.cfg.seed), EGO_SEED_TAG])
        return preferred[int(rng.integers(len(preferred)))]

    def _take_ego(self, ego: str) -> None:
        ls, r = self.ls, self.result
        self.ego = ego
        r.ego_id = ego
        r.ego_type = ls.vehicle.getTypeID(ego)
        self.ego_size = np.array([ls.vehicle.getLength(ego), ls.vehicle.getWidth(ego)])
        route = list(ls.vehicle.getRoute(ego))
        self.route_edges = route[ls.vehicle.getRouteIndex(ego) :]
        ids = lane_chain(self.lanes, self.route_edges, ls.vehicle.getLaneID(ego))
        self.chain = RouteChain.build(self.lanes, ids)
        self.route_lanes = RouteLanes.build(self.lanes, self.route_edges)
        self.edge_end = {
            _edge_of(lid): float(end)
            for lid, end in zip(self.chain.lane_ids, self.chain.lane_end, strict=True)
            if not lid.startswith(":")
        }
        self.blocked: dict[str, Lane] = {}
        self.off_route = False
        slot = self.tracker.slot[ego]
        states, valid = self.tracker.boxes(np.array([slot]), HISTORY)
        self.ego_hist = states[0].copy()  # (16, 5) box states, newest last
        self.ego_valid = valid[0].copy()
        s0, _ = self.chain.locate(self.ego_hist[-1, :2], 0.0, behind=0.0, ahead=self.chain.length)
        self.s_start = self.s_near = self.s_best = self.s_clean = s0
        signal_lanes = {g.lane_id for g in self.signals}
        goal = self.chain.length
        for lid, end in zip(self.chain.lane_ids, self.chain.lane_end, strict=True):
            if lid in signal_lanes and end > s0:
                goal = min(float(end) + GOAL_PAST_M, self.chain.length)
                break
        self.result.goal_m = max(goal - s0, 1.0)
        self.speeds: list[float] = [float(ls.vehicle.getSpeed(ego))]
        self.plan: NDArrayF64 | None = None
        self.plan_age = 0
        if self.cfg.driver != "sumo":
            ls.vehicle.setSpeedMode(ego, 0)
            ls.vehicle.setLaneChangeMode(ego, 0)

    # -- the request ------------------------------------------------------------------------
    def _scene(self) -> Scene:
        """A Scene of HISTORY past frames (the newest = now) and HINT_FRAMES route hints."""
        tr, cfg = self.tracker, self.cfg
        ego_xy = self.ego_hist[-1, :2]
        present = tr.present()
        ego_slot = tr.slot.get(self.ego)
        present = present[present != ego_slot] if ego_slot is not None else present
        d = np.linalg.norm(tr.front[present, -1] - ego_xy, axis=1)
        near = present[d <= cfg.radius_m + 15.0]
        a_states, a_valid = tr.boxes(near, HISTORY)
        K = HISTORY + HINT_FRAMES
        N = 1 + near.size
        states = np.zeros((N, K, 5))
        valid = np.zeros((N, K), dtype=bool)
        states[0, :HISTORY] = self.ego_hist
        valid[0, :HISTORY] = self.ego_valid
        states[1:, :HISTORY] = a_states
        valid[1:, :HISTORY] = a_valid
        speed = max(float(np.hypot(*self.ego_hist[-1, 3:5])), HINT_MIN_SPEED)
        hint_s = self.s_near + speed * DT * np.arange(1, HINT_FRAMES + 1)
        hint_s = hint_s[hint_s < self.chain.length]
        states[0, HISTORY : HISTORY + hint_s.size, :2] = self.chain.points_at(hint_s)
        valid[0, HISTORY : HISTORY + hint_s.size] = True
        sizes = np.concatenate([self.ego_size[None], tr.size[near]])
        types = np.concatenate([[VEHICLE], tr.kind[near]]).astype(np.int64)
        ids = [self.ego, *(str(tr.ids[s]) for s in near)]
        tracks = Tracks(ids, states, valid, sizes, types, ego_index=0)

        reach = cfg.radius_m + LANE_CROP_M
        lb = self.lane_box
        keep = (
            (lb[:, 0] <= ego_xy[0] + reach)
            & (lb[:, 2] >= ego_xy[0] - reach)
            & (lb[:, 1] <= ego_xy[1] + reach)
            & (lb[:, 3] >= ego_xy[1] - reach)
        )
        lanes = [self._lane_for_route(self.netmap.lanes[i]) for i in np.flatnonzero(keep)]
        cb, r5 = self.cross_box, cfg.radius_m + 5.0
        ck = (
            (cb[:, 0] <= ego_xy[0] + r5)
            & (cb[:, 2] >= ego_xy[0] - r5)
            & (cb[:, 1] <= ego_xy[1] + r5)
            & (cb[:, 3] >= ego_xy[1] - r5)
        )
        crosswalks = [self.netmap.crosswalks[i] for i in np.flatnonzero(ck)]
        lights = [
            TrafficLight(tl.id, tl.stop_line, np.full(K, int(tl.states[0])), tl.lane_id)
            for tl in self._lights_now(ego_xy, cfg.radius_m + 5.0)
        ]
        return Scene(
            scene_id=f"sumo-loop-{cfg.seed}",
            source="sumo",
            timestamps=np.round(np.arange(K) * DT, 6),
            tracks=tracks,
            map=SceneMap(
                lanes=lanes,
                crosswalks=crosswalks,
                traffic_lights=lights,
                static_obstacles=self.parked_boxes,
            ),
            dt=DT,
        )

    def _lane_for_route(self, lane: Lane) -> Lane:
        """``lane`` itself where it may carry a reference line along the route (see
        :class:`RouteLanes`; any lane while the ego is off its route), else a copy typed
        ``"bike"``, which :func:`riskmap.extract.extract_request` never takes for a route line
        (it still goes into ``map.lanes`` as context)."""
        lid = lane.id
        if self.off_route or lane.lane_type != "vehicle" or lid in self.route_lanes.following:
            return lane
        edge = self.route_lanes.diverging.get(lid)
        if edge is not None:
            end = self.edge_end.get(edge)
            if end is None or end - self.s_near > DIVERGE_ROOM_M:
                return lane
        out = self.blocked.get(lid)
        if out is None:
            out = self.blocked[lid] = replace(lane, lane_type="bike")
        return out

    def _lights_now(self, xy: NDArrayF64, radius: float) -> list[TrafficLight]:
        """Per-lane lights (states (1,)) of the signal groups within ``radius`` of ``xy``,
        assigned as riskmap.sim.simulate does (straight link first, else the strictest)."""
        if not self.signals:
            return []
        mid = 0.5 * (self.stop_a + self.stop_b)
        idx = np.flatnonzero(np.linalg.norm(mid - xy, axis=1) <= radius)
        groups = [self.signals[i] for i in idx]
        states = {g.tls_id: [self.tls_state[g.tls_id]] for g in groups}
        lights, _ = _lights(NetMap(signals=groups), SimpleNamespace(lights=states), 1)
        return lights

    def request(self, step: int) -> dict[str, Any]:
        """The plan-v1 request (map frame) at the current step."""
        doc = extract_request(
            self._scene(), HISTORY - 1, radius=self.cfg.radius_m, num_samples=self.cfg.samples
        )
        doc["request_id"] = f"sumo-{self.cfg.seed}/{step}"
        doc["options"]["return"] = "trajectory"
        return doc

    # -- control ------------------------------------------------------------------------------
    def _command(self, row: NDArrayF64) -> None:
        """Put the ego at trajectory row [t, x, y, yaw, v, a] (box centre) for the next step."""
        ls, ego = self.ls, self.ego
        _, x, y, yaw, v, _ = (float(c) for c in row)
        half = 0.5 * float(self.ego_size[0])
        fx, fy = x + half * math.cos(yaw), y + half * math.sin(yaw)
        angle = yaw_to_compass(yaw)
        try:
            ls.vehicle.moveToXY(ego, "", -1, fx, fy, angle=angle, keepRoute=3)
        except ls.TraCIException:
            self.result.move_errors += 1
            ls.vehicle.moveToXY(ego, "", -1, fx, fy, angle=angle, keepRoute=2)
        ls.vehicle.setSpeed(ego, max(v, 0.0))
        self.commanded = np.array([x, y, yaw, v * math.cos(yaw), v * math.sin(yaw)])
        self.commanded_speed = max(v, 0.0)

    def _next_row(self, client: Any, step: int, timing: dict[str, list[float]]) -> NDArrayF64:
        """Plan (or fall back) and return the trajectory row to execute next."""
        from clients.results import PlanClientError

        t0 = time.perf_counter()
        doc = self.request(step)
        t1 = time.perf_counter()
        timing["build"].append((t1 - t0) * 1e3)
        statuses = self.result.statuses
        try:
            res = client.plan(doc)
        except PlanClientError as exc:
            self.result.plan_errors += 1
            statuses["error"] = statuses.get("error", 0) + 1
            if self.verbose:
                print(f"  seed {self.cfg.seed} step {step}: plan failed: {exc}", file=sys.stderr)
            return self._fallback_row()
        timing["latency"].append((time.perf_counter() - t1) * 1e3)
        total = res.timing_ms.get("total")
        if total is not None:
            timing["server"].append(float(total))
        statuses[res.status] = statuses.get(res.status, 0) + 1
        if res.status == "fallback":
            for w in res.warnings or ["(no warning)"]:
                key = re.sub(r"[0-9]+(\.[0-9]+)?", "#", str(w))[:160]
                self.result.fallback_reasons[key] = self.result.fallback_reasons.get(key, 0) + 1
        self.plan = np.asarray(res.trajectory, dtype=np.float64)
        self.plan_age = 0
        return self.plan[0]

    def _blind_row(self) -> NDArrayF64:
        """The "blind" driver: BLIND_SPEED m/s along the lane chain, whatever is in the way."""
        s = self.s_near + BLIND_SPEED * DT
        a, b = self.chain.points_at(np.array([s, s + 0.5]))
        yaw = math.atan2(b[1] - a[1], b[0] - a[0])
        return np.array([DT, a[0], a[1], yaw, BLIND_SPEED, 0.0])

    def _fallback_row(self) -> NDArrayF64:
        """The previous plan one step further, or a 3 m/s^2 stop along the heading."""
        if self.plan is not None and self.plan_age + 1 < self.plan.shape[0]:
            self.plan_age += 1
            return self.plan[self.plan_age]
        x, y, yaw, vx, vy = self.ego_hist[-1]
        v0 = float(np.hypot(vx, vy))
        v1 = max(v0 - FALLBACK_DECEL * DT, 0.0)
        ds = 0.5 * (v0 + v1) * DT
        return np.array([DT, x + ds * np.cos(yaw), y + ds * np.sin(yaw), yaw, v1, -FALLBACK_DECEL])

    # -- checks -------------------------------------------------------------------------------
    def _ego_now(self) -> tuple[NDArrayF64, float] | None:
        """(box state [x, y, yaw, vx, vy], speed m/s) of the ego after the step (None: gone)."""
        s = self.tracker.slot.get(self.ego)
        if s is None or not self.tracker.valid[s, -1]:
            return None
        if self.cfg.driver != "sumo":
            return self.commanded, self.commanded_speed
        states, _ = self.tracker.boxes(np.array([s]), 1)
        return states[0, -1], float(self.tracker.speed[s, -1])

    def _check(self, t: float, before: NDArrayF64, after: NDArrayF64) -> None:
        """Collisions, light crossings and progress of the step that ended at ``t`` s."""
        r, ls, tr = self.result, self.ls, self.tracker
        hit = False
        for c in ls.simulation.getCollisions():
            if self.ego in (c.collider, c.victim):
                other = c.victim if c.collider == self.ego else c.collider
                pair = (c.collider, c.victim)
                if pair not in self.pairs:
                    self.pairs.add(pair)
                    r.collisions_sumo += 1
                    r.collision_events.append([round(t, 3), c.collider, c.victim, c.type])
                    if other not in r.collision_partners:
                        r.collision_partners.append(other)
                hit = True
        # box overlap against everything near
        ego_box = np.array([*after[:3], *self.ego_size])
        present = tr.present()
        ego_slot = tr.slot.get(self.ego)
        present = present[present != ego_slot] if ego_slot is not None else present
        d = np.linalg.norm(tr.front[present, -1] - after[:2], axis=1)
        near = present[d <= BOX_CHECK_M]
        boxes = [np.zeros((0, 5))]
        names: list[str] = []
        if near.size:
            st, _ = tr.boxes(near, 1)
            boxes.append(np.concatenate([st[:, 0, :3], tr.size[near]], axis=1))
            names += [str(tr.ids[s]) for s in near]
        for ob in self.parked_obs:
            boxes.append(ob[1][None])
            names.append(ob[0])
        all_boxes = np.concatenate(boxes)
        if all_boxes.shape[0]:
            over = boxes_overlap(ego_box[None], all_boxes)
            if over.any():
                r.collision_steps_box += 1
                hit = True
                for i in np.flatnonzero(over):
                    if names[i] not in r.collision_partners:
                        r.collision_partners.append(names[i])
        if hit and r.first_collision_s is None:
            r.first_collision_s = round(t, 3)
        r.collision = r.collision or hit

        # stop lines: the front bumper's step against every signalled lane's line
        half = 0.5 * float(self.ego_size[0])
        p = before[:2] + half * np.array([np.cos(before[2]), np.sin(before[2])])
        q = after[:2] + half * np.array([np.cos(after[2]), np.sin(after[2])])
        if self.signals and np.linalg.norm(q - p) > 1e-6:
            crossed, fwd = segment_crossings(p, q, self.stop_a, self.stop_b)
            for g in np.flatnonzero(crossed & (fwd > 0)):
                code = self._movement_state(self.signals[int(g)])
                r.stop_lines_crossed += 1
                name = ("red", "yellow", "green", "unknown")[code]
                r.light_events.append([round(t, 3), self.signals[int(g)].lane_id, name])
                if code == RED:
                    r.red_light_violations += 1
                elif code == YELLOW:
                    r.yellow_crossings += 1

        # progress along the chain
        if not ls.vehicle.getLaneID(self.ego):
            r.off_road_steps += 1
        s, dist = self.chain.locate(after[:2], self.s_near)
        self.off_route = dist > ON_ROUTE_M
        if not self.off_route:
            self.s_near = s
            self.s_best = max(self.s_best, s)
            if not r.collision:
                self.s_clean = self.s_best
        else:
            r.off_route_steps += 1

    def _movement_state(self, g: SignalGroup) -> int:
        """LIGHT_STATES code, when the step began, of the link the ego takes from lane ``g``."""
        state = self.prev_tls_state.get(g.tls_id, "")
        edge = _edge_of(g.lane_id)
        nxt = None
        if edge in self.route_edges:
            i = self.route_edges.index(edge)
            nxt = self.route_edges[i + 1] if i + 1 < len(self.route_edges) else None
        links = self.controlled_links.get(g.tls_id, [])
        codes = [
            int(_LIGHT_LUT[ord(state[i])])
            for i, lk in enumerate(links)
            if i < len(state)
            and any(a == g.lane_id and nxt is not None and _edge_of(b) == nxt for a, b, _ in lk)
        ]
        if codes:
            return max(codes)  # one movement; its links share a state
        lights, _ = _lights(NetMap(signals=[g]), SimpleNamespace(lights={g.tls_id: [state]}), 1)
        return int(lights[0].states[0]) if lights and state else UNKNOWN

    # -- the loop -------------------------------------------------------------------------------
    def run(self, verbose: bool = False) -> EpisodeResult:
        self.verbose = verbose
        t_start = time.perf_counter()
        self.started = False
        try:
            self._setup()
            self.result.setup_s = time.perf_counter() - t_start
            self.pairs: set[tuple[str, str]] = set()
            self.parked_obs = [(ob.id, _polygon_box(ob.polygon)) for ob in self.parked_boxes]
            self._loop()
        finally:
            if self.started:
                self.ls.close()
        self.result.wall_s = time.perf_counter() - t_start
        return self.result

    def _loop(self) -> None:
        cfg, ls, r = self.cfg, self.ls, self.result
        client = None
        if cfg.driver == "service":
            from clients.client import PlanClient

            client = PlanClient(
                cfg.url,
                encoding=cfg.encoding,  # type: ignore[arg-type]
                timeout=cfg.timeout_s,
                retries=cfg.retries,
                api_key=cfg.api_key,
                seed=cfg.seed,
            )
        timing: dict[str, list[float]] = {"build": [], "latency": [], "server": []}
        t0 = ls.simulation.getTime()
        try:
            for step in range(r.steps_planned):
                before = self.ego_hist[-1].copy()
                if client is not None:
                    self._command(self._next_row(client, step, timing))
                elif cfg.driver == "blind":
                    self._command(self._blind_row())
                ls.simulationStep()
                self._record()
                now = self._ego_now()
                if now is None:
                    r.ego_arrived = self.ego in ls.simulation.getArrivedIDList()
                    r.ego_lost = not r.ego_arrived
                    break
                after, speed = now
                self.ego_hist = np.concatenate([self.ego_hist[1:], after[None]])
                self.ego_valid = np.concatenate([self.ego_valid[1:], [True]])
                self.speeds.append(speed)
                r.steps = step + 1
                self._check(ls.simulation.getTime() - t0, before, after)
        finally:
            if client is not None:
                client.close()
        r.ran_all_steps = r.steps == r.steps_planned
        r.progress_m = float(max(self.s_best - self.s_start, 0.0))
        r.progress_before_collision_m = float(max(self.s_clean - self.s_start, 0.0))
        r.route_completion = float(min(r.progress_m / r.goal_m, 1.0))
        r.route_completed = r.route_completion >= 1.0 - 1e-9
        sp = np.asarray(self.speeds)
        r.mean_speed_mps = float(sp.mean())
        r.mean_abs_jerk, r.p95_abs_jerk, r.max_abs_jerk = _jerk_stats(sp)
        if client is not None:
            r.latencies_ms = [round(v, 3) for v in timing["latency"]]
            r.latency_ms_p50 = _percentile(timing["latency"], 50)
            r.latency_ms_p99 = _percentile(timing["latency"], 99)
            r.server_ms_p50 = _percentile(timing["server"], 50)
            r.request_build_ms_p50 = _percentile(timing["build"], 50)


def _polygon_box(poly: NDArrayF64) -> NDArrayF64:
    """[x, y, yaw, length, width] of a rectangle given as 4 corners (4, 2) in order."""
    centre = poly.mean(axis=0)
    e1, e2 = poly[1] - poly[0], poly[2] - poly[1]
    length, width = float(np.linalg.norm(e1)), float(np.linalg.norm(e2))
    yaw = math.atan2(e1[1], e1[0])
    if width > length:
        length, width, yaw = width, length, math.atan2(e2[1], e2[0])
    return np.array([centre[0], centre[1], yaw, length, width])


def run_episode(cfg: EpisodeConfig, verbose: bool = False) -> dict[str, Any]:
    """Run one episode in this process (libsumo: once per process) and return its metrics
    dict (:data:`EPISODE_KEYS`), or ``{"seed", "driver", "error"}`` where it could not start."""
    with tempfile.TemporaryDirectory(prefix=f"sumo-loop-{cfg.seed}-") as tmp:
        work = Path(cfg.workdir) / f"seed-{cfg.seed:05d}" if cfg.workdir else Path(tmp)
        work.mkdir(parents=True, exist_ok=True)
        try:
            return _Episode(cfg, work).run(verbose).as_dict()
        except (SimError, SceneError, EpisodeSetupError) as exc:
            return {"seed": cfg.seed, "driver": cfg.driver, "error": f"{type(exc).__name__}: {exc}"}


def run_episodes(
    configs: Sequence[EpisodeConfig],
    processes: int = 1,
    progress: Callable[[dict[str, Any]], None] | None = None,
    verbose: bool = False,
) -> list[dict[str, Any]]:
    """Run episodes, each in a fresh spawned process (``processes`` at once); results in the
    order of ``configs``. ``progress`` is called with each result as it arrives."""
    if not configs:
        return []
    ctx = mp.get_context("spawn")
    out: dict[int, dict[str, Any]] = {}
    with ProcessPoolExecutor(
        max_workers=max(1, processes), mp_context=ctx, max_tasks_per_child=1
    ) as pool:
        futures = {pool.submit(run_episode, c, verbose): i for i, c in enumerate(configs)}
        for fut in as_completed(list(futures)):
            i = futures[fut]
            try:
                res = fut.result()
            except Exception as exc:  # a crashed worker: report it, keep the others
                res = {
                    "seed": configs[i].seed,
                    "driver": configs[i].driver,
                    "error": f"{type(exc).__name__}: {exc}",
                }
            out[i] = res
            if progress is not None:
                progress(res)
    return [out[i] for i in range(len(configs))]


# ---------------------------------------------------------------------------------------------
# Aggregates
# ---------------------------------------------------------------------------------------------
def summarize(results: Sequence[dict[str, Any]]) -> dict[str, Any]:
    """Aggregate episodes (those with an ``error`` are counted, not included).

    Returns episodes, errors, collision_episodes_pct (SUMO's report or the box check),
    sumo_collision_episodes_pct, box_collision_episodes_pct, red_light_violations (total),
    red_light_episodes, yellow_crossings, progress_m_mean, route_completion_mean (fraction),
    route_completed_pct, mean_abs_jerk (mean of episodes), p95_abs_jerk (mean), max_abs_jerk
    (max), latency_ms_p50 / p99 (over every plan), server_ms_p50, request_build_ms_p50
    (median of episodes), statuses (totals), fallback_pct (of plans), ran_all_steps_pct.
    """
    ok = [r for r in results if "error" not in r]
    n = len(ok)
    out: dict[str, Any] = {"episodes": n, "errors": len(results) - n}
    if not n:
        return out

    def pct(flags: Iterable[bool]) -> float:
        return 100.0 * sum(bool(f) for f in flags) / n

    lat = [v for r in ok for v in r.get("latencies_ms") or []]
    statuses: dict[str, int] = {}
    for r in ok:
        for k, v in (r.get("statuses") or {}).items():
            statuses[k] = statuses.get(k, 0) + int(v)
    plans = sum(statuses.values())
    server = [r["server_ms_p50"] for r in ok if r.get("server_ms_p50") is not None]
    build = [r["request_build_ms_p50"] for r in ok if r.get("request_build_ms_p50") is not None]
    out.update(
        collision_episodes_pct=pct(r["collision"] for r in ok),
        sumo_collision_episodes_pct=pct(r["collisions_sumo"] > 0 for r in ok),
        box_collision_episodes_pct=pct(r["collision_steps_box"] > 0 for r in ok),
        red_light_violations=int(sum(r["red_light_violations"] for r in ok)),
        red_light_episodes=int(sum(r["red_light_violations"] > 0 for r in ok)),
        yellow_crossings=int(sum(r["yellow_crossings"] for r in ok)),
        progress_m_mean=float(np.mean([r["progress_m"] for r in ok])),
        route_completion_mean=float(np.mean([r["route_completion"] for r in ok])),
        route_completed_pct=pct(r["route_completed"] for r in ok),
        mean_abs_jerk=float(np.mean([r["mean_abs_jerk"] for r in ok])),
        p95_abs_jerk=float(np.mean([r["p95_abs_jerk"] for r in ok])),
        max_abs_jerk=float(np.max([r["max_abs_jerk"] for r in ok])),
        mean_speed_mps=float(np.mean([r["mean_speed_mps"] for r in ok])),
        latency_ms_p50=_percentile(lat, 50),
        latency_ms_p99=_percentile(lat, 99),
        server_ms_p50=float(np.median(server)) if server else None,
        request_build_ms_p50=float(np.median(build)) if build else None,
        statuses=statuses,
        fallback_pct=100.0 * statuses.get("fallback", 0) / plans if plans else None,
        plan_errors=int(sum(r.get("plan_errors", 0) for r in ok)),
        ran_all_steps_pct=pct(r["ran_all_steps"] for r in ok),
    )
    return out


def progress_ratio(
    results: Sequence[dict[str, Any]], reference: Sequence[dict[str, Any]]
) -> dict[str, Any]:
    """Progress against the reference driver on the seeds both completed.

    Returns ``episodes`` (common seeds), ``progress_vs_reference_pct`` (total progress over the
    reference's total, %), ``median_episode_pct`` (median of per-episode ratios where the
    reference made at least 5 m) and ``route_completion_vs_reference_pct``.
    """
    ref = {r["seed"]: r for r in reference if "error" not in r}
    pairs = [(r, ref[r["seed"]]) for r in results if "error" not in r and r["seed"] in ref]
    if not pairs:
        return {"episodes": 0}
    mine = np.array([a["progress_m"] for a, _ in pairs])
    theirs = np.array([b["progress_m"] for _, b in pairs])
    comp_a = np.array([a["route_completion"] for a, _ in pairs])
    comp_b = np.array([b["route_completion"] for _, b in pairs])
    per = mine[theirs >= 5.0] / theirs[theirs >= 5.0]
    return {
        "episodes": len(pairs),
        "progress_vs_reference_pct": float(100.0 * mine.sum() / max(theirs.sum(), 1e-9)),
        "median_episode_pct": float(100.0 * np.median(per)) if per.size else None,
        "route_completion_vs_reference_pct": float(100.0 * comp_a.sum() / max(comp_b.sum(), 1e-9)),
    }


def _fmt(v: Any, spec: str = ".1f") -> str:
    if v is None:
        return "-"
    if isinstance(v, float) and not math.isfinite(v):
        return "-"
    return format(v, spec)


TABLE_HEADER = (
    f"{'driver':<24} {'eps':>4} {'coll.%':>7} {'(sumo/box)':>11} {'red':>4} {'prog.m':>7} "
    f"{'vs SUMO%':>8} {'route%':>7} {'done%':>6} {'jerk':>6} {'jerk max':>8} "
    f"{'p50 ms':>7} {'p99 ms':>7} {'fallb.%':>7}"
)


def table_row(name: str, s: dict[str, Any], ratio: dict[str, Any] | None = None) -> str:
    """One line of the closed-loop table (see :data:`TABLE_HEADER`)."""
    if not s.get("episodes"):
        return f"{name:<24} {0:>4}  (no episode ran; {s.get('errors', 0)} errors)"
    vs = (ratio or {}).get("progress_vs_reference_pct")
    both = (
        f"{_fmt(s['sumo_collision_episodes_pct'], '.0f')}/"
        f"{_fmt(s['box_collision_episodes_pct'], '.0f')}"
    )
    return (
        f"{name:<24} {s['episodes']:>4} {_fmt(s['collision_episodes_pct']):>7} {both:>11} "
        f"{s['red_light_violations']:>4} {_fmt(s['progress_m_mean']):>7} {_fmt(vs):>8} "
        f"{_fmt(100.0 * s['route_completion_mean']):>7} {_fmt(s['route_completed_pct'], '.0f'):>6} "
        f"{_fmt(s['mean_abs_jerk'], '.2f'):>6} {_fmt(s['max_abs_jerk']):>8} "
        f"{_fmt(s['latency_ms_p50']):>7} {_fmt(s['latency_ms_p99']):>7} "
        f"{_fmt(s['fallback_pct']):>7}"
    )


def episode_line(r: dict[str, Any]) -> str:
    """A one-line account of one episode."""
    if "error" in r:
        return f"seed {r['seed']:>5} {r['driver']:<7} skipped: {r['error']}"
    lat = f" p50 {_fmt(r['latency_ms_p50'])} ms" if r.get("latency_ms_p50") is not None else ""
    coll = f" COLLISION({','.join(r['collision_partners'])})" if r["collision"] else ""
    red = f" RED x{r['red_light_violations']}" if r["red_light_violations"] else ""
    return (
        f"seed {r['seed']:>5} {r['driver']:<7} ego {r['ego_id']:<6} steps {r['steps']:>4}/"
        f"{r['steps_planned']} progress {r['progress_m']:6.1f} m of {r['goal_m']:6.1f} "
        f"v {r['mean_speed_mps']:4.1f} m/s jerk {r['mean_abs_jerk']:5.2f}{lat}{coll}{red} "
        f"({r['wall_s']:.0f} s)"
    )


# ---------------------------------------------------------------------------------------------
# Command line
# ---------------------------------------------------------------------------------------------
def _seed_list(text: str) -> list[int]:
    try:
        return [int(s) for s in text.split(",") if s.strip()]
    except ValueError:
        msg = f"--seeds takes integers separated by commas: {text!r}"
        raise argparse.ArgumentTypeError(msg) from None


def add_arguments(p: argparse.ArgumentParser) -> None:
    """The arguments of ``riskmap-client sumo`` (and ``python -m clients.sumo_loop``)."""
    p.add_argument("--url", default=DEFAULT_URL, help=f"the service (default {DEFAULT_URL})")
    p.add_argument("--encoding", choices=("msgpack", "json"), default="msgpack")
    p.add_argument("--timeout", type=float, default=10.0, help="seconds per attempt (10)")
    p.add_argument("--retries", type=int, default=2, help="retries per plan on 503/errors (2)")
    p.add_argument(
        "--api-key",
        default=os.environ.get("RISKMAP_API_KEY") or None,
        help="sent as X-API-Key (default: $RISKMAP_API_KEY)",
    )
    p.add_argument("--driver", choices=DRIVERS, default="service", help="who drives the ego")
    p.add_argument("--episodes", type=int, default=5, help="episodes (5)")
    p.add_argument(
        "--seed",
        type=int,
        default=0,
        help="first network seed: episodes take the test-split seeds (s %% 10 == 9) from here",
    )
    p.add_argument(
        "--seeds", type=_seed_list, default=None, help="explicit network seeds, e.g. 9,19,29"
    )
    p.add_argument("--duration", type=float, default=20.0, help="controlled seconds (20)")
    p.add_argument("--samples", type=int, default=100, help="options.num_samples (100)")
    p.add_argument("--warmup", type=float, default=60.0, help="SUMO warm-up seconds (60)")
    p.add_argument("--radius", type=float, default=60.0, help="request radius, m (60)")
    p.add_argument("--processes", type=int, default=1, help="episodes at once (1)")
    p.add_argument(
        "--reference",
        action="store_true",
        help="also run SUMO's own driver on the same episodes and report progress against it",
    )
    p.add_argument("--workdir", default=None, help="keep each episode's SUMO files here")
    p.add_argument("--json", metavar="OUT", help="write every episode and the summary ('-')")
    p.add_argument("-v", "--verbose", action="store_true", help="print failed plans")


def add_subparser(subparsers: Any) -> argparse.ArgumentParser:
    """Add the ``sumo`` subcommand to a ``riskmap-client`` subparsers object; its ``func``
    default is :func:`run`."""
    p = subparsers.add_parser(
        "sumo",
        help="closed-loop driving in SUMO through the service",
        description="Closed loop: each 0.1 s the ego's request is built from SUMO's state, "
        "planned by the service and executed in SUMO (docs/closed_loop.md).",
    )
    add_arguments(p)
    p.set_defaults(func=run)
    return p


def configs_from_args(args: argparse.Namespace, driver: str | None = None) -> list[EpisodeConfig]:
    """The episodes ``args`` ask for (``driver`` overrides ``args.driver``)."""
    seeds = args.seeds if args.seeds else episode_seeds(args.seed, args.episodes)
    return [
        EpisodeConfig(
            seed=s,
            driver=driver or args.driver,
            duration_s=args.duration,
            url=args.url,
            encoding=args.encoding,
            timeout_s=args.timeout,
            retries=args.retries,
            api_key=args.api_key,
            samples=args.samples,
            warmup_s=args.warmup,
            radius_m=args.radius,
            workdir=args.workdir,
        )
        for s in seeds
    ]


def check_service(url: str, timeout: float = 30.0, api_key: str | None = None) -> dict[str, Any]:
    """Wait until the service answers ``/readyz``; returns ``/v1/model`` (raises
    ``clients.results.PlanClientError`` when it is not ready in ``timeout`` s)."""
    from clients.client import PlanClient

    with PlanClient(url, retries=1, timeout=5.0, api_key=api_key) as c:
        c.wait_ready(timeout=timeout)
        return c.model()


def machine() -> dict[str, Any]:
    """The machine the numbers come from."""
    return {
        "platform": platform.platform(),
        "python": platform.python_version(),
        "cpus": os.cpu_count(),
        "processor": platform.processor() or platform.machine(),
    }


def run(args: argparse.Namespace) -> int:
    """``riskmap-client sumo``: run the episodes, print each and the summary; exit status."""
    if args.episodes < 1 and not args.seeds:
        print("riskmap-client sumo: error: --episodes must be >= 1", file=sys.stderr)
        return 2
    try:
        configs = configs_from_args(args)
    except ValueError as exc:
        print(f"riskmap-client sumo: error: {exc}", file=sys.stderr)
        return 2
    text = sys.stderr if args.json == "-" else sys.stdout
    model: dict[str, Any] | None = None
    if args.driver == "service":
        from clients.results import PlanClientError

        try:
            model = check_service(args.url, api_key=args.api_key)
        except PlanClientError as exc:
            print(f"riskmap-client sumo: error: {exc}", file=sys.stderr)
            return 1
        name = (model.get("model") or model).get("name", "?") if isinstance(model, dict) else "?"
        print(f"service {args.url}: model {name} ({model.get('kind', '?')})", file=text)

    def show(r: dict[str, Any]) -> None:
        print(episode_line(r), file=text, flush=True)

    t0 = time.perf_counter()
    results = run_episodes(configs, args.processes, progress=show, verbose=args.verbose)
    reference: list[dict[str, Any]] = []
    if args.reference and args.driver != "sumo":
        reference = run_episodes(
            configs_from_args(args, driver="sumo"), args.processes, progress=show
        )
    summary = summarize(results)
    ratio = progress_ratio(results, reference) if reference else None
    print(TABLE_HEADER, file=text)
    print(table_row(args.driver, summary, ratio), file=text)
    if reference:
        print(table_row("sumo (reference)", summarize(reference), None), file=text)
    doc = {
        "command": " ".join(sys.argv),
        "created": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
        "wall_s": time.perf_counter() - t0,
        "machine": machine(),
        "model": model,
        "config": {k: v for k, v in vars(args).items() if k not in ("func", "api_key")},
        "episodes": results,
        "summary": summary,
        "reference": {"episodes": reference, "summary": summarize(reference)}
        if reference
        else None,
        "progress_vs_reference": ratio,
    }
    if args.json:
        body = json.dumps(doc, indent=1, default=str)
        if args.json == "-":
            sys.stdout.write(body + "\n")
        else:
            Path(args.json).parent.mkdir(parents=True, exist_ok=True)
            Path(args.json).write_text(body + "\n")
    return 0 if summary.get("episodes") else 1


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m clients.sumo_loop",
        description="Closed-loop driving in SUMO through the planning service.",
    )
    add_arguments(p)
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return run(args)
    except KeyboardInterrupt:
        return 130


__all__ = [
    "DRIVERS",
    "EPISODE_KEYS",
    "TABLE_HEADER",
    "EpisodeConfig",
    "EpisodeResult",
    "EpisodeSetupError",
    "RouteChain",
    "Tracker",
    "add_arguments",
    "add_subparser",
    "check_service",
    "configs_from_args",
    "episode_line",
    "episode_seeds",
    "lane_chain",
    "machine",
    "progress_ratio",
    "run",
    "run_episode",
    "run_episodes",
    "segment_crossings",
    "summarize",
    "table_row",
    "yaw_to_compass",
]


if __name__ == "__main__":
    sys.exit(main())
