"""Overload: 3x capacity for 2 minutes, then recovery.

    .venv/bin/python bench/overload.py              # ~4 minutes
    .venv/bin/python bench/overload.py --seconds 30

Starts ``python -m service`` (one worker, default settings and model: 100 ms budget, 4 plans in
flight) on a loopback port; measures the sequential baseline of the valid scenes (30 requests)
and capacity (plans per second with 4 clients in a closed loop for 30 s), then sends Poisson
arrivals of the valid scenes (arterial, light, the example; JSON and msgpack) at ``--factor``
(3) times capacity for ``--seconds`` (120; open loop, ``bench/loadgen.py``), and after it the
same sequential baseline again. Verdicts: the accepted plans' p99 within the budget (the
server's ``total``, and the client-side latency shown beside it), every other answer a 503 with
``Retry-After`` given at once (server-side p99 at most 50 ms, from the service's
``riskmap_plan_answer_seconds`` histogram, since the load generator shares the cores and its own
latencies include its own queueing), no timeout (10 s), and recovery (every request of the
second baseline answered 200, its p50 within 25 % of the first). Prints a table,
writes ``bench/results/overload.json``.
"""

from __future__ import annotations

import argparse
import asyncio
import statistics
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import httpx

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "bench"))

from loadgen import (  # noqa: E402
    Body,
    bench_service,
    closed_loop,
    open_loop,
    request_pool,
    summarize,
    write_report,
)

from clients.local_service import LocalService  # noqa: E402

BUDGET_MS = 100.0


def answer_histogram(url: str) -> dict[str, dict[float, float]]:
    """Cumulative bucket counts of ``riskmap_plan_answer_seconds`` per status code."""
    from prometheus_client.parser import text_string_to_metric_families

    out: dict[str, dict[float, float]] = {}
    text = httpx.get(f"{url}/metrics", timeout=10.0).text
    for fam in text_string_to_metric_families(text):
        if fam.name != "riskmap_plan_answer_seconds":
            continue
        for smp in fam.samples:
            if smp.name.endswith("_bucket"):
                out.setdefault(smp.labels["code"], {})[float(smp.labels["le"])] = smp.value
    return out


def quantile_ms(before: dict[float, float], after: dict[float, float], q: float) -> float | None:
    """The upper edge (ms) of the bucket that holds the q-quantile of the answers between two
    scrapes (an upper bound of that quantile)."""
    edges = sorted(after)
    counts = [after[e] - before.get(e, 0.0) for e in edges]
    if not counts or counts[-1] <= 0:
        return None
    for e, c in zip(edges, counts, strict=True):
        if c >= q * counts[-1]:
            return e * 1e3
    return None


def sequential(url: str, pool: list[Body], n: int) -> dict[str, Any]:
    lat, codes = [], []
    with httpx.Client(base_url=url, timeout=30.0) as c:
        for i in range(n):
            b = pool[i % len(pool)]
            t = time.perf_counter()
            r = c.post("/v1/plan", content=b.content, headers=b.headers)
            lat.append((time.perf_counter() - t) * 1e3)
            codes.append(r.status_code)
    return {
        "n": n,
        "p50_ms": round(statistics.median(lat), 1),
        "all_200": set(codes) == {200},
        "statuses": {str(k): codes.count(k) for k in set(codes)},
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=120.0)
    ap.add_argument("--factor", type=float, default=3.0)
    ap.add_argument("--capacity-s", type=float, default=30.0)
    args = ap.parse_args(argv)
    pool = request_pool(valid_only=True)
    tmp = tempfile.TemporaryDirectory(prefix="overload-")
    with tmp, LocalService.start({}, log=Path(tmp.name) / "service.log") as svc:
        svc.wait_ready(90.0)
        before = sequential(svc.url, pool, 30)
        cap = asyncio.run(closed_loop(svc.url, pool, 4, args.capacity_s))
        cap_plans = sum(1 for r in cap if r.status == 200) / args.capacity_s
        rate = args.factor * cap_plans
        print(
            f"baseline p50 {before['p50_ms']} ms; capacity {cap_plans:.1f} plans/s; "
            f"overload at {rate:.1f} req/s for {args.seconds:g} s",
            flush=True,
        )
        hist0 = answer_histogram(svc.url)
        res = asyncio.run(
            open_loop(svc.url, pool, rate, args.seconds, svc.proc.pid, progress_every_s=30.0)
        )
        hist1 = answer_histogram(svc.url)
        time.sleep(2.0)
        after = sequential(svc.url, pool, 30)
        tracebacks = svc.log_text().count("Traceback")
    s = summarize(res.records, res.wall_s)
    server_answer = {
        code: {
            "p50_ms_at_most": quantile_ms(hist0.get(code, {}), hist1[code], 0.5),
            "p99_ms_at_most": quantile_ms(hist0.get(code, {}), hist1[code], 0.99),
        }
        for code in hist1
    }
    shed_p99 = server_answer.get("503", {}).get("p99_ms_at_most")
    others = {k: v for k, v in s["statuses"].items() if k not in ("200", "503")}
    verdicts = {
        f"accepted plans p99 (server total) <= {BUDGET_MS:g} ms": (
            s["ok_server_total_p99_ms"] is not None and s["ok_server_total_p99_ms"] <= BUDGET_MS
        ),
        "the rest 503 + Retry-After, at once (server-side p99 <= 50 ms)": not others
        and s["shed_without_retry_after"] == 0
        and (shed_p99 or 0.0) <= 50.0,
        "no timeouts": s["timeouts_or_transport_errors"] == 0,
        "recovery (all 200, p50 within 25 %)": after["all_200"]
        and after["p50_ms"] <= 1.25 * before["p50_ms"],
    }
    out = {
        "command": "python bench/overload.py "
        + " ".join(argv if argv is not None else sys.argv[1:]),
        "machine": bench_service().machine(),
        "time": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()),
        "capacity_plans_per_s": round(cap_plans, 2),
        "capacity_run": summarize(cap, args.capacity_s),
        "rate_req_per_s": round(rate, 2),
        "seconds": args.seconds,
        "sender_max_lag_s": round(res.lag_s, 3),
        "before": before,
        "after": after,
        "summary": s,
        "server_answer_ms": server_answer,
        "server_tracebacks": tracebacks,
        "verdicts": verdicts,
    }
    print(
        f"\nsent {s['requests']} at {s['rate_sent']} req/s: {s['statuses']}; "
        f"plans {s['plans_per_s']}/s, p50 {s['ok_p50_ms']} ms, p99 {s['ok_p99_ms']} ms "
        f"(server total p50 {s['ok_server_total_p50_ms']}, p99 {s['ok_server_total_p99_ms']}); "
        f"503 p50 {s['shed_p50_ms']} ms, p99 {s['shed_p99_ms']} ms (server-side p99 <= "
        f"{shed_p99} ms); timeouts "
        f"{s['timeouts_or_transport_errors']}; baseline p50 {before['p50_ms']} -> "
        f"{after['p50_ms']} ms"
    )
    return write_report("overload", out, verdicts)


if __name__ == "__main__":
    raise SystemExit(main())
