"""Benchmark of the planning service over loopback: a real uvicorn, before and after #19.

    .venv/bin/python bench/service.py            # full run (~6-8 min on 2 cores)
    .venv/bin/python bench/service.py --quick    # a smoke run

Scenes: ``av2`` (default), the real Argoverse 2 frames of ``../shared/data`` (every frame with
history, 14-40 agents, ~55 lanes, 400 samples, cycled); ``arterial``, a synthetic urban
arterial (400 samples, 32 agents, 128 map polylines); ``light``, a light reference scene
(3 vehicles, 100 samples: the HTTP layer's floor). Both answer levels are timed: ``trajectory``
(the exact lazy selection) and ``summary`` (every sample's cost and risk).

Before / after in one run (``--kernels numpy compiled``): one single-worker server per
variant (``RISKMAP_KERNELS=numpy``: the numpy kernels and full evaluation, i.e. the code before
#19 for ``summary``; the default: the compiled kernels), both up at once, and the sequential
scenarios send each request to every variant in turn, so that the machine's load weighs on both
alike. The concurrent scenarios (4 and 8 requests in flight, httpx async clients) run on the
last variant with 1 and 2 workers. Each scenario is a fixed count of requests under a time cap;
reported: client-side latency percentiles, throughput, the server's per-stage medians (from
the response ``timing_ms``), the transport share (client latency minus the server's total),
the statuses and sample counts (the service lowers the sample count when the 100 ms budget
would be exceeded: ``degraded``), and the RSS of every uvicorn worker. It prints a table and
writes ``bench/results/service.json`` with the machine's description and load averages.
Targets (issue #19) are reported as PASS/MISS; the script never fails on them.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import httpx
import msgpack
import numpy as np
import orjson

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from clients.local_service import LocalService  # noqa: E402
from riskmap.contract import TIMING_KEYS  # noqa: E402
from riskmap.machine import machine_info  # noqa: E402
from riskmap.synthetic import LANE_WIDTH, straight_road  # noqa: E402

ORIGIN = (4000.0, -1400.0)
HEADING = 0.7
INTERSECTIONS = (-65.0, 35.0, 85.0, 135.0, 185.0)
STAGES = TIMING_KEYS
AV2_DIR = ROOT.parent / "shared" / "data" / "av2" / "motion_forecasting"
KERNEL_VARIANTS = {"numpy": {"RISKMAP_KERNELS": "numpy"}, "compiled": {}}
TARGETS = {  # issue #19, on the AV2 frames, JSON, client side
    "trajectory_seq_p50_ms": 15.0,
    "trajectory_seq_p99_ms": 30.0,
    "summary_seq_p50_ms": 25.0,
    "summary_seq_p99_ms": 45.0,
    "two_workers_rps": 100.0,
    "two_workers_p99_ms": 60.0,
    "rss_mb_per_worker": 400.0,
}


# ---------------------------------------------------------------------------------------------
# The scene
# ---------------------------------------------------------------------------------------------
def _to_map(pts: np.ndarray) -> list[list[float]]:
    c, s = np.cos(HEADING), np.sin(HEADING)
    p = np.asarray(pts, dtype=float)
    x = ORIGIN[0] + c * p[:, 0] - s * p[:, 1]
    y = ORIGIN[1] + s * p[:, 0] + c * p[:, 1]
    return np.column_stack((x, y)).tolist()


def _box(x: float, y: float, length: float, width: float) -> np.ndarray:
    return np.array(
        [
            [x - length / 2, y - width / 2],
            [x + length / 2, y - width / 2],
            [x + length / 2, y + width / 2],
            [x - length / 2, y + width / 2],
        ]
    )


def _agents() -> list[dict[str, Any]]:
    """32 road users: 24 vehicles (two lanes each way), 5 pedestrians, 3 cyclists."""
    out: list[dict[str, Any]] = []
    same = {1: [-40.0, -18.0, 22.0, 45.0, 70.0, 98.0, 125.0], 0: [-30.0, -8.0, 15.0, 38.0]}
    same[0] += [62.0, 90.0, 120.0]
    for lane, xs in same.items():
        for x in xs:
            out.append({"x": x, "y": lane * LANE_WIDTH, "vx": 9.0 + 0.3 * (x % 3)})
    for lane, xs in {
        2: [10.0, 40.0, 75.0, 110.0, 150.0],
        3: [-20.0, 25.0, 60.0, 95.0, 140.0],
    }.items():
        for x in xs:
            out.append({"x": x, "y": lane * LANE_WIDTH, "vx": -11.0})
    curb_r, curb_l = -LANE_WIDTH / 2, 3 * LANE_WIDTH + LANE_WIDTH / 2
    peds = [(18.0, curb_r - 2.5, 1.3), (52.0, curb_r - 2.8, -1.1), (95.0, curb_l + 2.5, 1.2)]
    peds += [(70.0, curb_l + 2.7, -1.4)]
    for x, y, vx in peds:
        out.append({"x": x, "y": y, "vx": vx, "type": "pedestrian", "length": 0.6, "width": 0.6})
    out.append(
        {"x": 47.0, "y": curb_r - 1.5, "vx": 0.0, "type": "pedestrian", "length": 0.6, "width": 0.6}
    )
    for x in (28.0, 66.0, 104.0):
        out.append({"x": x, "y": -1.1, "vx": 5.0, "type": "cyclist", "length": 1.8, "width": 0.7})
    for k, a in enumerate(out):
        a["id"] = f"a{k}"
    assert len(out) == 32
    return out


def light_request() -> dict[str, Any]:
    """A light reference scene (3 vehicles ahead, 100 samples): the HTTP layer's floor."""
    agents = [
        {"id": "lead", "x": 30.0, "y": LANE_WIDTH, "vx": 9.0},
        {"id": "left", "x": -20.0, "y": 0.0, "vx": 10.0},
        {"id": "right", "x": 50.0, "y": 2 * LANE_WIDTH, "vx": 9.0},
    ]
    doc = straight_road(
        lanes=3, ego_lane=1, agents=agents, origin=ORIGIN, heading=HEADING, num_samples=100
    )
    return orjson.loads(orjson.dumps(doc, option=orjson.OPT_SERIALIZE_NUMPY))


