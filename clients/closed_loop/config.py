"""Constants, the episode configuration and its metrics (``clients.closed_loop``)."""

from __future__ import annotations

from dataclasses import asdict, dataclass, field, fields
from typing import Any

from riskmap.contract import MAX_HISTORY_ROWS
from riskmap.sim.kinds import KINDS

DEFAULT_URL = "http://127.0.0.1:8000"
DRIVERS: tuple[str, ...] = ("service", "sumo", "blind", "halt")
BLIND_SPEED = 8.0  # m/s: the "blind" driver's constant speed along the lane chain
HISTORY = MAX_HISTORY_ROWS  # frames of history in a request (1.5 s), the contract's
BUFFER = 40  # frames kept per object (4 s): the path behind the front for the box rear
HINT_FRAMES = 60  # future frames of the ego in the request's Scene: the route ahead
HINT_MIN_SPEED = 10.0  # m/s: the hint points are spaced at least this fast (>= 60 m ahead)
LANE_CROP_M = 120.0  # m beyond the radius: lanes kept for the route lines' successors
DIVERGE_ROOM_M = 60.0  # m: a lane leaving the route is a reference line while its end is further
TLS_MIN_M, TLS_MAX_M = 20.0, 150.0  # m: the ego's next traffic light is this far ahead
EGO_CANDIDATES = 24  # cars whose routes are drawn before the best one is taken
EGO_ENOUGH = 4  # ... or fewer, once this many offer a route of tier 0
ON_ROUTE_M = 6.5  # m: farther from the lane chain counts as off the route (two lanes over)
IN_LANE_M = 2.0  # m: ... unless this near the centreline of another lane of the route's edges
BOX_CHECK_M = 20.0  # m: objects whose front is this close to the ego's are box-checked
SELECT_WINDOW_S = 30.0  # s after the warm-up within which an ego must be found
FALLBACK_DECEL = 3.0  # m/s^2: braking without any plan
EGO_SEED_TAG = 0x65676F  # "ego"
PARK_SEED_TAG = 0x7061726B  # "park", as riskmap.sim.simulate draws the parked cars
NOISE_SEED_TAG = 0x6E6F6973  # "nois": the estimation noise
DEFAULT_DURATION_S = 40.0
DEFAULT_LIVE_PORT = 8765  # the Foxglove WebSocket port of --live (clients.recording's default)
# standstill with a free path (clients.closed_loop.checks)
STANDSTILL_MPS = 0.2  # m/s: slower is standing still
STUCK_S = 10.0  # s: a longer stretch at standstill with a free path is "stuck"
FREE_AHEAD_M = 25.0  # m of route ahead of the front bumper that must be clear
FREE_MARGIN_M = 0.5  # m beside the ego's half width: the corridor's half width
FREE_PREDICT_S = (0.0, 1.0, 2.0, 3.0)  # s: agents at constant velocity must stay out this long
FREE_LIGHT_M = 50.0  # m: a red or yellow stop line this close ahead explains a stop


class EpisodeSetupError(RuntimeError):
    """An episode could not start (network, traffic, or no suitable ego): it is skipped."""


