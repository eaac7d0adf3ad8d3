"""The load tester of ``riskmap-client load``: one request document, sent again and again with
:class:`~clients.client.AsyncPlanClient` over one connection pool.

Two modes, each bounded by a duration and/or a count of requests:

- **fixed concurrency** (closed loop): N workers, each sending its next request as soon as the
  last one is answered. Latency is measured from send to decoded answer.
- **arrival rate** (open loop): requests start at R per second, Poisson (exponential gaps) or at a
  fixed interval, whether or not earlier ones are answered (at most ``max_in_flight`` at once;
  an arrival beyond that is counted as ``dropped`` and not sent). Latency is measured from the
  *scheduled* arrival, so a client that falls behind shows up in the latency rather than
  hiding it (no coordinated omission).

Retries are off by default, so load the service sheds shows up as 503s. Everything reported is
client-side except ``server_total_ms`` (the answers' ``timing_ms.total``).
"""

from __future__ import annotations

import asyncio
import random
import time
from collections import Counter
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from clients.client import DEFAULT_URL, AsyncPlanClient, encode_body
from clients.results import (
    PlanConnectionError,
    PlanError,
    PlanResponseError,
    PlanTimeoutError,
)

ARRIVALS: tuple[str, ...] = ("poisson", "fixed")
DEFAULT_DURATION_S = 10.0
DRAIN_TIMEOUT_S = 30.0  # s to wait for requests still in flight once the run is over

__all__ = [
    "ARRIVALS",
    "LoadConfig",
    "default_request",
    "latency_stats",
    "run_load",
]


@dataclass(frozen=True)
class LoadConfig:
    """One load run.

    Attributes:
        url: the service (loopback by default).
        encoding: ``msgpack`` or ``json``.
        concurrency: workers of the fixed-concurrency mode (used where ``rate`` is None).
        rate: requests per second of the arrival-rate mode (None: fixed concurrency).
        arrival: ``poisson`` or ``fixed`` (rate mode).
        duration_s: stop starting requests after this many seconds (None: no limit).
        count: stop after starting this many requests (None: no limit). With neither limit the
            run lasts :data:`DEFAULT_DURATION_S`.
        timeout_s: per request.
        retries: client retries per request (0: shed load shows as 503).
        max_in_flight: rate mode's cap on requests in flight.
        seed: seed of the Poisson arrivals and the client's jitter.
        api_key: sent as ``X-API-Key`` where the service needs one.
    """

    url: str = DEFAULT_URL
    encoding: str = "msgpack"
    concurrency: int = 1
    rate: float | None = None
    arrival: str = "poisson"
    duration_s: float | None = None
    count: int | None = None
    timeout_s: float = 10.0
    retries: int = 0
    max_in_flight: int = 1000
    seed: int | None = 0
    api_key: str | None = None

    def __post_init__(self) -> None:
        if self.rate is not None and not self.rate > 0:
            raise ValueError(f"rate must be > 0 requests/s, got {self.rate}")
        if self.concurrency < 1:
            raise ValueError(f"concurrency must be >= 1, got {self.concurrency}")
        if self.arrival not in ARRIVALS:
            raise ValueError(f"arrival must be one of {ARRIVALS}, got {self.arrival!r}")
        if self.duration_s is not None and not self.duration_s > 0:
            raise ValueError(f"duration must be > 0 s, got {self.duration_s}")
        if self.count is not None and self.count < 1:
            raise ValueError(f"count must be >= 1, got {self.count}")

    @property
    def mode(self) -> str:
        return "concurrency" if self.rate is None else "rate"

    @property
    def limits(self) -> tuple[float | None, int | None]:
        """(duration s, count) with the default duration where neither is given."""
        if self.duration_s is None and self.count is None:
            return DEFAULT_DURATION_S, None
        return self.duration_s, self.count


def default_request() -> dict[str, Any]:
    """The built-in request: a three-lane road in a city frame, three vehicles, a parked car and
    a green light, 400 samples (:func:`riskmap.synthetic.straight_road`)."""
    from riskmap.synthetic import LANE_WIDTH, straight_road

    agents = [
        {"id": "lead", "x": 30.0, "y": LANE_WIDTH, "vx": 8.0},
        {"id": "behind-left", "x": -20.0, "y": 0.0, "vx": 10.0},
        {"id": "right", "x": 55.0, "y": 2 * LANE_WIDTH, "vx": 9.0},
    ]
    doc = straight_road(
        lanes=3,
        ego_lane=1,
        agents=agents,
        obstacles=[(60.0, -3.3, 4.5, 1.9)],
        lights=[(80.0, "green")],
        origin=(4000.0, -1400.0),
        heading=0.7,
    )
    doc["request_id"] = "load"
    return doc


