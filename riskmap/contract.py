"""The plan-v1 wire contract as typed models (``../shared/api/plan-v1.md``, ``docs/api.md``).

The same models serve the service (request validation and the OpenAPI schema), the clients
(typed results) and the command line. Units: metres, seconds, radians, m/s, m/s^2; yaw is
counter-clockwise from +x; every coordinate of a request is in one metric map frame chosen by the
client. State rows are ``[t, x, y, yaw, vx, vy]`` with ``t`` in seconds relative to now.

Validation is strict: rows have exactly their columns, numbers are finite and within physical
bounds (``COORD_LIMIT_M`` ... ``VELOCITY_LIMIT_MPS``), ``t`` strictly increases, enum values are
known, and unknown fields are rejected (a typo is an error, not a
silently ignored option). Every failure is reported with its location in the document.

Every list is bounded (``MAX_AGENTS``, ``MAX_ROUTES``, ``MAX_MAP_ELEMENTS``,
``MAX_POLYLINE_POINTS``, ``MAX_HISTORY_ROWS``) and so is every string, so that the schema says how
large a request can be and an oversize list fails before its items are validated. The service
decodes bodies straight into these constraints (:mod:`riskmap.wire`); :func:`parse_request`
validates an already decoded document.
"""

from __future__ import annotations

from enum import StrEnum
from typing import Annotated, Any, Literal

from pydantic import (
    BaseModel,
    ConfigDict,
    Field,
    ValidationError,
    field_validator,
    model_validator,
)

from riskmap.errors import FieldIssue, RequestError

# ---------------------------------------------------------------------------------------------
# Constants of the contract
# ---------------------------------------------------------------------------------------------
API_VERSION = "v1"
MAX_HISTORY_ROWS = 16
TRAJECTORY_STEPS = 30
DT = 0.1
EGO_T0_TOLERANCE = 1e-3  # s: the last ego row must have |t| <= this
AGENT_T_TOLERANCE = 1e-6  # s: agent rows must have t <= this
MIN_SAMPLES, MAX_SAMPLES = 10, 2500

# Sizes of the lists of a request (a longer list is a 422 at the list, before its items are read).
# The service keeps the nearest ``max_agents`` / ``max_polylines`` of what a request lists
# (settings, 128 / 256 by default); these are the hard bounds above them.
MAX_AGENTS = 1024  # agents listed
MAX_ROUTES = 8  # reference lines (each gets its own lattice, so the count multiplies the work)
MAX_MAP_ELEMENTS = 1024  # per list of map.lanes / crosswalks / traffic_lights / static_obstacles
MAX_POLYLINE_POINTS = 2000  # points of one centreline or polygon
MAX_ID_CHARS = 128
MAX_REQUEST_ID_CHARS = 256

# Magnitude bounds of every number in a request: finite is not enough, a coordinate of 1e300
# (or a 1e7 m long route) is no place a vehicle drives and would overflow the geometry or ask
# for gigabytes of resampled points; such a request is a 422 naming the field.
COORD_LIMIT_M = 1e7  # |x|, |y| in the map frame (UTM-sized frames fit)
TIME_LIMIT_S = 3600.0  # |t| of a state row
YAW_LIMIT_RAD = 1e4  # |yaw| (unwrapped headings are accepted)
VELOCITY_LIMIT_MPS = 150.0  # |vx|, |vy|
POLYLINE_LENGTH_LIMIT_M = 5000.0  # arc length of one route centreline (checked with the context)

