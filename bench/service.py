"""Benchmark of the planning service over loopback: a real uvicorn, 1 then 2 workers.

    .venv/bin/python bench/service.py            # full run (~3-4 min on 2 cores)
    .venv/bin/python bench/service.py --quick    # a smoke run

The scene is an urban arterial: 400 samples, 32 agents (vehicles in both directions at normal
headways, pedestrians on the sidewalks, cyclists at the curb), 128 map polylines (route, lanes,
four signalised cross streets with turn connectors, crosswalks, stop lines, parked cars). For
each worker count and encoding it runs a sequential scenario and two concurrent ones (4 and 8
requests in flight, httpx async clients), each a fixed count of requests under a time cap, and
reports client-side latency percentiles, throughput, the server's per-stage medians (from the
response ``timing_ms``), the statuses and sample counts (the service lowers the sample count
when the 100 ms budget would be exceeded), and the RSS of every uvicorn worker. It prints a
table and writes ``bench/results/service.json`` with the machine's description. Targets are
reported as PASS/MISS; the script never fails on them.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import platform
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
from riskmap.synthetic import LANE_WIDTH, straight_road  # noqa: E402

ORIGIN = (4000.0, -1400.0)
HEADING = 0.7
INTERSECTIONS = (-65.0, 35.0, 85.0, 135.0, 185.0)
STAGES = ("decode", "context", "inference", "planning", "encode", "total")
TARGETS = {
    "one_worker_seq_p50_ms": 15.0,
    "one_worker_seq_p99_ms": 30.0,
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

    def __init__(self, workers: int, log_dir: Path, extra_env: dict[str, str]) -> None:
        self.workers = workers
        self.service = LocalService.start(
            extra_env, log=log_dir / f"service-{workers}w.log", workers=workers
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
    url: str, body: bytes, ctype: str, concurrency: int, count: int, cap_s: float, warm: int = 10
) -> dict[str, Any]:
    headers = {"content-type": ctype}
    limits = httpx.Limits(max_connections=concurrency, max_keepalive_connections=concurrency)
    async with httpx.AsyncClient(base_url=url, timeout=30.0, limits=limits) as client:
        for _ in range(warm):  # connections, caches and the server's estimate settle
            (await client.post("/v1/plan", content=body, headers=headers)).raise_for_status()
        latencies: list[float] = []
        answers: list[tuple[int, bytes, str]] = []
        shed = 0
        issued = 0
        t_end = time.perf_counter() + cap_s

        async def worker() -> None:
            nonlocal issued, shed
            while issued < count and time.perf_counter() < t_end:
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
    stages: dict[str, list[float]] = {s: [] for s in STAGES}
    statuses: dict[str, int] = {}
    samples: list[int] = []
    for code, content, ct in answers:
        if code != 200:
            statuses[str(code)] = statuses.get(str(code), 0) + 1
            continue
        doc = _decode(content, ct)
        statuses[doc["status"]] = statuses.get(doc["status"], 0) + 1
        samples.append(doc["samples"]["count"])
        for s in STAGES:
            stages[s].append(doc["timing_ms"][s])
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
            s: round(statistics.median(v), 3) if v else None for s, v in stages.items()
        },
        "statuses": statuses,
        "shed_503": shed,
        "samples_median": int(statistics.median(samples)) if samples else 0,
        "samples_min": min(samples) if samples else 0,
    }


# ---------------------------------------------------------------------------------------------
# Report
# ---------------------------------------------------------------------------------------------
def machine() -> dict[str, Any]:
    model = next(
        (
            ln.split(":", 1)[1].strip()
            for ln in Path("/proc/cpuinfo").read_text().splitlines()
            if ln.startswith("model name")
        ),
        platform.processor(),
    )
    mem = next(
        (
            int(ln.split()[1]) / 2**20
            for ln in Path("/proc/meminfo").read_text().splitlines()
            if ln.startswith("MemTotal")
        ),
        float("nan"),
    )
    import fastapi
    import uvicorn

    return {
        "cpu": model,
        "cores": os.cpu_count(),
        "memory_gib": round(mem, 1),
        "platform": platform.platform(),
        "python": platform.python_version(),
        "numpy": np.__version__,
        "fastapi": fastapi.__version__,
        "uvicorn": uvicorn.__version__,
        "note": "client and server share the same cores over loopback",
    }


def table(results: list[dict[str, Any]]) -> str:
    cols = (
        f"{'scene':<8} {'workers':>7} {'enc':>7} {'conc':>4} {'n':>4} {'req/s':>7} {'p50':>7} "
        f"{'p95':>7} {'p99':>7} {'max':>7} | {'dec':>5} {'ctx':>5} {'inf':>5} {'plan':>6} "
        f"{'enc':>5} {'tot':>6} | {'samples':>7} {'status':<26} {'RSS MB':>9}"
    )
    lines = [cols, "-" * len(cols)]
    for r in results:
        s = r["stage_median_ms"]
        st = ",".join(f"{k}:{v}" for k, v in sorted(r["statuses"].items()))
        st += f",shed:{r['shed_503']}" if r["shed_503"] else ""
        rss = "/".join(f"{x:.0f}" for x in r["rss_mb"])
        lines.append(
            f"{r['scene']:<8} {r['workers']:>7} {r['encoding']:>7} {r['concurrency']:>4} "
            f"{r['requests']:>4} {r['rps']:>7.1f} {r['p50_ms']:>7.1f} {r['p95_ms']:>7.1f} "
            f"{r['p99_ms']:>7.1f} {r['max_ms']:>7.1f} | {s['decode']:>5.2f} {s['context']:>5.2f} "
            f"{s['inference']:>5.2f} {s['planning']:>6.1f} {s['encode']:>5.2f} {s['total']:>6.1f}"
            f" | {r['samples_median']:>7} {st:<26} {rss:>9}"
        )
    return "\n".join(lines)


def verdicts(results: list[dict[str, Any]]) -> dict[str, dict[str, Any]]:
    results = [r for r in results if r["scene"] == "arterial"]
    seq1 = [r for r in results if r["workers"] == 1 and r["concurrency"] == 1]
    two = [r for r in results if r["workers"] == 2 and r["concurrency"] > 1]
    out: dict[str, dict[str, Any]] = {}
    for r in seq1:
        ok = r["p50_ms"] <= TARGETS["one_worker_seq_p50_ms"]
        ok = ok and r["p99_ms"] <= TARGETS["one_worker_seq_p99_ms"]
        out[f"1 worker sequential {r['encoding']}: p50 <= 15 ms and p99 <= 30 ms"] = {
            "measured": f"p50 {r['p50_ms']} ms, p99 {r['p99_ms']} ms",
            "verdict": "PASS" if ok else "MISS",
        }
    if two:
        fit = [r for r in two if r["p99_ms"] <= TARGETS["two_workers_p99_ms"]]
        best = max(fit or two, key=lambda r: r["rps"])
        ok = bool(fit) and best["rps"] >= TARGETS["two_workers_rps"]
        out["2 workers: >= 100 req/s at p99 <= 60 ms"] = {
            "measured": (
                f"best {best['rps']} req/s at p99 {best['p99_ms']} ms "
                f"({best['encoding']}, {best['concurrency']} in flight)"
            ),
            "verdict": "PASS" if ok else "MISS",
        }
    rss = max((x for r in results for x in r["rss_mb"]), default=float("nan"))
    out["RSS <= 400 MB per worker"] = {
        "measured": f"max {rss:.0f} MB",
        "verdict": "PASS" if rss <= TARGETS["rss_mb_per_worker"] else "MISS",
    }
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--workers", type=int, nargs="+", default=[1, 2])
    ap.add_argument("--encodings", nargs="+", default=["json", "msgpack"])
    ap.add_argument("--concurrency", type=int, nargs="+", default=[1, 4, 8])
    ap.add_argument("--sequential", type=int, default=200, help="requests, sequential scenario")
    ap.add_argument("--concurrent", type=int, default=400, help="requests, concurrent scenario")
    ap.add_argument("--cap", type=float, default=20.0, help="time cap per scenario, s")
    ap.add_argument("--quick", action="store_true", help="30/60 requests, 10 s cap")
    ap.add_argument("--budget-ms", type=float, help="RISKMAP_BUDGET_MS (default: the service's)")
    ap.add_argument("--out", type=Path, default=ROOT / "bench" / "results" / "service.json")
    args = ap.parse_args(argv)
    if args.quick:
        args.sequential, args.concurrent, args.cap = 30, 60, 10.0
    doc = bench_request()
    light = light_request()
    bodies = {}
    for scene, d in (("arterial", doc), ("light", light)):
        bodies[scene, "json"] = (orjson.dumps(d), "application/json")
        bodies[scene, "msgpack"] = (msgpack.packb(d), "application/msgpack")
    results: list[dict[str, Any]] = []
    load_start = os.getloadavg()
    with tempfile.TemporaryDirectory() as tmp:
        for workers in args.workers:
            env = {} if args.budget_ms is None else {"RISKMAP_BUDGET_MS": str(args.budget_ms)}
            server = ServerProcess(workers, Path(tmp), env)
            try:
                server.wait_ready()
                pids = server.worker_pids()
                plan = [
                    ("arterial", enc, conc) for enc in args.encodings for conc in args.concurrency
                ]
                if workers == 1:  # the HTTP layer's floor, for reference (no verdict)
                    plan += [("light", enc, 1) for enc in args.encodings]
                for scene, enc, conc in plan:
                    body, ctype = bodies[scene, enc]
                    count = args.sequential if conc == 1 else args.concurrent
                    res = asyncio.run(run_load(server.url, body, ctype, conc, count, args.cap))
                    res.update(
                        scene=scene,
                        workers=workers,
                        encoding=enc,
                        concurrency=conc,
                        body_bytes=len(body),
                        rss_mb=[round(rss_mb(p), 1) for p in pids],
                    )
                    results.append(res)
                    print(
                        f"  {scene} {workers}w {enc:>7} c={conc}: {res['rps']} req/s, "
                        f"p50 {res['p50_ms']} ms, p99 {res['p99_ms']} ms",
                        file=sys.stderr,
                    )
            finally:
                server.stop()
    report = {
        "scene": {
            "num_samples": 400,
            "agents": len(doc["agents"]),
            "map_polylines": sum(len(v) for v in doc["map"].values()),
            "json_bytes": len(bodies["arterial", "json"][0]),
            "msgpack_bytes": len(bodies["arterial", "msgpack"][0]),
            "light": "reference rows: 3 vehicles ahead, 3 lanes, 100 samples (no verdict)",
        },
        "machine": {
            **machine(),
            "load_avg_1min_start_end": [round(load_start[0], 2), round(os.getloadavg()[0], 2)],
        },
        "budget_ms": args.budget_ms or 100.0,
        "targets": TARGETS,
        "results": results,
        "verdicts": verdicts(results),
    }
    print(table(results))
    m = report["machine"]
    print(
        f"\n{m['cpu']}, {m['cores']} cores; 1-min load average at start/end: "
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