def latency_stats(values_ms: list[float]) -> dict[str, float | int | None]:
    """``{count, mean, min, p50, p95, p99, max}`` in ms (None values where there are none)."""
    if not values_ms:
        return {k: None for k in ("mean", "min", "p50", "p95", "p99", "max")} | {"count": 0}
    a = np.asarray(values_ms, dtype=np.float64)
    p50, p95, p99 = np.percentile(a, [50.0, 95.0, 99.0])
    return {
        "count": int(a.size),
        "mean": round(float(a.mean()), 3),
        "min": round(float(a.min()), 3),
        "p50": round(float(p50), 3),
        "p95": round(float(p95), 3),
        "p99": round(float(p99), 3),
        "max": round(float(a.max()), 3),
    }


@dataclass
class _Tally:
    """What the run saw, filled in by the request coroutines."""

    latency_ok: list[float] = field(default_factory=list)
    latency_err: list[float] = field(default_factory=list)
    server_total: list[float] = field(default_factory=list)
    codes: Counter[str] = field(default_factory=Counter)
    errors: Counter[str] = field(default_factory=Counter)
    plan_status: Counter[str] = field(default_factory=Counter)
    attempts: int = 0
    started: int = 0
    dropped: int = 0
    last_error: str | None = None


async def _one(
    client: AsyncPlanClient, doc: Mapping[str, Any], tally: _Tally, t_from: float
) -> None:
    """One plan; latency from ``t_from`` (perf_counter s: the send, or the scheduled arrival)."""
    kind: str | None = None
    attempts = 1
    try:
        res = await client.plan(doc)
    except PlanError as exc:
        kind, attempts = str(exc.status), exc.attempts
        tally.codes[kind] += 1
    except PlanTimeoutError as exc:
        kind, attempts = "timeout", exc.attempts
    except PlanConnectionError as exc:
        kind, attempts = "connection", exc.attempts
    except PlanResponseError as exc:
        kind, attempts = "invalid_response", exc.attempts
        tally.codes["200"] += 1
    else:
        tally.latency_ok.append((time.perf_counter() - t_from) * 1e3)
        tally.codes["200"] += 1
        tally.plan_status[res.status] += 1
        tally.server_total.append(res.timing_ms.get("total", 0.0))
        tally.attempts += res.attempts
        return
    tally.latency_err.append((time.perf_counter() - t_from) * 1e3)
    tally.errors[kind] += 1
    tally.attempts += attempts


async def _closed_loop(
    client: AsyncPlanClient, doc: Mapping[str, Any], cfg: LoadConfig, tally: _Tally, t0: float
) -> None:
    duration, count = cfg.limits

    async def worker() -> None:
        while True:
            if duration is not None and time.perf_counter() - t0 >= duration:
                return
            if count is not None and tally.started >= count:
                return
            tally.started += 1
            await _one(client, doc, tally, time.perf_counter())

    await asyncio.gather(*(worker() for _ in range(cfg.concurrency)))


async def _open_loop(
    client: AsyncPlanClient, doc: Mapping[str, Any], cfg: LoadConfig, tally: _Tally, t0: float
) -> None:
    assert cfg.rate is not None
    duration, count = cfg.limits
    rng = random.Random(cfg.seed)
    in_flight: set[asyncio.Task[None]] = set()
    due = t0
    while True:
        if count is not None and tally.started + tally.dropped >= count:
            break
        if duration is not None and due - t0 >= duration:
            break
        wait = due - time.perf_counter()
        if wait > 0:
            await asyncio.sleep(wait)
        if len(in_flight) >= cfg.max_in_flight:
            tally.dropped += 1
        else:
            tally.started += 1
            task = asyncio.create_task(_one(client, doc, tally, due))
            in_flight.add(task)
            task.add_done_callback(in_flight.discard)
        due += rng.expovariate(cfg.rate) if cfg.arrival == "poisson" else 1.0 / cfg.rate
    if in_flight:
        await asyncio.wait(in_flight, timeout=DRAIN_TIMEOUT_S)