Coordinate = Annotated[float, Field(ge=-COORD_LIMIT_M, le=COORD_LIMIT_M)]
Time = Annotated[float, Field(ge=-TIME_LIMIT_S, le=TIME_LIMIT_S)]
Yaw = Annotated[float, Field(ge=-YAW_LIMIT_RAD, le=YAW_LIMIT_RAD)]
Velocity = Annotated[float, Field(ge=-VELOCITY_LIMIT_MPS, le=VELOCITY_LIMIT_MPS)]
StateRow = tuple[Time, Coordinate, Coordinate, Yaw, Velocity, Velocity]
# the t column of ego rows (the last is t == 0) and agent rows (t <= 0) bounded in the schema too
EgoTime = Annotated[float, Field(ge=-TIME_LIMIT_S, le=1e-3)]
AgentTime = Annotated[float, Field(ge=-TIME_LIMIT_S, le=1e-6)]
EgoRow = tuple[EgoTime, Coordinate, Coordinate, Yaw, Velocity, Velocity]
AgentRow = tuple[AgentTime, Coordinate, Coordinate, Yaw, Velocity, Velocity]
Id = Annotated[str, Field(min_length=1, max_length=MAX_ID_CHARS)]
Point = tuple[Coordinate, Coordinate]
PositiveLength = Annotated[float, Field(gt=0.0, le=30.0)]


class AgentType(StrEnum):
    vehicle = "vehicle"
    pedestrian = "pedestrian"
    cyclist = "cyclist"
    unknown = "unknown"


class LightState(StrEnum):
    red = "red"
    yellow = "yellow"
    green = "green"
    unknown = "unknown"


AGENT_TYPES: tuple[AgentType, ...] = tuple(AgentType)
LIGHT_STATES: tuple[LightState, ...] = tuple(LightState)


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False, frozen=False)


def _check_rows_increasing(rows: list[Any]) -> list[Any]:
    for i in range(1, len(rows)):
        if not rows[i][0] > rows[i - 1][0]:
            raise ValueError(
                f"t must strictly increase: row {i} has t={rows[i][0]!r} after t={rows[i - 1][0]!r}"
            )
    return rows


# ---------------------------------------------------------------------------------------------
# Request
# ---------------------------------------------------------------------------------------------
class EgoState(_Strict):
    length: PositiveLength = Field(description="Box length, m.")
    width: PositiveLength = Field(description="Box width, m.")
    states: list[EgoRow] = Field(
        min_length=1,
        max_length=MAX_HISTORY_ROWS,
        description=(
            "1 to 16 rows [t, x, y, yaw, vx, vy] of the box centre, t strictly increasing, "
            "the last with |t| <= 1e-3 (now)."
        ),
    )

    _rows = field_validator("states")(_check_rows_increasing)

    @field_validator("states")
    @classmethod
    def _last_row_now(cls, rows: list[EgoRow]) -> list[EgoRow]:
        if abs(rows[-1][0]) > EGO_T0_TOLERANCE:
            raise ValueError(f"the last ego row must have t == 0, got t={rows[-1][0]!r}")
        return rows


class Agent(_Strict):
    id: Id
    type: AgentType = AgentType.unknown
    length: PositiveLength
    width: PositiveLength
    states: list[AgentRow] = Field(
        min_length=1,
        max_length=MAX_HISTORY_ROWS,
        description="1 to 16 rows [t, x, y, yaw, vx, vy], t strictly increasing, every t <= 0.",
    )

    _rows = field_validator("states")(_check_rows_increasing)

    @field_validator("states")
    @classmethod
    def _not_future(cls, rows: list[AgentRow]) -> list[AgentRow]:
        if rows[-1][0] > AGENT_T_TOLERANCE:
            raise ValueError(f"agent rows must have t <= 0, got t={rows[-1][0]!r}")
        return rows


class RouteLine(_Strict):
    id: Id
    centerline: list[Point] = Field(
        min_length=2,
        max_length=MAX_POLYLINE_POINTS,
        description=(
            "At most 5000 m long. A line of fewer than 2 distinct points is dropped (with a "
            "warning) while another line is usable."
        ),
    )
    speed_limit: float | None = Field(default=None, gt=0.0, le=70.0, description="m/s")


