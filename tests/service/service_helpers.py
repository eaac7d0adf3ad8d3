"""Helpers of the service tests: real uvicorn servers in subprocesses, plan-v1 requests.

Each server is a :class:`clients.local_service.LocalService`: ``python -m service``
(``service.main.serve``) on a free loopback port with its own ``RISKMAP_*`` environment and one
worker, ready once ``/readyz`` answers 200. ``free_port``, ``launch``, ``wait_ready`` and ``stop``
are thin wrappers of that module with the tests' defaults (one worker, a 40 s wait, 10 s to stop).
"""

from __future__ import annotations

import subprocess
from pathlib import Path
from typing import Any

import httpx
import msgpack
import orjson

from clients import local_service
from clients.local_service import LocalService
from clients.local_service import free_port as free_port  # re-exported
from riskmap.synthetic import LANE_WIDTH, straight_road

ROOT = Path(__file__).resolve().parents[2]
JSON_CT = {"content-type": "application/json"}
MSGPACK_CT = {"content-type": "application/msgpack"}
TEST_WORKERS = 1
READY_TIMEOUT_S = 40.0
STOP_TIMEOUT_S = 10.0


class Server(LocalService):
    """A running service process (``url``, ``port``, ``proc``, ``log``) with an httpx client."""

    def client(self, **kwargs: Any) -> httpx.Client:
        """An ``httpx.Client`` on the server's URL (30 s timeout)."""
        return httpx.Client(base_url=self.url, timeout=30.0, **kwargs)


def start(env_overrides: dict[str, str], log: Path, cli: bool = False) -> Server:
    """A started (not yet ready) :class:`Server`: one worker, these settings, output to ``log``;
    through ``riskmap serve`` where ``cli``."""
    return Server.start(env_overrides, log=log, cli=cli, workers=TEST_WORKERS)


def launch(
    env_overrides: dict[str, str], log: Path, cli: bool = False
) -> tuple[subprocess.Popen[bytes], int]:
    """Start ``python -m service`` (or ``riskmap serve`` where ``cli``) with these settings;
    returns the process and its port."""
    server = start(env_overrides, log, cli=cli)
    return server.proc, server.port


def wait_ready(
    proc: subprocess.Popen[bytes], url: str, log: Path, timeout: float = READY_TIMEOUT_S
) -> None:
    """Wait until ``{url}/readyz`` answers 200; RuntimeError (with the log) otherwise."""
    local_service.wait_ready(proc, url, log, timeout)


def stop(proc: subprocess.Popen[bytes]) -> None:
    """Terminate the server, kill it after 10 s."""
    local_service.stop_process(proc, STOP_TIMEOUT_S)


# ---------------------------------------------------------------------------------------------
# Requests
# ---------------------------------------------------------------------------------------------
def plain(doc: Any) -> Any:
    """The document with numpy scalars turned into Python numbers (as a client would send)."""
    return orjson.loads(orjson.dumps(doc, option=orjson.OPT_SERIALIZE_NUMPY))


def valid_request(**options: Any) -> dict[str, Any]:
    """A valid plan-v1 request in a city-sized map frame: three lanes, light traffic ahead."""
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
        options=options or None,
    )
    doc["request_id"] = "test-1"
    return plain(doc)


def spread_traffic(n: int) -> list[dict[str, float]]:
    """``n`` vehicles spaced along three lanes, none near the ego."""
    return [
        {"id": f"v{k}", "x": 20.0 + 12.0 * (k // 3), "y": (k % 3) * LANE_WIDTH, "vx": 9.0}
        for k in range(n)
    ]


def encode(doc: Any, enc: str) -> tuple[bytes, dict[str, str]]:
    if enc == "json":
        return orjson.dumps(doc), dict(JSON_CT)
    return msgpack.packb(doc, use_bin_type=True), dict(MSGPACK_CT)


def decode(resp: httpx.Response) -> Any:
    ct = resp.headers.get("content-type", "")
    if "msgpack" in ct:
        return msgpack.unpackb(resp.content, raw=False)
    return orjson.loads(resp.content)


def post_plan(
    client: httpx.Client, doc: Any, enc: str = "json", path: str = "/v1/plan", **headers: str
) -> httpx.Response:
    body, hdrs = encode(doc, enc)
    hdrs.update(headers)
    return client.post(path, content=body, headers=hdrs)