async def run_load_async(doc: Mapping[str, Any], cfg: LoadConfig) -> dict[str, Any]:
    """Run one load test and return its report (see :func:`run_load`)."""
    tally = _Tally()
    pool = cfg.concurrency if cfg.rate is None else cfg.max_in_flight
    async with AsyncPlanClient(
        cfg.url,
        encoding=cfg.encoding,  # type: ignore[arg-type]
        timeout=cfg.timeout_s,
        retries=cfg.retries,
        api_key=cfg.api_key,
        seed=cfg.seed,
        max_connections=pool,
    ) as client:
        t0 = time.perf_counter()
        if cfg.rate is None:
            await _closed_loop(client, doc, cfg, tally, t0)
        else:
            await _open_loop(client, doc, cfg, tally, t0)
        wall = time.perf_counter() - t0
    duration, count = cfg.limits
    done = len(tally.latency_ok) + len(tally.latency_err)
    return {
        "mode": cfg.mode,
        "url": cfg.url,
        "encoding": cfg.encoding,
        "concurrency": cfg.concurrency if cfg.rate is None else None,
        "rate_rps": cfg.rate,
        "arrival": cfg.arrival if cfg.rate is not None else None,
        "limits": {"duration_s": duration, "count": count},
        "retries": cfg.retries,
        "request_bytes": len(encode_body(doc, cfg.encoding)),
        "requests": tally.started,
        "completed": done,
        "ok": len(tally.latency_ok),
        "errors": dict(sorted(tally.errors.items())),
        "error_count": sum(tally.errors.values()),
        "status_codes": dict(sorted(tally.codes.items())),
        "plan_status": dict(sorted(tally.plan_status.items())),
        "dropped": tally.dropped,
        "retries_done": tally.attempts - done,
        "wall_s": round(wall, 3),
        "throughput_rps": round(len(tally.latency_ok) / wall, 3) if wall > 0 else None,
        "offered_rps": round(tally.started / wall, 3) if wall > 0 else None,
        "latency_ms": latency_stats(tally.latency_ok),
        "error_latency_ms": latency_stats(tally.latency_err),
        "server_total_ms": latency_stats(tally.server_total),
    }


def run_load(doc: Mapping[str, Any], cfg: LoadConfig) -> dict[str, Any]:
    """Run one load test (its own event loop) and return the JSON-ready report.

    Keys: ``mode`` (``concurrency`` | ``rate``), ``url``, ``encoding``, ``concurrency``,
    ``rate_rps``, ``arrival``, ``limits`` (``duration_s``, ``count``), ``retries``,
    ``request_bytes``, ``requests`` (started), ``completed``, ``ok`` (200 with a valid plan),
    ``errors`` (by status code, ``"timeout"``, ``"connection"``, ``"invalid_response"``),
    ``error_count``, ``status_codes`` (HTTP statuses seen), ``plan_status`` (``ok`` /
    ``degraded`` / ``fallback`` counts), ``dropped`` (rate mode, over ``max_in_flight``),
    ``retries_done``, ``wall_s``, ``throughput_rps`` (successful plans per second of wall
    time), ``offered_rps``, ``latency_ms`` / ``error_latency_ms`` / ``server_total_ms``
    (``count``, ``mean``, ``min``, ``p50``, ``p95``, ``p99``, ``max``; ms).
    """
    return asyncio.run(run_load_async(doc, cfg))


def format_report(rep: dict[str, Any]) -> str:
    """A few lines of text for the terminal."""
    lat = rep["latency_ms"]
    how = (
        f"{rep['concurrency']} in flight"
        if rep["mode"] == "concurrency"
        else f"{rep['rate_rps']} req/s {rep['arrival']} arrivals"
    )

    def ms(v: float | None) -> str:
        return "-" if v is None else f"{v:.1f}"

    lines = [
        f"load {rep['url']} ({rep['encoding']}, {rep['request_bytes']} B body), {how}, "
        f"{rep['wall_s']:.1f} s",
        f"  requests {rep['requests']}  ok {rep['ok']}  errors {rep['error_count']}"
        + (f" {rep['errors']}" if rep["errors"] else "")
        + f"  dropped {rep['dropped']}  retries {rep['retries_done']}",
        f"  throughput {rep['throughput_rps']} plans/s (offered {rep['offered_rps']} req/s)",
        f"  latency ms  p50 {ms(lat['p50'])}  p95 {ms(lat['p95'])}  p99 {ms(lat['p99'])}  "
        f"max {ms(lat['max'])}  (server total p50 {ms(rep['server_total_ms']['p50'])})",
        f"  plan status {rep['plan_status']}  HTTP {rep['status_codes']}",
    ]
    return "\n".join(lines)