# ---------------------------------------------------------------------------------------------
# Configuration and results
# ---------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class EpisodeConfig:
    """One episode (seconds, metres).

    Attributes:
        seed: the episode's seed (the network's, SUMO's, the traffic's, the ego and route draw's
            and the noise's); for ``kind="generated"`` a test-split network seed unless the
            caller knows better.
        kind: the scenario kind (:data:`riskmap.sim.kinds.KINDS`).
        driver: ``"service"`` (plans from ``url``), ``"sumo"`` (SUMO's own driver) or
            ``"blind"`` (a check of the checks: the ego follows its lane chain at a constant
            8 m/s, blind to lights and traffic) or ``"halt"`` (a check of the standstill
            metric: the ego brakes to a standstill and stays).
        duration_s: controlled time; ``round(duration_s / 0.1)`` steps.
        speed_from_positions, position_noise_m, speed_noise_mps: what the planner is told about
            the ego (:class:`clients.closed_loop.estimation.Estimation`); the executed motion
            is the plan's whatever they are.
        draw_failures: a folder: each failure (collision, red light, stuck) is drawn there as a
            PNG of the moment before it (None: nothing drawn).
        url, encoding, timeout_s, retries, api_key: the service and the client's settings.
        samples: ``options.num_samples`` of every request.
        warmup_s: SUMO traffic before the ego is chosen.
        radius_m: agents, lanes, crosswalks, lights and obstacles within this of the ego go into
            each request.
        workdir: build each world (network and trips) once into ``workdir/<kind>-<seed>-<end>/``
            and reuse it for every later episode of the same kind, seed and length (None: a
            temporary folder per episode).
        record: a folder: every step is recorded for Foxglove into
            ``record/<kind>-<seed>-<driver>-<exact|lag>.mcap``
            (:mod:`clients.closed_loop.recording`; None: no file).
        live, live_host, live_port: also serve the steps live over the Foxglove WebSocket
            protocol (one server per episode, at ``live_host:live_port``).
    """

    seed: int
    driver: str = "service"
    duration_s: float = DEFAULT_DURATION_S
    kind: str = "generated"
    speed_from_positions: bool = False
    position_noise_m: float = 0.0
    speed_noise_mps: float = 0.0
    draw_failures: str | None = None
    url: str = DEFAULT_URL
    encoding: str = "msgpack"
    timeout_s: float = 10.0
    retries: int = 2
    api_key: str | None = None
    samples: int = 100
    warmup_s: float = 60.0
    radius_m: float = 60.0
    workdir: str | None = None
    record: str | None = None
    live: bool = False
    live_host: str = "127.0.0.1"
    live_port: int = DEFAULT_LIVE_PORT

    def __post_init__(self) -> None:
        if self.driver not in DRIVERS:
            raise ValueError(f"driver must be one of {DRIVERS}, got {self.driver!r}")
        if not 0.0 < self.duration_s <= 600.0:
            raise ValueError(f"duration_s must be in (0, 600], got {self.duration_s}")
        if self.warmup_s < 5.0:
            raise ValueError(f"warmup_s must be >= 5 s, got {self.warmup_s}")
        if self.kind not in KINDS:
            raise ValueError(f"kind must be one of {KINDS}, got {self.kind!r}")
        if not (0.0 <= self.position_noise_m <= 5.0 and 0.0 <= self.speed_noise_mps <= 5.0):
            raise ValueError(
                "position_noise_m and speed_noise_mps must be in [0, 5], got "
                f"{self.position_noise_m}, {self.speed_noise_mps}"
            )

    @property
    def recording(self) -> bool:
        """Whether the episode's steps are recorded (a file, the live view or both)."""
        return self.record is not None or self.live

    @property
    def lagged(self) -> bool:
        """Whether the planner is told anything but the exact executed state."""
        return self.speed_from_positions or self.position_noise_m > 0 or self.speed_noise_mps > 0

    @property
    def estimation(self) -> dict[str, Any]:
        return {
            "speed_from_positions": self.speed_from_positions,
            "position_noise_m": self.position_noise_m,
            "speed_noise_mps": self.speed_noise_mps,
        }