class Lane(_Strict):
    id: Id
    centerline: list[Point] = Field(min_length=2, max_length=MAX_POLYLINE_POINTS)


class Crosswalk(_Strict):
    id: Id
    polygon: list[Point] = Field(min_length=3, max_length=MAX_POLYLINE_POINTS)


class TrafficLight(_Strict):
    id: Id
    stop_line: list[Point] = Field(min_length=2, max_length=2)
    state: LightState = LightState.unknown


class StaticObstacle(_Strict):
    id: Id
    polygon: list[Point] = Field(min_length=3, max_length=MAX_POLYLINE_POINTS)


class MapContext(_Strict):
    route: list[RouteLine] = Field(
        min_length=1, max_length=MAX_ROUTES, description="Current lane first, then neighbours."
    )
    lanes: list[Lane] = Field(default_factory=list, max_length=MAX_MAP_ELEMENTS)
    crosswalks: list[Crosswalk] = Field(default_factory=list, max_length=MAX_MAP_ELEMENTS)
    traffic_lights: list[TrafficLight] = Field(default_factory=list, max_length=MAX_MAP_ELEMENTS)
    static_obstacles: list[StaticObstacle] = Field(
        default_factory=list, max_length=MAX_MAP_ELEMENTS
    )


ReturnLevel = Literal["trajectory", "summary", "full"]
OutputFrame = Literal["map", "ego"]


class PlanOptions(_Strict):
    num_samples: int = Field(default=400, ge=MIN_SAMPLES, le=MAX_SAMPLES)
    return_: ReturnLevel = Field(default="summary", alias="return")
    output_frame: OutputFrame = "map"
    deadline_ms: float | None = Field(default=None, gt=0.0, le=10_000.0)
    predictions: bool = Field(
        default=False,
        description="Also answer the agents' predicted modes ('predictions', docs/api.md).",
    )

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False, populate_by_name=True)


class PlanRequest(_Strict):
    request_id: str | None = Field(default=None, max_length=MAX_REQUEST_ID_CHARS)
    ego: EgoState
    agents: list[Agent] = Field(
        default_factory=list,
        max_length=MAX_AGENTS,
        description="Agent ids are unique within the request.",
    )
    map: MapContext
    options: PlanOptions = Field(default_factory=PlanOptions)

    @model_validator(mode="after")
    def _unique_agent_ids(self) -> PlanRequest:
        seen: dict[str, int] = {}
        for i, a in enumerate(self.agents):
            if a.id in seen:
                raise ValueError(f"agents.{i}.id {a.id!r} repeats agents.{seen[a.id]}.id")
            seen[a.id] = i
        return self


def is_validated(doc: Any) -> bool:
    """True for a request that was validated already: a :class:`PlanRequest`, or the wire
    decoder's own typed request (:func:`riskmap.wire.decode_request`)."""
    return isinstance(doc, PlanRequest) or getattr(type(doc), "__plan_v1__", False)


def parse_request(doc: Any) -> PlanRequest:
    """Validate a decoded plan-v1 document (a dict from JSON or msgpack).

    A request validated already (:func:`is_validated`) is returned as it is.

    Raises:
        RequestError: with one :class:`FieldIssue` per bad field, located in the document (at
            most ``MAX_ISSUES`` listed, the others counted).
    """
    if is_validated(doc):
        return doc  # type: ignore[no-any-return]
    if not isinstance(doc, dict):
        raise RequestError.single((), f"the body must be an object, got {type(doc).__name__}")
    try:
        return PlanRequest.model_validate(doc)
    except ValidationError as exc:
        raise request_error_from_validation(exc) from None


def field_issues(exc: ValidationError, prefix: tuple[str | int, ...] = ()) -> list[FieldIssue]:
    """The issues of a pydantic ValidationError, their locations under ``prefix``."""
    return [
        FieldIssue((*prefix, *e["loc"]), e["msg"].removeprefix("Value error, "), e["type"])
        for e in exc.errors(include_url=False, include_context=False, include_input=False)
    ]


