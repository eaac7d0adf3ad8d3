"""Soak: 10 minutes at ~70 % of capacity, valid, invalid and maximal requests in both encodings.

    .venv/bin/python bench/soak.py               # ~11 minutes
    .venv/bin/python bench/soak.py --minutes 1   # a short run

Starts ``python -m service`` (one worker, default settings and model) on a loopback port,
measures capacity (requests per second of the mix answered other than 503, 4 clients in a
closed loop for 30 s: the concurrency limit's ceiling), then sends Poisson arrivals at
``--load`` (0.7) of it for ``--minutes`` (open loop, ``bench/loadgen.py``): 70 % valid scenes
(arterial, light, the example), 20 % invalid (NaN, bad enums, 1025 agents, truncated JSON,
40 000 empty agents), 10 % maximal (2500 samples with ``full`` output, 128 agents or 128
polylines), sampling the worker's RSS every 2 s. Verdicts: no 5xx answer (503 included), no
timeout, and the RSS level of every minute (its median sample) within 10 % of the first
minute's; the peaks (maximal requests in flight) are reported beside it. Prints a table,
writes ``bench/results/soak.json``.
"""

from __future__ import annotations

import argparse
import asyncio
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "bench"))

from loadgen import bench_service, closed_loop, open_loop, request_pool, summarize, write_report  # noqa: E402

from clients.local_service import LocalService  # noqa: E402


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--minutes", type=float, default=10.0)
    ap.add_argument("--load", type=float, default=0.7, help="fraction of the measured capacity")
    ap.add_argument("--capacity-s", type=float, default=30.0)
    ap.add_argument(
        "--env", action="append", default=[], help="KEY=VALUE for the service (repeatable)"
    )
    args = ap.parse_args(argv)
    env = dict(kv.split("=", 1) for kv in args.env)
    pool = request_pool()
    tmp = tempfile.TemporaryDirectory(prefix="soak-")
    with tmp, LocalService.start(env, log=Path(tmp.name) / "service.log") as svc:
        svc.wait_ready(90.0)
        pid = svc.proc.pid
        print(f"capacity: 4 clients, closed loop, {args.capacity_s:g} s ...", flush=True)
        cap = asyncio.run(closed_loop(svc.url, pool, 4, args.capacity_s))
        cap_rate = sum(1 for r in cap if r.status != 503) / args.capacity_s  # answered, not shed
        cap_sum = summarize(cap, args.capacity_s)
        rate = args.load * cap_rate
        print(
            f"capacity {cap_rate:.1f} req/s; soak at {rate:.1f} req/s for {args.minutes:g} min",
            flush=True,
        )
        res = asyncio.run(open_loop(svc.url, pool, rate, args.minutes * 60.0, pid))
        tracebacks = svc.log_text().count("Traceback")
    s = summarize(res.records, res.wall_s)
    # the RSS level of each minute is its median sample (maximal requests in flight make
    # peaks of a few seconds); the first minute's level is the reference
    minutes = int(res.wall_s // 60.0)
    levels = [
        float(np.median([mb for t, mb in res.rss if m * 60.0 <= t < (m + 1) * 60.0] or [np.nan]))
        for m in range(max(minutes, 1))
    ]
    rss_1min = levels[0]
    later = [mb for t, mb in res.rss if t > 60.0]
    dev = max((abs(lv - rss_1min) / rss_1min for lv in levels[1:]), default=0.0)
    peak_dev = max((abs(mb - rss_1min) / rss_1min for mb in later), default=0.0)
    verdicts = {
        "no 5xx": s["errors_5xx_other_than_503"] == 0 and s["statuses"].get("503", 0) == 0,
        "no timeouts": s["timeouts_or_transport_errors"] == 0,
        "RSS level (median of each minute) within 10 % of the first minute's": dev <= 0.10,
    }
    out = {
        "command": "python bench/soak.py " + " ".join(argv if argv is not None else sys.argv[1:]),
        "machine": bench_service().machine(),
        "time": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()),
        "capacity_req_per_s": round(cap_rate, 2),
        "capacity_run": cap_sum,
        "rate_req_per_s": round(rate, 2),
        "minutes": args.minutes,
        "service_env": env,
        "sender_max_lag_s": round(res.lag_s, 3),
        "summary": s,
        "rss_mb_level_first_minute": round(rss_1min, 1),
        "rss_mb_level_per_minute": [round(lv, 1) for lv in levels],
        "rss_peak_deviation": round(peak_dev, 4),
        "rss_mb_min_max_after_1min": [round(min(later), 1), round(max(later), 1)]
        if later
        else None,
        "rss_level_max_deviation": round(dev, 4),
        "rss_samples": [(round(t, 1), round(mb, 1)) for t, mb in res.rss],
        "server_tracebacks": tracebacks,
        "verdicts": verdicts,
    }
    print(f"\n{'body':34} " + " ".join(f"{c:>6}" for c in ("200", "400", "422", "503", "other")))
    for name, counts in sorted(s["by_body"].items()):
        other = sum(v for k, v in counts.items() if k not in ("200", "400", "422", "503"))
        print(
            f"{name:34} "
            + " ".join(f"{counts.get(c, 0):6d}" for c in ("200", "400", "422", "503"))
            + f" {other:6d}"
        )
    print(
        f"\nrequests {s['requests']} at {s['rate_sent']} req/s; plans p50 {s['ok_p50_ms']} ms, "
        f"p99 {s['ok_p99_ms']} ms; 503 {s['statuses'].get('503', 0)}; RSS level per minute "
        f"{out['rss_mb_level_per_minute']} MB (max deviation {dev:.1%}), samples after 1 min "
        f"{out['rss_mb_min_max_after_1min']} MB (peak deviation {peak_dev:.1%}); "
        f"server tracebacks {tracebacks}"
    )
    return write_report("soak", out, verdicts)


if __name__ == "__main__":
    raise SystemExit(main())
