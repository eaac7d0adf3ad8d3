"""Typed results and errors of the plan-v1 client (``../shared/api/plan-v1.md``, ``docs/api.md``).

A successful ``POST /v1/plan`` becomes a :class:`PlanAnswer` whose arrays are numpy (float64,
the response's own frame: the map frame unless the request asked ``options.output_frame`` =
``"ego"``). Units: metres, seconds, radians, m/s, m/s^2; yaw counter-clockwise from +x.

Every error answer (4xx/5xx) becomes a :class:`PlanError` subclass chosen by its status code
(:func:`error_for_status`), carrying the contract's error body (``detail`` and, for 422, one
:class:`FieldError` per bad field). A service that cannot be reached raises
:class:`PlanConnectionError` (:class:`PlanTimeoutError` for timeouts); a 200 whose body is not
a plan-v1 response raises :class:`PlanResponseError`. All of them derive from
:class:`PlanClientError`.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from riskmap.contract import RISK_COMPONENTS, TIMING_KEYS, TRAJECTORY_STEPS, ModelInfo
from riskmap.types import NDArrayBool, NDArrayF64, NDArrayInt

TRAJECTORY_COLUMNS: tuple[str, ...] = ("t", "x", "y", "yaw", "v", "a")
TIMING_STAGES: tuple[str, ...] = TIMING_KEYS

__all__ = [
    "RISK_COMPONENTS",
    "TIMING_STAGES",
    "TRAJECTORY_COLUMNS",
    "BadRequestError",
    "FieldError",
    "InternalServerError",
    "InvalidRequestError",
    "NotFoundError",
    "PayloadTooLargeError",
    "PlanAnswer",
    "PlanClientError",
    "PlanConnectionError",
    "PlanError",
    "PlanRejectedError",
    "PlanResponseError",
    "PlanServerError",
    "PlanTimeoutError",
    "ReadyStatus",
    "Samples",
    "ServiceUnavailableError",
    "UnauthorizedError",
    "UnsupportedMediaTypeError",
    "error_for_status",
]


# ---------------------------------------------------------------------------------------------
# Errors
# ---------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class FieldError:
    """One bad field of a rejected request: its location in the document and what is wrong.

    ``loc`` is the path into the request document, e.g. ``("ego", "states", 3, 1)``.
    """

    loc: tuple[str | int, ...]
    msg: str
    type: str = ""

    @property
    def where(self) -> str:
        """The location as a dotted path, ``ego.states.3.1`` (``<body>`` for the whole body)."""
        return ".".join(str(p) for p in self.loc) or "<body>"

    def __str__(self) -> str:
        return f"{self.where}: {self.msg}"

    def as_dict(self) -> dict[str, Any]:
        return {"loc": list(self.loc), "msg": self.msg, "type": self.type}


class PlanClientError(Exception):
    """Base of everything the plan client raises.

    Attributes:
        attempts: HTTP attempts made for the call (1: no retry).
        request_id: the request document's ``request_id`` (None where it had none; the service
            does not echo it in error bodies, so the client fills it in from what it sent).
    """

    def __init__(self, message: str, *, attempts: int = 1, request_id: str | None = None) -> None:
        super().__init__(message)
        self.message = message
        self.attempts = attempts
        self.request_id = request_id


class PlanError(PlanClientError):
    """The service answered with an error status (4xx/5xx) and the contract's error body.

    Attributes:
        status: HTTP status code.
        detail: the body's human-readable ``detail`` (also ``message``).
        errors: one :class:`FieldError` per bad field (422; empty otherwise).
        retry_after: seconds from the ``Retry-After`` header (503), None where absent.
        headers: the response headers (lower-case names).
        body: the decoded error document (``{"detail", "errors"}``), or ``{"detail": text}`` for
            a body that was not one (a proxy's HTML page, say).
    """

    #: a short symbolic name of the error kind (derived from the status by the client; the
    #: contract's body has no code field)
    code = "http_error"

    def __init__(
        self,
        status: int,
        detail: str,
        errors: list[FieldError] | None = None,
        *,
        retry_after: float | None = None,
        headers: Mapping[str, str] | None = None,
        body: Mapping[str, Any] | None = None,
        attempts: int = 1,
        request_id: str | None = None,
    ) -> None:
        self.status = status
        self.detail = detail
        self.errors = list(errors or [])
        self.retry_after = retry_after
        self.headers = {k.lower(): v for k, v in (headers or {}).items()}
        self.body = dict(body or {"detail": detail, "errors": [e.as_dict() for e in self.errors]})
        text = f"{status} {detail}"
        if self.errors and detail == "invalid request":  # a generic detail: list the fields
            text += ": " + "; ".join(str(e) for e in self.errors[:5])
        super().__init__(text, attempts=attempts, request_id=request_id)

    @property
    def locations(self) -> list[tuple[str | int, ...]]:
        """The ``loc`` of every bad field (422), in the body's order."""
        return [e.loc for e in self.errors]


class PlanRejectedError(PlanError):
    """4xx: the request was refused; never retried (sending it again gets the same answer)."""

    code = "rejected"


class BadRequestError(PlanRejectedError):
    """400: malformed JSON or msgpack."""

    code = "bad_request"


class UnauthorizedError(PlanRejectedError):
    """401: an API key is configured on the service and the request did not carry it."""

    code = "unauthorized"


class NotFoundError(PlanRejectedError):
    """404: no such path (a wrong base URL, or a service without plan-v1)."""

    code = "not_found"


class PayloadTooLargeError(PlanRejectedError):
    """413: the body is over the service's size limit."""

    code = "payload_too_large"


class UnsupportedMediaTypeError(PlanRejectedError):
    """415: the Content-Type is neither JSON nor msgpack."""

    code = "unsupported_media_type"


class InvalidRequestError(PlanRejectedError):
    """422: the document is invalid; ``errors`` locates every bad field."""

    code = "invalid_request"


class PlanServerError(PlanError):
    """5xx: the service failed or is not available."""

    code = "server_error"


class InternalServerError(PlanServerError):
    """500: an unexpected error in the service (not retried: it is not a transient state)."""

    code = "internal_error"


class ServiceUnavailableError(PlanServerError):
    """503: the service is warming up or shedding load; retried (``Retry-After``) until the
    client's retries run out, then raised."""

    code = "unavailable"


_BY_STATUS: dict[int, type[PlanError]] = {
    400: BadRequestError,
    401: UnauthorizedError,
    404: NotFoundError,
    413: PayloadTooLargeError,
    415: UnsupportedMediaTypeError,
    422: InvalidRequestError,
    500: InternalServerError,
    503: ServiceUnavailableError,
}


def error_for_status(status: int) -> type[PlanError]:
    """The :class:`PlanError` subclass for an HTTP status code."""
    if status in _BY_STATUS:
        return _BY_STATUS[status]
    if 400 <= status < 500:
        return PlanRejectedError
    if status >= 500:
        return PlanServerError
    return PlanError


class PlanConnectionError(PlanClientError):
    """The service could not be reached (connection refused or reset, DNS, protocol error)
    after the client's retries; ``__cause__`` is the last httpx exception."""


class PlanTimeoutError(PlanConnectionError):
    """The last attempt timed out (connect, write, read or pool timeout)."""


class PlanResponseError(PlanClientError):
    """A 200 answer whose body is not a plan-v1 response (undecodable, or wrong shapes)."""


# ---------------------------------------------------------------------------------------------
# Results
# ---------------------------------------------------------------------------------------------
def _array(doc: Mapping[str, Any], key: str, dtype: Any, shape: tuple[int, ...]) -> Any:
    """``doc[key]`` as an array of ``dtype`` with ``shape`` (-1 free), or PlanResponseError."""
    if key not in doc or doc[key] is None:
        raise PlanResponseError(f"the response has no {key!r}")
    try:
        arr = np.asarray(doc[key], dtype=dtype)
        if arr.size == 0:
            arr = arr.reshape(tuple(0 if n == -1 else n for n in shape))
    except (TypeError, ValueError) as exc:
        raise PlanResponseError(f"response field {key!r} is not a numeric array: {exc}") from None
    if arr.ndim != len(shape) or any(
        n not in (-1, m) for n, m in zip(shape, arr.shape, strict=True)
    ):
        want = "(" + ", ".join("S" if n == -1 else str(n) for n in shape) + ")"
        raise PlanResponseError(f"response field {key!r} has shape {arr.shape}, expected {want}")
    return arr


@dataclass(frozen=True)
class Samples:
    """The response's ``samples`` (``return`` = ``summary`` or ``full``), S sampled trajectories
    in the service's fixed order (``selected_index`` points into it).

    Attributes:
        count: S.
        cost: (S,) total cost of each sample (risk plus the smoothness and speed terms).
        risk: (S,) each sample's mean risk over its 30 points (the sum of ``components``).
        components: ``{name: (S,)}`` for the four risk channels of :data:`RISK_COMPONENTS`
            (``reference_lane``, ``static_obstacle``, ``traffic_light``, ``collision``).
        valid: (S,) bool, False where feasibility or a hard constraint excluded the sample.
        route_index: (S,) int, the ``map.route`` line each sample follows.
        points: (S, 30, 2) positions at t = 0.1 ... 3.0 s (m, output frame); ``full`` only.
        point_risk: (S, 30) risk at each of those points; ``full`` only.
    """

    count: int
    cost: NDArrayF64
    risk: NDArrayF64
    components: dict[str, NDArrayF64]
    valid: NDArrayBool
    route_index: NDArrayInt
    points: NDArrayF64 | None = None
    point_risk: NDArrayF64 | None = None

    @property
    def component_matrix(self) -> NDArrayF64:
        """(S, 4) the risk components, columns in :data:`RISK_COMPONENTS` order."""
        return np.stack([self.components[c] for c in RISK_COMPONENTS], axis=1)

    @property
    def full(self) -> bool:
        """True where the per-point arrays (``points``, ``point_risk``) are present."""
        return self.points is not None and self.point_risk is not None

    @classmethod
    def from_document(cls, doc: Mapping[str, Any], steps: int = TRAJECTORY_STEPS) -> Samples:
        """Parse the response's ``samples`` object (raises :class:`PlanResponseError`)."""
        if not isinstance(doc, Mapping):
            raise PlanResponseError("response field 'samples' is not an object")
        count = doc.get("count")
        if not isinstance(count, int) or count < 0:
            raise PlanResponseError(f"response field 'samples.count' is {count!r}")
        comps = doc.get("components")
        if not isinstance(comps, Mapping):
            raise PlanResponseError("response field 'samples.components' is missing")
        one = (count,)
        components = {c: _array(comps, c, np.float64, one) for c in RISK_COMPONENTS}
        points = point_risk = None
        if doc.get("points") is not None or doc.get("point_risk") is not None:
            points = _array(doc, "points", np.float64, (count, steps, 2))
            point_risk = _array(doc, "point_risk", np.float64, (count, steps))
        return cls(
            count=count,
            cost=_array(doc, "cost", np.float64, one),
            risk=_array(doc, "risk", np.float64, one),
            components=components,
            valid=_array(doc, "valid", np.bool_, one),
            route_index=_array(doc, "route_index", np.int64, one),
            points=points,
            point_risk=point_risk,
        )


@dataclass(frozen=True)
class PlanAnswer:
    """One successful plan (HTTP 200), parsed from the plan-v1 response document.

    Attributes:
        request_id: echoed from the request (None where it had none).
        status: ``ok``, ``degraded`` (the deadline forced fewer samples, or an input was
            clipped) or ``fallback`` (no acceptable sample: a comfortable stop).
        warnings: why the status is not ``ok``.
        model: the model that planned (name, version, sha256).
        frame: the frame of every coordinate: ``map`` (the request's) or ``ego``.
        trajectory: (30, 6) float64 rows ``[t, x, y, yaw, v, a]``, t = 0.1 ... 3.0 s; x, y in m,
            yaw in rad (output frame), v the speed in m/s, a the tangential acceleration m/s^2.
        selected_index: the chosen sample in ``samples`` (-1 for the fallback stop).
        samples: the sampled trajectories (None for ``return`` = ``trajectory``).
        timing_ms: the service's stage times in ms (``decode``, ``context``, ``inference``,
            ``planning``, ``encode``, ``total``).
        attempts: HTTP attempts made for this call (1: answered first time; ``retries`` is one
            less).
        latency_ms: client-side time of the successful attempt (send to the whole body
            received, before decoding), ms.
        elapsed_ms: client-side time of the whole call, retries and back-off waits included, ms.
        encoding: the encoding of the answer (``json`` or ``msgpack``).
        server_timing: the ``Server-Timing`` header (None where absent).
        document: the decoded response document as received.
    """

    request_id: str | None
    status: str
    warnings: list[str]
    model: ModelInfo
    frame: str
    trajectory: NDArrayF64
    selected_index: int
    samples: Samples | None
    timing_ms: dict[str, float]
    attempts: int = 1
    latency_ms: float = 0.0
    elapsed_ms: float = 0.0
    encoding: str = "json"
    server_timing: str | None = None
    document: dict[str, Any] = field(default_factory=dict, repr=False)

    # -- views of the trajectory -------------------------------------------------------------
    @property
    def t(self) -> NDArrayF64:
        """(30,) s, 0.1 ... 3.0."""
        return self.trajectory[:, 0]

    @property
    def xy(self) -> NDArrayF64:
        """(30, 2) m, positions in ``frame``."""
        return self.trajectory[:, 1:3]

    @property
    def yaw(self) -> NDArrayF64:
        """(30,) rad in ``frame``."""
        return self.trajectory[:, 3]

    @property
    def speed(self) -> NDArrayF64:
        """(30,) m/s."""
        return self.trajectory[:, 4]

    @property
    def accel(self) -> NDArrayF64:
        """(30,) m/s^2, tangential."""
        return self.trajectory[:, 5]

    @property
    def retries(self) -> int:
        """Retries done before the answer (``attempts - 1``)."""
        return self.attempts - 1

    @property
    def is_fallback(self) -> bool:
        return self.status == "fallback" or self.selected_index < 0

    # -- per-sample views (None without samples) ---------------------------------------------
    @property
    def cost(self) -> NDArrayF64 | None:
        """(S,) per-sample cost, or None for ``return`` = ``trajectory``."""
        return None if self.samples is None else self.samples.cost

    @property
    def risk(self) -> NDArrayF64 | None:
        """(S,) per-sample mean risk, or None for ``return`` = ``trajectory``."""
        return None if self.samples is None else self.samples.risk

    @property
    def points(self) -> NDArrayF64 | None:
        """(S, 30, 2) sample positions (m), ``full`` only."""
        return None if self.samples is None else self.samples.points

    @property
    def point_risk(self) -> NDArrayF64 | None:
        """(S, 30) per-point risk, ``full`` only."""
        return None if self.samples is None else self.samples.point_risk

    def _selected(self) -> int | None:
        s = self.samples
        if s is None or not 0 <= self.selected_index < s.count:
            return None
        return self.selected_index

    @property
    def selected_cost(self) -> float | None:
        """The chosen sample's cost (None for the fallback stop or without samples)."""
        i = self._selected()
        return None if i is None else float(self.samples.cost[i])  # type: ignore[union-attr]

    @property
    def selected_risk(self) -> float | None:
        """The chosen sample's mean risk (None for the fallback stop or without samples)."""
        i = self._selected()
        return None if i is None else float(self.samples.risk[i])  # type: ignore[union-attr]

    @property
    def selected_components(self) -> dict[str, float] | None:
        """The chosen sample's four risk components (None where there is no chosen sample)."""
        i = self._selected()
        if i is None:
            return None
        assert self.samples is not None
        return {c: float(v[i]) for c, v in self.samples.components.items()}

    @classmethod
    def from_document(
        cls,
        doc: Any,
        *,
        attempts: int = 1,
        latency_ms: float = 0.0,
        elapsed_ms: float = 0.0,
        encoding: str = "json",
        server_timing: str | None = None,
    ) -> PlanAnswer:
        """Parse a decoded plan-v1 response document (raises :class:`PlanResponseError` with
        the first field that is missing or has the wrong shape)."""
        if not isinstance(doc, Mapping):
            raise PlanResponseError(f"the response body is a {type(doc).__name__}, not an object")
        status = doc.get("status")
        if status not in ("ok", "degraded", "fallback"):
            raise PlanResponseError(f"the response's status is {status!r}")
        try:
            model = ModelInfo.model_validate(doc.get("model"))
        except ValueError as exc:
            raise PlanResponseError(f"the response's model is invalid: {exc}") from None
        trajectory = _array(doc, "trajectory", np.float64, (TRAJECTORY_STEPS, 6))
        selected = doc.get("selected_index")
        if not isinstance(selected, int):
            raise PlanResponseError(f"the response's selected_index is {selected!r}")
        samples = None if doc.get("samples") is None else Samples.from_document(doc["samples"])
        timing = doc.get("timing_ms") or {}
        return cls(
            request_id=doc.get("request_id"),
            status=str(status),
            warnings=[str(w) for w in doc.get("warnings") or []],
            model=model,
            frame=str(doc.get("frame", "map")),
            trajectory=trajectory,
            selected_index=selected,
            samples=samples,
            timing_ms={str(k): float(v) for k, v in timing.items()},
            attempts=attempts,
            latency_ms=latency_ms,
            elapsed_ms=elapsed_ms,
            encoding=encoding,
            server_timing=server_timing,
            document=dict(doc),
        )

    def summary(self) -> dict[str, Any]:
        """A small JSON-ready digest: status, chosen sample, cost, risk components, timings."""
        out: dict[str, Any] = {
            "request_id": self.request_id,
            "status": self.status,
            "warnings": self.warnings,
            "model": self.model.model_dump(),
            "selected_index": self.selected_index,
            "samples": None if self.samples is None else self.samples.count,
            "cost": self.selected_cost,
            "risk": self.selected_risk,
            "components": self.selected_components,
            "end_xy": self.xy[-1].tolist(),
            "end_speed": float(self.speed[-1]),
            "latency_ms": round(self.latency_ms, 3),
            "attempts": self.attempts,
            "timing_ms": self.timing_ms,
        }
        return out


# the name before riskmap.planner.PlanResult (the planner's own outcome) shared it
PlanResult = PlanAnswer


@dataclass(frozen=True)
class ReadyStatus:
    """The answer of ``GET /readyz``.

    Attributes:
        ready: True on 200 (the model is loaded and warm).
        status_code: the HTTP status (200 or 503).
        detail: why it is not ready (``warming up`` or ``warm-up failed: ...``); None when ready.
        model: the model once ready.
        retry_after: seconds from ``Retry-After`` while not ready.
    """

    ready: bool
    status_code: int
    detail: str | None = None
    model: ModelInfo | None = None
    retry_after: float | None = None