def request_error_from_validation(exc: ValidationError) -> RequestError:
    """Turn a pydantic ValidationError into the core's typed error (locations kept)."""
    return RequestError(field_issues(exc))


# ---------------------------------------------------------------------------------------------
# Response
# ---------------------------------------------------------------------------------------------
RISK_COMPONENTS: tuple[str, ...] = (
    "reference_lane",
    "static_obstacle",
    "traffic_light",
    "collision",
)

Status = Literal["ok", "degraded", "fallback"]


class ModelInfo(BaseModel):
    name: str
    version: str
    sha256: str


class RiskComponents(BaseModel):
    """Each sample's mean risk per channel over the 30 steps (same order as ``samples.cost``)."""

    reference_lane: list[float]
    static_obstacle: list[float]
    traffic_light: list[float]
    collision: list[float]


class SampleSet(BaseModel):
    count: int
    cost: list[float]
    risk: list[float]
    components: RiskComponents
    valid: list[bool] = Field(
        description="False where a hard constraint or feasibility excluded it."
    )
    route_index: list[int] = Field(
        description="Index into map.route of each sample's reference line."
    )
    # only with return == "full":
    points: list[list[tuple[float, float]]] | None = Field(
        default=None, description="full only: (count, 30, 2) positions in the output frame."
    )
    point_risk: list[list[float]] | None = Field(
        default=None, description="full only: (count, 30) risk at every point."
    )


class PredictionSet(BaseModel):
    """The agents' predicted futures the plan was made against (``options.predictions``): per
    agent M modes of 30 bivariate Gaussians at t = 0.1 ... 3.0 s, in the output frame."""

    agent_ids: list[str] = Field(description="(N,) the predicted agents (after the agent limit).")
    probs: list[list[float]] = Field(description="(N, M) mode probabilities.")
    mean: list[list[list[tuple[float, float]]]] = Field(description="(N, M, 30, 2) means, m.")
    sigma: list[list[list[tuple[float, float]]]] = Field(
        description="(N, M, 30, 2) standard deviations along the frame's x and y, m."
    )
    rho: list[list[list[float]]] = Field(description="(N, M, 30) correlation of x and y.")


# the stages of one plan cycle, in order, as ``timing_ms`` names them (and ``total``, arrival to
# the answer); the one place they are spelled (the service, the CLI, the metrics, the clients)
TIMING_STAGES: tuple[str, ...] = ("decode", "context", "inference", "planning", "encode")
TIMING_KEYS: tuple[str, ...] = (*TIMING_STAGES, "total")


class Timing(BaseModel):
    """``timing_ms``: milliseconds per stage of :data:`TIMING_STAGES`, and ``total``."""

    decode: float = 0.0
    context: float = 0.0
    inference: float = 0.0
    planning: float = 0.0
    encode: float = 0.0
    total: float = 0.0


class PlanResponse(BaseModel):
    request_id: str | None = None
    status: Status
    warnings: list[str] = Field(default_factory=list)
    model: ModelInfo
    frame: OutputFrame = "map"
    trajectory: list[tuple[float, float, float, float, float, float]] = Field(
        description="30 rows [t, x, y, yaw, v, a], t = 0.1 ... 3.0."
    )
    selected_index: int = Field(description="Index into samples; -1 for a fallback trajectory.")
    samples: SampleSet | None = None
    predictions: PredictionSet | None = None
    timing_ms: Timing = Field(default_factory=Timing)


class ErrorItem(BaseModel):
    loc: list[str | int]
    msg: str
    type: str


class ErrorResponse(BaseModel):
    detail: str
    errors: list[ErrorItem] = Field(
        default_factory=list, max_length=20, description="At most 20 located errors."
    )
    errors_omitted: int | None = Field(
        default=None,
        ge=1,
        description="Present when more errors were found than listed: how many more.",
    )
