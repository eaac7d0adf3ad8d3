"""Open-loop load against a local service: the shared part of ``bench/soak.py`` and
``bench/overload.py``.

Requests come from a weighted pool of pre-encoded bodies (valid scenes, invalid documents and
maximal requests, JSON and msgpack), sent at a fixed arrival rate whatever the answers (open
loop: a slow or shedding server does not slow the clients down, as real vehicles would not).
Each answer is recorded with its kind, status, client latency, ``Retry-After`` and the server's
``total`` (``Server-Timing``); a sampler reads the worker's RSS every ``rss_every_s``.
"""

from __future__ import annotations

import asyncio
import contextlib
import importlib.util
import json
import random
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import httpx
import msgpack
import numpy as np
import orjson

ROOT = Path(__file__).resolve().parents[1]


def bench_service() -> Any:
    """``bench/service.py`` as a module (its scenes and machine description)."""
    spec = importlib.util.spec_from_file_location("bench_service", ROOT / "bench" / "service.py")
    assert spec is not None and spec.loader is not None
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


@dataclass(frozen=True)
class Body:
    kind: str  # valid / invalid / maximal
    name: str
    enc: str
    content: bytes
    weight: float

    @property
    def headers(self) -> dict[str, str]:
        return {"content-type": "application/json" if self.enc == "json" else "application/msgpack"}


def _enc(doc: Any, enc: str) -> bytes:
    return orjson.dumps(doc) if enc == "json" else msgpack.packb(doc, use_bin_type=True)


def request_pool(valid_only: bool = False) -> list[Body]:
    """The bodies and their weights: valid 70 %, invalid 20 %, maximal 10 % (``valid_only``:
    the valid ones alone)."""
    bs = bench_service()
    from riskmap.synthetic import random_traffic, straight_road

    example = json.loads((ROOT / "examples" / "request.json").read_text())
    valid = {"arterial": bs.bench_request(), "light": bs.light_request(), "example": example}
    pool = [
        Body("valid", n, e, _enc(d, e), 0.7 / 6)
        for n, d in valid.items()
        for e in ("json", "msgpack")
    ]
    if valid_only:
        return pool
    bad_nan = json.loads(json.dumps(example))
    bad_nan["agents"][0]["states"][0][1] = float("nan")
    bad_enum = json.loads(json.dumps(example))
    bad_enum["agents"][0]["type"] = "truck"
    bad_enum["options"] = {"return": "everything", "num_samples": 3}
    long_list = json.loads(json.dumps(example))
    long_list["agents"] = [long_list["agents"][0]] * 1025
    invalid = [
        ("nan", "msgpack", msgpack.packb(bad_nan)),
        ("enums", "json", _enc(bad_enum, "json")),
        ("1025-agents", "msgpack", _enc(long_list, "msgpack")),
        ("malformed", "json", orjson.dumps(example)[:-9]),
        ("40k-empty-agents", "json", b'{"agents":[' + b"{}," * 39_999 + b"{}]}"),
    ]
    pool += [Body("invalid", n, e, c, 0.2 / len(invalid)) for n, e, c in invalid]
    dense = straight_road(
        lanes=4, ego_lane=1, agents=random_traffic(np.random.default_rng(11), 128), num_samples=2500
    )
    dense["options"]["return"] = "full"
    big = bs.bench_request(num_samples=2500)
    big["options"]["return"] = "full"
    maximal = {"128-agents-2500-full": dense, "arterial-2500-full": big}
    pool += [
        Body("maximal", n, e, _enc(d, e), 0.1 / 4)
        for n, d in maximal.items()
        for e in ("json", "msgpack")
    ]
    return pool


@dataclass
class Record:
    kind: str
    name: str
    enc: str
    t: float  # s since the start
    status: int  # 0: transport error / timeout
    latency_ms: float
    retry_after: bool
    server_total_ms: float | None
    error: str = ""


def _record(body: Body, t0: float, t: float, r: httpx.Response) -> Record:
    """The record of one answer ``r`` to ``body``, sent at ``t`` (perf_counter) of a run that
    started at ``t0``."""
    return Record(
        body.kind,
        body.name,
        body.enc,
        t - t0,
        r.status_code,
        (time.perf_counter() - t) * 1e3,
        "retry-after" in r.headers,
        _server_total(r),
    )


def write_report(name: str, out: dict[str, Any], verdicts: dict[str, bool]) -> int:
    """Print the verdicts, write ``bench/results/NAME.json``; 0 where every verdict passed."""
    for k, v in verdicts.items():
        print(f"{'PASS' if v else 'MISS'}  {k}")
    path = ROOT / "bench" / "results" / f"{name}.json"
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps({**out, "verdicts": verdicts}, indent=1))
    print(f"wrote {path.relative_to(ROOT)}")
    return 0 if all(verdicts.values()) else 1


def _server_total(r: httpx.Response) -> float | None:
    for part in r.headers.get("server-timing", "").split(","):
        name, _, dur = part.strip().partition(";dur=")
        if name == "total":
            return float(dur)
    return None


def rss_mb(pid: int) -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    return float("nan")


@dataclass
class LoadResult:
    records: list[Record] = field(default_factory=list)
    rss: list[tuple[float, float]] = field(default_factory=list)  # (s, MB)
    wall_s: float = 0.0
    lag_s: float = 0.0  # how far the sender fell behind its schedule at worst


