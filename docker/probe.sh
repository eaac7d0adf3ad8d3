#!/bin/sh
# Probe for ../shared/tools/container-check.sh (docs/deploy.md): wait until the service at
# $RISKMAP_URL (default http://127.0.0.1:8000) is ready, post examples/request.json (a real
# plan-v1 request) to /v1/plan and check the plan: 200, a 30-row trajectory of 6 columns
# (t, x, y, yaw, v, a) with t = 0.1 ... 3.0. Exit status 0 only if all of that holds.
#   sh docker/probe.sh            (from anywhere; python3 standard library only)
set -eu
cd "$(dirname "$0")/.."
exec python3 - "${RISKMAP_URL:-http://127.0.0.1:8000}" examples/request.json <<'PY'
import json
import sys
import time
import urllib.error
import urllib.request

url, path = sys.argv[1].rstrip("/"), sys.argv[2]

# /healthz answers once the model is loaded; /readyz only after the warm-up plans (503 before).
deadline = time.monotonic() + 180
while True:
    try:
        with urllib.request.urlopen(url + "/readyz", timeout=5) as r:
            ready = json.load(r)
        break
    except (urllib.error.URLError, OSError) as exc:
        if time.monotonic() > deadline:
            sys.exit(f"probe: {url}/readyz not ready after 180 s: {exc}")
        time.sleep(1)
print("probe: ready:", json.dumps(ready.get("model", {}), sort_keys=True)[:200])

with open(path, "rb") as f:
    body = f.read()
req = urllib.request.Request(
    url + "/v1/plan", data=body, headers={"Content-Type": "application/json"}, method="POST"
)
t0 = time.perf_counter()
try:
    with urllib.request.urlopen(req, timeout=60) as r:
        status, timing, doc = r.status, r.headers.get("Server-Timing"), json.load(r)
except urllib.error.HTTPError as exc:
    sys.exit(f"probe: POST /v1/plan answered {exc.code}: {exc.read()[:500]!r}")
wall_ms = (time.perf_counter() - t0) * 1000.0

traj = doc.get("trajectory")
problems = []
if status != 200:
    problems.append(f"status {status}")
if not isinstance(traj, list) or len(traj) != 30:
    problems.append(f"trajectory has {len(traj) if isinstance(traj, list) else traj!r} rows")
elif any(not isinstance(row, list) or len(row) != 6 for row in traj):
    problems.append("a trajectory row is not 6 numbers (t, x, y, yaw, v, a)")
elif abs(traj[0][0] - 0.1) > 1e-6 or abs(traj[-1][0] - 3.0) > 1e-6:
    problems.append(f"trajectory t runs {traj[0][0]} ... {traj[-1][0]}, not 0.1 ... 3.0")
if problems:
    sys.exit("probe: bad plan: " + "; ".join(problems))
model = doc.get("model") or {}
print(
    f"probe: POST /v1/plan 200 in {wall_ms:.1f} ms: status={doc.get('status')}"
    f" trajectory={len(traj)}x{len(traj[0])} t={traj[0][0]:.1f}..{traj[-1][0]:.1f}"
    f" end=({traj[-1][1]:.2f}, {traj[-1][2]:.2f}) m selected_index={doc.get('selected_index')}"
    f" model={model.get('name')} v{model.get('version')} sha256={str(model.get('sha256'))[:12]}"
)
print(f"probe: Server-Timing: {timing}")
print("probe: OK")
PY
