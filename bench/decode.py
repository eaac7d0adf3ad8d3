"""Decode + validate cost of plan bodies: the bounded msgspec decoder against orjson/msgpack +
pydantic (what the service ran before issue 20), and what a hostile body costs.

    .venv/bin/python bench/decode.py            # about 30 s
    .venv/bin/python bench/decode.py --quick

Valid bodies: the service benchmark's arterial scene (400 samples, 32 agents, 128 polylines),
its light scene and ``examples/request.json``, each in JSON and msgpack; ``old`` is
``orjson.loads`` / ``msgpack.unpackb`` then ``riskmap.contract.parse_request`` (pydantic),
``new`` is ``riskmap.wire.decode_request``. Both sides run interleaved in one process, the
median of ``--repeat`` rounds of ``--number`` calls each. Hostile bodies: the 7.8 MB
``{"agents": [{}, ...]}`` of issue 20 and others, timed once each on the new decoder (and on the
old one where it finishes in reasonable time), with the error count. Prints a table and writes
``bench/results/decode.json``.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
import tracemalloc
from pathlib import Path
from typing import Any

import msgpack
import orjson

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "bench"))

from riskmap.contract import parse_request  # noqa: E402
from riskmap.errors import MalformedBodyError, RequestError  # noqa: E402
from riskmap.machine import machine_info  # noqa: E402
from riskmap.wire import decode_request  # noqa: E402
from service import bench_request, light_request  # type: ignore[attr-defined]  # noqa: E402


def old_decode(raw: bytes, enc: str) -> Any:
    doc = orjson.loads(raw) if enc == "json" else msgpack.unpackb(raw, raw=False)
    return parse_request(doc)


def time_calls(fn: Any, number: int) -> float:
    t = time.perf_counter()
    for _ in range(number):
        fn()
    return (time.perf_counter() - t) / number * 1e6  # us per call


def hostile() -> dict[str, tuple[bytes, str]]:
    n = 2_600_000
    base = json.loads((ROOT / "examples" / "request.json").read_text())
    nan_agents = dict(base)
    nan_agents["agents"] = [
        {"id": f"a{i}", "length": 4.0, "width": 2.0, "states": [[float("nan")] * 6] * 16}
        for i in range(1024)
    ]
    points = b'{"ego":{"length":4.5,"width":1.9,"states":[[0,0,0,0,0,0]]},'
    points += b'"map":{"route":[{"id":"r","centerline":['
    points += b"[0,0]," * 1_300_000 + b"[0,1]]}]}}"
    return {
        "empty-agents-json": (b'{"agents":[' + b"{}," * (n - 1) + b"{}]}", "json"),
        "empty-agents-msgpack": (msgpack.packb({"agents": [{}] * n}), "msgpack"),
        "1024-nan-agents-msgpack": (msgpack.packb(nan_agents), "msgpack"),
        "1.3M-points-json": (points, "json"),
        "nested-1M-json": (b'{"agents":' + b"[" * 1_000_000 + b"]" * 1_000_000 + b"}", "json"),
    }


def run_hostile(name: str, raw: bytes, enc: str) -> dict[str, Any]:
    tracemalloc.start()
    t = time.perf_counter()
    try:
        decode_request(raw, enc)
        outcome, issues = "accepted", 0
    except RequestError as exc:
        outcome, issues = "422", exc.count
    except MalformedBodyError:
        outcome, issues = "400", 0
    ms = (time.perf_counter() - t) * 1e3
    peak = tracemalloc.get_traced_memory()[1] / 1e6
    tracemalloc.stop()
    return {
        "body": name,
        "bytes": len(raw),
        "outcome": outcome,
        "issues": issues,
        "ms": ms,
        "peak_mb": peak,
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--repeat", type=int, default=7)
    ap.add_argument("--number", type=int, default=50)
    args = ap.parse_args(argv)
    if args.quick:
        args.repeat, args.number = 3, 10
    scenes = {
        "arterial": bench_request(),
        "light": light_request(),
        "example": json.loads((ROOT / "examples" / "request.json").read_text()),
    }
    rows = []
    for scene, doc in scenes.items():
        for enc in ("json", "msgpack"):
            raw = orjson.dumps(doc) if enc == "json" else msgpack.packb(doc)
            assert type(decode_request(raw, enc)).__name__ == "WirePlanRequest"
            old, new = [], []
            for _ in range(args.repeat):  # interleaved, so that load hits both alike
                old.append(time_calls(lambda: old_decode(raw, enc), args.number))  # noqa: B023
                new.append(time_calls(lambda: decode_request(raw, enc), args.number))  # noqa: B023
            o, n = statistics.median(old), statistics.median(new)
            rows.append(
                {
                    "scene": scene,
                    "enc": enc,
                    "bytes": len(raw),
                    "old_us": o,
                    "new_us": n,
                    "speedup": o / n,
                }
            )
    print(f"{'scene':9} {'enc':8} {'bytes':>8} {'old us':>9} {'new us':>9} {'old/new':>8}")
    for r in rows:
        print(
            f"{r['scene']:9} {r['enc']:8} {r['bytes']:8d} {r['old_us']:9.1f} {r['new_us']:9.1f}"
            f" {r['speedup']:8.2f}"
        )
    bad = [run_hostile(k, *v) for k, v in hostile().items()]
    print(
        f"\n{'hostile body':26} {'bytes':>9} {'answer':>7} {'issues':>7} {'ms':>8} {'peak MB':>8}"
    )
    for r in bad:
        print(
            f"{r['body']:26} {r['bytes']:9d} {r['outcome']:>7} {r['issues']:7d} {r['ms']:8.1f}"
            f" {r['peak_mb']:8.1f}"
        )
    out = ROOT / "bench" / "results" / "decode.json"
    out.parent.mkdir(parents=True, exist_ok=True)
    machine = machine_info()
    out.write_text(json.dumps({"machine": machine, "valid": rows, "hostile": bad}, indent=1))
    print(f"\nwrote {out.relative_to(ROOT)}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