@dataclass
class EpisodeResult:
    """The metrics of one episode (all in SUMO's network frame; m, s, m/s, m/s^3, ms).

    Attributes:
        seed, kind, driver, ego_id, ego_type: the episode, its scenario kind, who drove, the ego
            vehicle and its vType; ``world`` names the network (``generated/grid``,
            ``city/ingolstadt``, ...), ``model`` the service's model (its first answer's
            ``model.name``), ``estimation`` what the planner was told (see
            :class:`EpisodeConfig`).
        steps, steps_planned: 0.1 s steps run and asked for; ``ran_all_steps`` when equal.
        ego_arrived: the ego reached the end of its route and SUMO removed it (the episode ended);
            ``ego_lost``: it disappeared otherwise (e.g. SUMO could not place it).
        collision: SUMO reported a collision of the ego, or the ego box overlapped another box.
        collisions_sumo: distinct (collider, victim) pairs SUMO reported with the ego.
        collision_steps_box: steps at which the ego box overlapped any other box.
        first_collision_s: time of the first collision of either kind (None: none).
        collision_partners: ids of what the ego touched (either check).
        collision_events: ``[t, collider, victim, kind, gap]`` of each pair SUMO reported (the
            collider is the follower in a rear-end collision; ``gap``: m between the two boxes
            then, 0 where they overlap, None where the other was not within ``BOX_CHECK_M``).
        red_light_violations: stop lines the ego's front crossed while its movement had red.
        yellow_crossings: the same on yellow (not a violation).
        stop_lines_crossed: signalled stop lines crossed in all.
        light_events: ``[t, lane id, state, speed m/s]`` of every crossing.
        progress_m: distance along the route's lane chain made good (while within 6.5 m of it,
            or 2 m of the centreline of any lane of the route's edges).
        goal_m: distance along the lane chain from the start to the route's end.
        route_completion: ``min(progress_m / goal_m, 1)``; ``route_completed`` when it is 1.
        route_m, route_junctions, route_signals, route_turns: the drawn route
            (:mod:`clients.closed_loop.routes`): its length from the ego, the junctions (3+ arms)
            and signalised crossings on it, the turn at each junction;
            ``route_target`` ``{"turn", "signals"}`` what was asked for and ``route_tier`` how
            well the route meets it (0: fully).
        parked_near_route: parked cars within 3 m of the route's lane chain.
        standstill_free_s: time at standstill (< 0.2 m/s) with a free path
            (:mod:`clients.closed_loop.checks`); ``stuck_longest_s`` its longest stretch,
            ``stuck`` whether that exceeded 10 s, ``stuck_events`` ``[t start, seconds, x, y]``
            of every stretch over 10 s.
        failure_drawings: the PNGs drawn (``draw_failures``).
        progress_before_collision_m: the same up to the first collision.
        off_route_steps: steps with the ego more than 6.5 m from the lane chain and 2 m from
            every lane of the route's edges;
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
        recording: the MCAP file written (``record``; None: none); ``recorded_cycles`` the
            steps recorded (file or live view); ``record_ms_p50`` the recorder's time per step.
    """

    seed: int
    driver: str
    kind: str = "generated"
    world: str = ""
    model: str = ""
    estimation: dict[str, Any] = field(default_factory=dict)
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
    route_m: float = 0.0
    route_junctions: int = 0
    route_signals: int = 0
    route_turns: list[str] = field(default_factory=list)
    route_target: dict[str, Any] = field(default_factory=dict)
    route_tier: int = 0
    parked_near_route: int = 0
    standstill_free_s: float = 0.0
    stuck_longest_s: float = 0.0
    stuck: bool = False
    stuck_events: list[list[float]] = field(default_factory=list)
    failure_drawings: list[str] = field(default_factory=list)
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
    recording: str | None = None
    recorded_cycles: int = 0
    record_ms_p50: float | None = None

    def as_dict(self) -> dict[str, Any]:
        return asdict(self)


EPISODE_KEYS: tuple[str, ...] = tuple(f.name for f in fields(EpisodeResult))
"""Keys of every successful episode's metrics dict: the fields of :class:`EpisodeResult`."""


def episode_seeds(first: int, n: int, kind: str = "generated") -> list[int]:
    """The seeds of ``n`` episodes from ``first``: for ``generated`` the first ``n`` test-split
    network seeds (``s % 10 == 9``) at or above ``first``, for the other kinds (networks the
    training data never had) ``first, first + 1, ...``."""
    if kind != "generated":
        return [int(first) + i for i in range(int(n))]
    start = int(first) + (9 - int(first) % 10) % 10
    return [start + 10 * i for i in range(int(n))]


def route_ordinal(seed: int, kind: str) -> int:
    """The episode's place in the turn mix (:func:`clients.closed_loop.routes.route_target`):
    consecutive episodes of :func:`episode_seeds` get consecutive ordinals."""
    return int(seed) // 10 if kind == "generated" else int(seed)