async def open_loop(
    url: str,
    pool: list[Body],
    rate: float,
    duration_s: float,
    pid: int,
    *,
    timeout_s: float = 10.0,
    seed: int = 1,
    rss_every_s: float = 2.0,
    progress_every_s: float = 60.0,
) -> LoadResult:
    """Send ``rate`` requests per second for ``duration_s`` (Poisson arrivals, bodies drawn
    from ``pool`` by weight), wait for every answer, sample the RSS of ``pid``."""
    rng = random.Random(seed)
    weights = [b.weight for b in pool]
    out = LoadResult()
    limits = httpx.Limits(max_connections=256, max_keepalive_connections=64)
    t0 = time.perf_counter()

    async def one(client: httpx.AsyncClient, body: Body) -> None:
        t = time.perf_counter()
        try:
            r = await client.post("/v1/plan", content=body.content, headers=body.headers)
            rec = _record(body, t0, t, r)
        except httpx.HTTPError as exc:
            rec = Record(
                body.kind,
                body.name,
                body.enc,
                t - t0,
                0,
                (time.perf_counter() - t) * 1e3,
                False,
                None,
                type(exc).__name__,
            )
        out.records.append(rec)

    async def sample_rss(stop: asyncio.Event) -> None:
        while not stop.is_set():
            out.rss.append((time.perf_counter() - t0, rss_mb(pid)))
            with contextlib.suppress(TimeoutError):
                await asyncio.wait_for(stop.wait(), rss_every_s)

    stop = asyncio.Event()
    sampler = asyncio.create_task(sample_rss(stop))
    async with httpx.AsyncClient(base_url=url, timeout=timeout_s, limits=limits) as client:
        tasks: set[asyncio.Task[None]] = set()
        next_t, next_progress = 0.0, progress_every_s
        while next_t < duration_s:
            now = time.perf_counter() - t0
            if next_t > now:
                await asyncio.sleep(next_t - now)
            else:  # behind the schedule: still let the requests in flight run
                out.lag_s = max(out.lag_s, now - next_t)
                await asyncio.sleep(0)
            task = asyncio.create_task(one(client, rng.choices(pool, weights)[0]))
            tasks.add(task)
            task.add_done_callback(tasks.discard)
            next_t += rng.expovariate(rate)
            if next_t >= next_progress:
                done = len(out.records)
                print(
                    f"  {next_progress:5.0f} s: {done} answered, RSS {out.rss[-1][1]:.0f} MB",
                    flush=True,
                )
                next_progress += progress_every_s
        await asyncio.gather(*tasks)
    out.wall_s = time.perf_counter() - t0
    stop.set()
    await sampler
    return out


async def closed_loop(
    url: str, pool: list[Body], concurrency: int, duration_s: float, seed: int = 2
) -> list[Record]:
    """``concurrency`` clients, each sending its next request when its last was answered
    (a shed one after 20 ms); for measuring capacity."""
    rng = random.Random(seed)
    weights = [b.weight for b in pool]
    recs: list[Record] = []
    t0 = time.perf_counter()
    async with httpx.AsyncClient(base_url=url, timeout=30.0) as client:

        async def worker() -> None:
            while time.perf_counter() - t0 < duration_s:
                body = rng.choices(pool, weights)[0]
                t = time.perf_counter()
                r = await client.post("/v1/plan", content=body.content, headers=body.headers)
                recs.append(_record(body, t0, t, r))
                if r.status_code == 503:
                    await asyncio.sleep(0.02)

        await asyncio.gather(*(worker() for _ in range(concurrency)))
    return recs


def pct(values: list[float], q: float) -> float | None:
    return round(float(np.percentile(values, q)), 1) if values else None


def summarize(records: list[Record], wall_s: float) -> dict[str, Any]:
    """Counts per status and per kind, and latency percentiles of the answered plans and of
    the shed requests."""
    by_status: dict[str, int] = {}
    for r in records:
        by_status[str(r.status)] = by_status.get(str(r.status), 0) + 1
    ok = [r for r in records if r.status == 200]
    shed = [r for r in records if r.status == 503]
    kinds: dict[str, dict[str, int]] = {}
    for r in records:
        k = kinds.setdefault(f"{r.kind}/{r.name}/{r.enc}", {})
        k[str(r.status)] = k.get(str(r.status), 0) + 1
    return {
        "requests": len(records),
        "rate_sent": round(len(records) / wall_s, 2) if wall_s else None,
        "plans_per_s": round(len(ok) / wall_s, 2) if wall_s else None,
        "statuses": by_status,
        "errors_5xx_other_than_503": sum(1 for r in records if r.status >= 500 and r.status != 503),
        "timeouts_or_transport_errors": sum(1 for r in records if r.status == 0),
        "ok_p50_ms": pct([r.latency_ms for r in ok], 50),
        "ok_p99_ms": pct([r.latency_ms for r in ok], 99),
        "ok_server_total_p50_ms": pct([r.server_total_ms for r in ok if r.server_total_ms], 50),
        "ok_server_total_p99_ms": pct([r.server_total_ms for r in ok if r.server_total_ms], 99),
        "shed_p50_ms": pct([r.latency_ms for r in shed], 50),
        "shed_p99_ms": pct([r.latency_ms for r in shed], 99),
        "shed_without_retry_after": sum(1 for r in shed if not r.retry_after),
        "by_body": kinds,
    }