def av2_requests(folder: Path, num_samples: int = 400) -> list[dict[str, Any]]:
    """The plan-v1 request of every frame with 16 steps of history in each AV2 scenario under
    ``folder`` (empty where the data is absent)."""
    from riskmap.extract import extract_request, frames_with_history
    from riskmap.io.av2 import read_av2_scenario

    docs = []
    for d in sorted(p for p in folder.glob("*") if p.is_dir()) if folder.is_dir() else []:
        scene = read_av2_scenario(d)
        for k in frames_with_history(scene, history=16, horizon=None):
            doc = extract_request(scene, k, num_samples=num_samples)
            docs.append(orjson.loads(orjson.dumps(doc, option=orjson.OPT_SERIALIZE_NUMPY)))
    return docs


def with_level(doc: dict[str, Any], level: str) -> dict[str, Any]:
    """The request with ``options.return`` set to ``level``."""
    out = dict(doc)
    out["options"] = {**doc.get("options", {}), "return": level}
    return out


def bench_request(num_samples: int = 400) -> dict[str, Any]:
    """The benchmark's plan-v1 request (32 agents, 128 map polylines) in a city frame."""
    doc = straight_road(
        lanes=4,
        ego_lane=1,
        ego_speed=10.0,
        length=250.0,
        agents=_agents(),
        origin=ORIGIN,
        heading=HEADING,
        num_samples=num_samples,
    )
    m = doc["map"]
    # lanes 2 and 3 carry oncoming traffic: context lanes, not route candidates
    m["lanes"] += [r for r in m["route"] if r["id"] in ("lane2", "lane3")]
    for r in m["lanes"]:
        r.pop("speed_limit", None)
    m["route"] = [r for r in m["route"] if r["id"] in ("lane1", "lane0")]
    lanes, crosswalks, lights, obstacles = m["lanes"], m["crosswalks"], m["traffic_lights"], []
    top = 4 * LANE_WIDTH - LANE_WIDTH / 2  # the road spans y in [-1.75, 12.25]
    for i, xi in enumerate(INTERSECTIONS):
        ys = np.linspace(-80.0, 90.0, 21)
        for j, dx in enumerate((-5.25, -1.75, 1.75, 5.25)):
            pts = np.column_stack((np.full_like(ys, xi + dx), ys))
            lanes.append({"id": f"x{i}-{j}", "centerline": _to_map(pts)})
        th = np.linspace(0.0, np.pi / 2, 10)
        for j, (cx, cy, r, a0) in enumerate(
            [
                (xi - 7.0, -8.0, 8.0, 0.0),
                (xi - 7.0, -8.0, 11.5, 0.0),
                (xi + 7.0, -8.0, 8.0, np.pi / 2),
                (xi + 7.0, -8.0, 11.5, np.pi / 2),
                (xi - 7.0, top + 6.0, 8.0, -np.pi / 2),
                (xi - 7.0, top + 6.0, 11.5, -np.pi / 2),
                (xi + 7.0, top + 6.0, 8.0, np.pi),
                (xi + 7.0, top + 6.0, 11.5, np.pi),
            ]
        ):
            arc = np.column_stack((cx + r * np.cos(th + a0), cy + r * np.sin(th + a0)))
            lanes.append({"id": f"t{i}-{j}", "centerline": _to_map(arc)})
        for j, x0 in enumerate((xi - 12.0, xi + 9.0)):  # across the arterial
            poly = np.array([[x0, -3.5], [x0 + 3.0, -3.5], [x0 + 3.0, top + 2.0], [x0, top + 2.0]])
            crosswalks.append({"id": f"cw{i}-{j}", "polygon": _to_map(poly)})
        for j, y0 in enumerate((-13.0, top + 10.0)):  # across the cross street
            poly = np.array(
                [[xi - 7.0, y0], [xi + 7.0, y0], [xi + 7.0, y0 + 3.0], [xi - 7.0, y0 + 3.0]]
            )
            crosswalks.append({"id": f"cw{i}-{j + 2}", "polygon": _to_map(poly)})
        stop_lines = [
            ([[xi - 14.0, -1.75], [xi - 14.0, 5.25]], "green"),  # ego direction
            ([[xi + 14.0, 5.25], [xi + 14.0, top]], "green"),  # oncoming
            ([[xi - 7.0, -15.0], [xi, -15.0]], "red"),  # cross street, both sides
            ([[xi, top + 14.0], [xi + 7.0, top + 14.0]], "red"),
        ]
        for j, (line, state) in enumerate(stop_lines):
            lights.append(
                {"id": f"tl{i}-{j}", "stop_line": _to_map(np.array(line)), "state": state}
            )
    # a delivery van double-parked at the right curb, three bollards at a crosswalk
    obstacles.append({"id": "van", "polygon": _to_map(_box(58.0, -2.95, 5.5, 2.2))})
    for k, x in enumerate((21.5, 23.0, 24.5)):
        obstacles.append({"id": f"bollard{k}", "polygon": _to_map(_box(x, -2.3, 0.3, 0.3))})
    m["static_obstacles"] = obstacles
    # driveways between the cross streets fill the map up to 128 polylines
    slots = [
        x for x in np.arange(-50.0, 240.0, 9.0) if min(abs(x - xi) for xi in INTERSECTIONS) > 18
    ]
    n_left = 128 - sum(len(v) for v in m.values())
    for k in range(n_left):
        x, side = float(sorted(slots, key=abs)[k // 2]), k % 2
        y0, y1 = (-LANE_WIDTH / 2, -LANE_WIDTH / 2 - 12.0) if side == 0 else (top, top + 12.0)
        pts = np.column_stack((np.full(5, x), np.linspace(y0, y1, 5)))
        lanes.append({"id": f"drive{k}", "centerline": _to_map(pts)})
    assert sum(len(v) for v in m.values()) == 128
    doc["request_id"] = "bench"
    return orjson.loads(orjson.dumps(doc, option=orjson.OPT_SERIALIZE_NUMPY))


# ---------------------------------------------------------------------------------------------
# The server
# ---------------------------------------------------------------------------------------------
class ServerProcess:
    """``python -m service`` with N workers on a loopback port (a :class:`LocalService`)."""

    def __init__(
        self, workers: int, log_dir: Path, extra_env: dict[str, str], name: str = ""
    ) -> None:
        self.workers = workers
        self.service = LocalService.start(
            extra_env, log=log_dir / f"service-{name}{workers}w.log", workers=workers
        )
        self.port = self.service.port
        self.url = self.service.url
        self.log = self.service.log
        self.proc = self.service.proc

    def wait_ready(self, timeout: float = 60.0) -> None:
        """Wait until every worker logged its warm-up and ``/readyz`` answers 200."""
        self.service.wait_ready(
            timeout,
            interval=0.2,
            request_timeout=2.0,
            condition=lambda: self.service.log_text().count("warm-up done") >= self.workers,
        )

    def worker_pids(self) -> list[int]:
        """The uvicorn worker processes (the service process itself with one worker)."""
        if self.workers == 1:
            return [self.proc.pid]
        pids = []
        for d in Path("/proc").iterdir():
            if not d.name.isdigit():
                continue
            try:
                stat = (d / "stat").read_text()
                ppid = int(stat.rsplit(")", 1)[1].split()[1])
                cmd = (d / "cmdline").read_bytes()
            except (OSError, ValueError, IndexError):
                continue
            if ppid == self.proc.pid and b"resource_tracker" not in cmd:
                pids.append(int(d.name))
        return sorted(pids)

    def stop(self) -> None:
        """Terminate the service, kill it after 15 s."""
        self.service.stop(timeout=15.0)


def rss_mb(pid: int) -> float:
    try:
        import psutil  # optional

        return psutil.Process(pid).memory_info().rss / 2**20
    except ImportError:
        pass
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    return float("nan")


# ---------------------------------------------------------------------------------------------
# Load
# ---------------------------------------------------------------------------------------------
def _decode(content: bytes, ct: str) -> Any:
    return msgpack.unpackb(content) if "msgpack" in ct else orjson.loads(content)


async def run_load(
    url: str,
    bodies: list[bytes],
    ctype: str,
    concurrency: int,
    count: int,
    cap_s: float,
    warm: int = 10,
) -> dict[str, Any]:
    """``count`` requests (cycling through ``bodies``), ``concurrency`` in flight."""
    headers = {"content-type": ctype}
    limits = httpx.Limits(max_connections=concurrency, max_keepalive_connections=concurrency)
    async with httpx.AsyncClient(base_url=url, timeout=30.0, limits=limits) as client:
        for i in range(warm):  # connections, caches and the server's estimate settle
            body = bodies[i % len(bodies)]
            (await client.post("/v1/plan", content=body, headers=headers)).raise_for_status()
        latencies: list[float] = []
        answers: list[tuple[int, bytes, str]] = []
        shed = 0
        issued = 0
        t_end = time.perf_counter() + cap_s

        async def worker() -> None:
            nonlocal issued, shed
            while issued < count and time.perf_counter() < t_end:
                body = bodies[issued % len(bodies)]
                issued += 1  # reserve one of the count before awaiting
                t0 = time.perf_counter()
                r = await client.post("/v1/plan", content=body, headers=headers)
                if r.status_code == 503:  # shed: back off as Retry-After says, as a client would
                    issued -= 1
                    shed += 1
                    await asyncio.sleep(min(float(r.headers.get("retry-after", 1)), 1.0))
                    continue
                latencies.append((time.perf_counter() - t0) * 1e3)
                answers.append((r.status_code, r.content, r.headers.get("content-type", "")))

        t0 = time.perf_counter()
        await asyncio.gather(*(worker() for _ in range(concurrency)))
        wall = time.perf_counter() - t0
    return summarize_answers(latencies, answers, wall, shed)


async def run_alternating(
    urls: dict[str, str], bodies: list[bytes], ctype: str, count: int, cap_s: float, warm: int = 10
) -> dict[str, dict[str, Any]]:
    """Sequential requests, each body sent to every server in turn (``urls``: variant -> URL):
    the variants see the same requests under the same load. Results per variant."""
    headers = {"content-type": ctype}
    clients = {v: httpx.AsyncClient(base_url=u, timeout=30.0) for v, u in urls.items()}
    lat: dict[str, list[float]] = {v: [] for v in urls}
    ans: dict[str, list[tuple[int, bytes, str]]] = {v: [] for v in urls}
    try:
        for i in range(warm):
            for c in clients.values():
                body = bodies[i % len(bodies)]
                (await c.post("/v1/plan", content=body, headers=headers)).raise_for_status()
        t_end = time.perf_counter() + cap_s
        wall = dict.fromkeys(urls, 0.0)
        for i in range(count):
            if time.perf_counter() > t_end:
                break
            body = bodies[i % len(bodies)]
            for v, c in clients.items():
                t0 = time.perf_counter()
                r = await c.post("/v1/plan", content=body, headers=headers)
                dt = time.perf_counter() - t0
                wall[v] += dt
                lat[v].append(dt * 1e3)
                ans[v].append((r.status_code, r.content, r.headers.get("content-type", "")))
    finally:
        for c in clients.values():
            await c.aclose()
    return {v: summarize_answers(lat[v], ans[v], wall[v], 0) for v in urls}


def summarize_answers(
    latencies: list[float], answers: list[tuple[int, bytes, str]], wall: float, shed: int
) -> dict[str, Any]:
    """Percentiles, throughput, the server's stage medians, transport, statuses, samples."""
    stages: dict[str, list[float]] = {s: [] for s in STAGES}
    transport: list[float] = []
    statuses: dict[str, int] = {}
    samples: list[int] = []
    for latency, (code, content, ct) in zip(latencies, answers, strict=True):
        if code != 200:
            statuses[str(code)] = statuses.get(str(code), 0) + 1
            continue
        doc = _decode(content, ct)
        statuses[doc["status"]] = statuses.get(doc["status"], 0) + 1
        if "samples" in doc:
            samples.append(doc["samples"]["count"])
        for s in STAGES:
            stages[s].append(doc["timing_ms"][s])
        transport.append(latency - doc["timing_ms"]["total"])
    lat = np.asarray(latencies)
    return {
        "requests": len(latencies),
        "wall_s": round(wall, 3),
        "rps": round(len(latencies) / wall, 2),
        "p50_ms": round(float(np.percentile(lat, 50)), 2),
        "p95_ms": round(float(np.percentile(lat, 95)), 2),
        "p99_ms": round(float(np.percentile(lat, 99)), 2),
        "max_ms": round(float(lat.max()), 2),
        "stage_median_ms": {
            **{s: round(statistics.median(v), 3) if v else None for s, v in stages.items()},
            "transport": round(statistics.median(transport), 3) if transport else None,
        },
        "statuses": statuses,
        "shed_503": shed,
        "samples_median": int(statistics.median(samples)) if samples else None,
        "samples_min": min(samples) if samples else None,
    }


# ---------------------------------------------------------------------------------------------
# Report
# ---------------------------------------------------------------------------------------------
def machine() -> dict[str, Any]:
    """:func:`riskmap.machine.machine_info` and the web stack's versions."""
    import fastapi
    import uvicorn

    return {
        **machine_info(),
        "fastapi": fastapi.__version__,
        "uvicorn": uvicorn.__version__,
        "note": "client and server share the same cores over loopback",
    }


def table(results: list[dict[str, Any]]) -> str:
    cols = (
        f"{'scene':<8} {'variant':>8} {'level':>10} {'w':>1} {'enc':>7} {'conc':>4} {'n':>4} "
        f"{'req/s':>6} {'p50':>6} {'p95':>6} {'p99':>6} {'max':>6} | {'trans':>5} {'dec':>5} "
        f"{'ctx':>5} {'inf':>5} {'plan':>6} {'enc':>5} {'tot':>6} | {'samples':>7} "
        f"{'status':<24} {'RSS MB':>7}"
    )
    lines = [cols, "-" * len(cols)]

    def f(x: float | None, w: int, d: int) -> str:
        return f"{'-':>{w}}" if x is None else f"{x:>{w}.{d}f}"

    for r in results:
        s = r["stage_median_ms"]
        st = ",".join(f"{k}:{v}" for k, v in sorted(r["statuses"].items()))
        st += f",shed:{r['shed_503']}" if r["shed_503"] else ""
        rss = "/".join(f"{x:.0f}" for x in r["rss_mb"])
        samples = "-" if r["samples_median"] is None else str(r["samples_median"])
        lines.append(
            f"{r['scene']:<8} {r['variant']:>8} {r['level']:>10} {r['workers']:>1} "
            f"{r['encoding']:>7} {r['concurrency']:>4} {r['requests']:>4} {r['rps']:>6.1f} "
            f"{r['p50_ms']:>6.1f} {r['p95_ms']:>6.1f} {r['p99_ms']:>6.1f} {r['max_ms']:>6.1f} | "
            f"{f(s['transport'], 5, 2)} {f(s['decode'], 5, 2)} {f(s['context'], 5, 2)} "
            f"{f(s['inference'], 5, 2)} {f(s['planning'], 6, 1)} {f(s['encode'], 5, 2)} "
            f"{f(s['total'], 6, 1)} | {samples:>7} {st:<24} {rss:>7}"
        )
    return "\n".join(lines)


def verdicts(results: list[dict[str, Any]], variant: str) -> dict[str, dict[str, Any]]:
    """PASS / MISS of the issue's targets, on the AV2 rows of ``variant`` (the 'after')."""
    rows = [r for r in results if r["scene"] == "av2" and r["variant"] == variant]
    out: dict[str, dict[str, Any]] = {}
    for level in ("trajectory", "summary"):
        seq = [
            r
            for r in rows
            if r["workers"] == 1
            and r["concurrency"] == 1
            and r["encoding"] == "json"
            and r["level"] == level
        ]
        for r in seq:
            p50, p99 = TARGETS[f"{level}_seq_p50_ms"], TARGETS[f"{level}_seq_p99_ms"]
            degraded = r["statuses"].get("degraded", 0)
            ok = r["p50_ms"] <= p50 and r["p99_ms"] <= p99 and degraded == 0
            out[f"1 worker sequential JSON {level}: p50 <= {p50:g} ms, p99 <= {p99:g} ms, "
                "none degraded"] = {
                "measured": f"p50 {r['p50_ms']} ms, p99 {r['p99_ms']} ms, {degraded} degraded",
                "verdict": "PASS" if ok else "MISS",
            }  # fmt: skip
    two = [r for r in rows if r["workers"] == 2 and r["concurrency"] > 1]
    if two:
        fit = [r for r in two if r["p99_ms"] <= TARGETS["two_workers_p99_ms"]]
        best = max(fit or two, key=lambda r: r["rps"])
        ok = bool(fit) and best["rps"] >= TARGETS["two_workers_rps"]
        out["2 workers: >= 100 req/s at p99 <= 60 ms"] = {
            "measured": (
                f"best {best['rps']} req/s at p99 {best['p99_ms']} ms ({best['level']}, "
                f"{best['encoding']}, {best['concurrency']} in flight)"
            ),
            "verdict": "PASS" if ok else "MISS",
        }
    rss = max((x for r in rows for x in r["rss_mb"]), default=float("nan"))
    out["RSS <= 400 MB per worker"] = {
        "measured": f"max {rss:.0f} MB",
        "verdict": "PASS" if rss <= TARGETS["rss_mb_per_worker"] else "MISS",
    }
    return out


def side_by_side(results: list[dict[str, Any]], variants: list[str]) -> list[str]:
    """p50 / p99 of the sequential rows of every variant, per scene and level."""
    if len(variants) < 2:
        return []
    lines = [f"sequential p50 / p99 ms side by side ({' -> '.join(variants)}):"]
    keys = sorted(
        {(r["scene"], r["level"], r["encoding"]) for r in results if r["concurrency"] == 1}
    )
    for scene, level, enc in keys:
        got = [
            next(
                (
                    r
                    for r in results
                    if (r["scene"], r["level"], r["encoding"], r["variant"])
                    == (scene, level, enc, v)
                    and r["concurrency"] == 1
                    and r["workers"] == 1
                ),
                None,
            )
            for v in variants
        ]
        if not all(got):
            continue
        cells = [f"{r['variant']} {r['p50_ms']:.1f} / {r['p99_ms']:.1f}" for r in got]  # type: ignore[index]
        speed = got[0]["p50_ms"] / got[-1]["p50_ms"]  # type: ignore[index]
        lines.append(
            f"  {scene:<8} {level:>10} {enc:>7}: " + "  ".join(cells) + f"  (p50 x{speed:.1f})"
        )
    return lines


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenes", nargs="+", default=["av2", "arterial", "light"])
    ap.add_argument("--levels", nargs="+", default=["trajectory", "summary"])
    ap.add_argument(
        "--kernels",
        nargs="+",
        choices=list(KERNEL_VARIANTS),
        default=list(KERNEL_VARIANTS),
        help="variants timed side by side (sequential rows); the last one also runs concurrent",
    )
    ap.add_argument("--workers", type=int, nargs="+", default=[1, 2], help="concurrent rows")
    ap.add_argument("--encodings", nargs="+", default=["json", "msgpack"])
    ap.add_argument("--concurrency", type=int, nargs="+", default=[4, 8])
    ap.add_argument("--sequential", type=int, default=200, help="requests, sequential scenario")
    ap.add_argument("--concurrent", type=int, default=400, help="requests, concurrent scenario")
    ap.add_argument("--cap", type=float, default=40.0, help="time cap per scenario, s")
    ap.add_argument("--quick", action="store_true", help="30/60 requests, 10 s cap")
    ap.add_argument("--budget-ms", type=float, help="RISKMAP_BUDGET_MS (default: the service's)")
    ap.add_argument("--av2-dir", type=Path, default=AV2_DIR, help="AV2 scenarios (folders)")
    ap.add_argument("--out", type=Path, default=ROOT / "bench" / "results" / "service.json")
    args = ap.parse_args(argv)
    if args.quick:
        args.sequential, args.concurrent, args.cap = 30, 60, 10.0
    docs: dict[str, list[dict[str, Any]]] = {}
    for scene in args.scenes:
        if scene == "av2":
            docs[scene] = av2_requests(args.av2_dir)
            if not docs[scene]:
                print(
                    f"no AV2 frames under {args.av2_dir}: the av2 scene is skipped", file=sys.stderr
                )
                del docs[scene]
        elif scene == "arterial":
            docs[scene] = [bench_request()]
        elif scene == "light":
            docs[scene] = [light_request()]
        else:
            raise SystemExit(f"unknown scene {scene!r} (av2, arterial, light)")
    bodies: dict[tuple[str, str, str], tuple[list[bytes], str]] = {}
    for scene, ds in docs.items():
        for level in args.levels:
            leveled = [with_level(d, level) for d in ds]
            bodies[scene, level, "json"] = ([orjson.dumps(d) for d in leveled], "application/json")
            bodies[scene, level, "msgpack"] = (
                [msgpack.packb(d) for d in leveled],
                "application/msgpack",
            )
    results: list[dict[str, Any]] = []
    load_start = os.getloadavg()
    base_env = {} if args.budget_ms is None else {"RISKMAP_BUDGET_MS": str(args.budget_ms)}

    def record(res: dict[str, Any], **labels: Any) -> None:
        res.update(labels)
        results.append(res)
        print(
            f"  {labels['scene']} {labels['variant']} {labels['level']} {labels['workers']}w "
            f"{labels['encoding']:>7} c={labels['concurrency']}: {res['rps']} req/s, "
            f"p50 {res['p50_ms']} ms, p99 {res['p99_ms']} ms",
            file=sys.stderr,
        )

    with tempfile.TemporaryDirectory() as tmp:
        # sequential, one worker per variant, every request to each variant in turn
        servers = {
            v: ServerProcess(1, Path(tmp), {**base_env, **KERNEL_VARIANTS[v]}, name=f"{v}-")
            for v in args.kernels
        }
        try:
            for server in servers.values():
                server.wait_ready()
            urls = {v: srv.url for v, srv in servers.items()}
            for (scene, level, enc), (blist, ctype) in bodies.items():
                if enc not in args.encodings or (scene == "light" and enc != "json"):
                    continue
                out = asyncio.run(run_alternating(urls, blist, ctype, args.sequential, args.cap))
                for v, res in out.items():
                    rss = [round(rss_mb(p), 1) for p in servers[v].worker_pids()]
                    record(res, scene=scene, variant=v, level=level, workers=1, encoding=enc,
                           concurrency=1, body_bytes=int(np.mean([len(b) for b in blist])),
                           rss_mb=rss)  # fmt: skip
        finally:
            for server in servers.values():
                server.stop()
        # concurrent load on the last variant (the 'after')
        after = args.kernels[-1]
        for workers in args.workers:
            server = ServerProcess(
                workers, Path(tmp), {**base_env, **KERNEL_VARIANTS[after]}, name=f"{after}-"
            )
            try:
                server.wait_ready()
                pids = server.worker_pids()
                for (scene, level, enc), (blist, ctype) in bodies.items():
                    if scene != "av2" or enc not in args.encodings:
                        continue
                    for conc in args.concurrency:
                        res = asyncio.run(
                            run_load(server.url, blist, ctype, conc, args.concurrent, args.cap)
                        )
                        record(res, scene=scene, variant=after, level=level, workers=workers,
                               encoding=enc, concurrency=conc,
                               body_bytes=int(np.mean([len(b) for b in blist])),
                               rss_mb=[round(rss_mb(p), 1) for p in pids])  # fmt: skip
            finally:
                server.stop()
    report = {
        "scenes": {
            scene: {
                "requests": len(ds),
                "agents_median": int(np.median([len(d["agents"]) for d in ds])),
                "map_polylines_median": int(
                    np.median([sum(len(v) for v in d["map"].values()) for d in ds])
                ),
                "json_bytes_median": int(np.median([len(orjson.dumps(d)) for d in ds])),
            }
            for scene, ds in docs.items()
        },
        "machine": {
            **machine(),
            "load_avg_1min_start_end": [round(load_start[0], 2), round(os.getloadavg()[0], 2)],
        },
        "budget_ms": args.budget_ms or 100.0,
        "variants": {v: KERNEL_VARIANTS[v] for v in args.kernels},
        "targets": TARGETS,
        "results": results,
        "verdicts": verdicts(results, args.kernels[-1]),
    }
    print(table(results))
    for line in side_by_side(results, args.kernels):
        print(line)
    m = report["machine"]
    print(
        f"\n{m['processor']}, {m['cpu_count']} cores; 1-min load average at start/end: "
        f"{m['load_avg_1min_start_end']} (other processes share the cores)"
    )
    for name, v in report["verdicts"].items():
        print(f"{v['verdict']:<5} {name}: {v['measured']}")
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(report, indent=2))
    print(f"\nwrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
