"""Schemathesis against a real service: the OpenAPI schema's plan operation, JSON and msgpack.

    .venv/bin/python bench/schemathesis_run.py                 # >= 10 000 cases, ~15-25 min
    .venv/bin/python bench/schemathesis_run.py --examples 300  # a smoke run

Starts ``python -m service`` (the default learned model, a 30 ms budget so that every plan is
short) on a loopback port through ``clients.local_service``, runs ``st run`` on its
``/openapi.json`` for ``POST /v1/plan`` (``/plan`` is the same operation) with the checks
``not_a_server_error``, ``response_schema_conformance``, ``status_code_conformance`` and
``content_type_conformance`` and the hooks of ``bench/schemathesis_hooks.py`` (msgpack bodies
both ways, the rules JSON Schema cannot state), once per ``--seed`` until ``--cases`` cases ran,
and counts from the NDJSON event reports: cases, cases per request media type, answers per
status, failures per check. Writes ``bench/results/schemathesis.json``.
"""

from __future__ import annotations

import argparse
import collections
import json
import os
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from clients.local_service import LocalService  # noqa: E402

CHECKS = (
    "not_a_server_error,response_schema_conformance,status_code_conformance,"
    "content_type_conformance"
)


def count_events(path: Path, tally: dict[str, collections.Counter[str]]) -> None:
    """Cases, media types, statuses (per generation mode) and failed checks of one report."""
    for line in path.read_text().splitlines():
        ev = json.loads(line)
        if "ScenarioFinished" not in ev:
            continue
        rec = ev["ScenarioFinished"].get("recorder") or {}
        interactions = rec.get("interactions", {})
        for cid, case in rec.get("cases", {}).items():
            value = case.get("value") or {}
            meta = value.get("meta") or {}
            mode = (meta.get("generation") or {}).get("mode", "?")
            tally["cases"]["total"] += 1
            tally["media"][str(value.get("media_type"))] += 1
            tally["phase"][str((meta.get("phase") or {}).get("name"))] += 1
            resp = (interactions.get(cid) or {}).get("response") or {}
            tally[f"status_{mode}"][str(resp.get("status_code", "none"))] += 1
        for checks in rec.get("checks", {}).values():
            for c in checks:
                tally["checks"][c.get("name", "?")] += 1
                if c.get("status") == "failure":
                    tally["failures"][c.get("name", "?")] += 1


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cases", type=int, default=10_000, help="stop once this many ran")
    ap.add_argument("--examples", type=int, default=2500, help="--max-examples of one run")
    ap.add_argument("--max-runs", type=int, default=12)
    args = ap.parse_args(argv)
    tally: dict[str, collections.Counter[str]] = collections.defaultdict(collections.Counter)
    runs = []
    t0 = time.time()
    with tempfile.TemporaryDirectory(prefix="st-") as tmp:
        env = {"RISKMAP_BUDGET_MS": "30", "RISKMAP_MIN_SAMPLES": "10", "RISKMAP_WARMUP_RUNS": "2"}
        with LocalService.start(env, log=Path(tmp) / "service.log") as svc:
            svc.wait_ready(90.0)
            for seed in range(1, args.max_runs + 1):
                if tally["cases"]["total"] >= args.cases:
                    break
                report = Path(tmp) / f"run-{seed}.ndjson"
                cmd = [
                    str(Path(sys.executable).with_name("st")),
                    "run",
                    f"{svc.url}/openapi.json",
                    "--include-path",
                    "/v1/plan",
                    "--checks",
                    CHECKS,
                    "--max-examples",
                    str(args.examples),
                    "--seed",
                    str(seed),
                    "--workers",
                    "2",
                    "--report",
                    "ndjson",
                    "--report-ndjson-path",
                    str(report),
                    "--suppress-health-check",
                    "all",
                    "--request-timeout",
                    "30",
                ]
                t = time.time()
                proc = subprocess.run(
                    cmd,
                    cwd=ROOT,
                    env={**os.environ, "SCHEMATHESIS_HOOKS": "bench.schemathesis_hooks"},
                    capture_output=True,
                    text=True,
                )
                before = tally["cases"]["total"]
                count_events(report, tally)
                runs.append(
                    {
                        "seed": seed,
                        "rc": proc.returncode,
                        "s": round(time.time() - t, 1),
                        "cases": tally["cases"]["total"] - before,
                    }
                )
                print(
                    f"run {seed}: rc {proc.returncode}, {runs[-1]['cases']} cases in "
                    f"{runs[-1]['s']} s (total {tally['cases']['total']})",
                    flush=True,
                )
                if proc.returncode != 0:
                    print(proc.stdout[-6000:], proc.stderr[-3000:])
            log_500 = svc.log_text().count("Traceback")
    out = {
        "command": "python bench/schemathesis_run.py " + " ".join(argv or sys.argv[1:]),
        "checks": CHECKS,
        "machine": {
            "python": platform.python_version(),
            "node": platform.node(),
            "cpus": os.cpu_count(),
        },
        "time": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime(t0)),
        "wall_s": round(time.time() - t0, 1),
        "runs": runs,
        "cases": tally["cases"]["total"],
        "media_types": dict(tally["media"]),
        "phases": dict(tally["phase"]),
        "statuses_positive": dict(tally["status_positive"]),
        "statuses_negative": dict(tally["status_negative"]),
        "checks_run": dict(tally["checks"]),
        "failures": dict(tally["failures"]),
        "server_tracebacks": log_500,
    }
    keys = (
        "cases",
        "media_types",
        "phases",
        "statuses_positive",
        "statuses_negative",
        "checks_run",
        "failures",
        "server_tracebacks",
        "wall_s",
    )
    print(json.dumps({k: out[k] for k in keys}, indent=1))
    path = ROOT / "bench" / "results" / "schemathesis.json"
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(out, indent=1))
    return 0 if not out["failures"] and out["cases"] >= args.cases else 1


if __name__ == "__main__":
    raise SystemExit(main())
