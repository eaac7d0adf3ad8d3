"""Issue 20 against real uvicorn processes on loopback: hostile bodies, slow clients, a model
folder that fails closed, a warm-up that fails, and SIGTERM with plans in flight.

Peak memory is the server's ``VmHWM`` (``/proc/PID/status``) after a request minus its ``VmRSS``
before it, the peak reset first (``/proc/PID/clear_refs``); every server here is warm (its
warm-up and a valid plan done) before it is measured.
"""

from __future__ import annotations

import asyncio
import json
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import httpx
import msgpack
import numpy as np
import orjson
import pytest
from service_helpers import ROOT, Server, decode, encode, plain, post_plan, valid_request

from clients.local_service import free_port, service_env, stop_process
from clients.local_service import wait_ready as wait_until_ready
from riskmap.errors import MAX_ISSUES
from riskmap.synthetic import random_traffic, straight_road

MAX_ANSWER = 64 * 1024
BODY_TIMEOUT_S = 2.0
SEND_TIMEOUT_S = 3.0


def proc_status(pid: int) -> dict[str, float]:
    """VmRSS and VmHWM of a process, MB."""
    out = {}
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        key, _, value = line.partition(":")
        if key in ("VmRSS", "VmHWM"):
            out[key] = float(value.split()[0]) / 1024
    return out


@pytest.fixture(scope="module")
def server(start_server: Callable[..., Server]) -> Server:
    # the default 8 MiB body limit; a short body timeout so that slow clients end quickly
    return start_server(
        RISKMAP_MODEL="handset",
        RISKMAP_BUDGET_MS="1000",
        RISKMAP_BODY_TIMEOUT_S=str(BODY_TIMEOUT_S),
        RISKMAP_HEADER_TIMEOUT_S="2",
        RISKMAP_SEND_TIMEOUT_S=str(SEND_TIMEOUT_S),
    )


@pytest.fixture(scope="module")
def client(server: Server) -> Iterator[httpx.Client]:
    with server.client() as c:
        assert post_plan(c, valid_request()).status_code == 200  # warm
        yield c


def nan_agents(n: int) -> dict[str, Any]:
    doc = valid_request()
    doc["agents"] = [
        {"id": f"a{i}", "length": 4.0, "width": 2.0, "states": [[float("nan")] * 6] * 16}
        for i in range(n)
    ]
    return doc


def bombs() -> dict[str, tuple[bytes, dict[str, str]]]:
    """Bodies under the 8 MiB limit that cost the old service gigabytes or minutes."""
    n = 2_600_000
    points = (
        b'{"ego":{"length":4.5,"width":1.9,"states":[[0,0,0,0,0,0]]},'
        b'"map":{"route":[{"id":"r","centerline":[' + b"[0,0]," * 1_300_000 + b"[0,1]]}]}}"
    )
    json_ct = {"content-type": "application/json"}
    mp_ct = {"content-type": "application/msgpack"}
    return {
        # issue 20's bomb: 2.6 million empty agents, 7.8 MB
        "empty-agents-json": (b'{"agents":[' + b"{}," * (n - 1) + b"{}]}", json_ct),
        "empty-agents-msgpack": (msgpack.packb({"agents": [{}] * 7_000_000}), mp_ct),
        # 1024 agents of 96 NaNs each: 98 304 bad fields
        "nan-agents-msgpack": (msgpack.packb(nan_agents(1024)), mp_ct),
        # one route line of 1.3 million valid points (a list 650 times over its bound)
        "points-json": (points, json_ct),
        # two million brackets
        "nested-json": (b'{"agents":' + b"[" * 3_900_000 + b"]" * 3_900_000 + b"}", json_ct),
    }


@pytest.mark.parametrize("name", list(bombs()))
def test_hostile_body_gets_a_small_answer_fast_and_bounded_memory(
    server: Server, client: httpx.Client, name: str
) -> None:
    body, headers = bombs()[name]
    assert len(body) <= 8 * 1024 * 1024
    Path(f"/proc/{server.proc.pid}/clear_refs").write_text("5")  # VmHWM := VmRSS
    before = proc_status(server.proc.pid)
    assert before["VmHWM"] - before["VmRSS"] < 5.0
    t0 = time.perf_counter()
    r = client.post("/v1/plan", content=body, headers=headers)
    elapsed = time.perf_counter() - t0
    after = proc_status(server.proc.pid)
    assert r.status_code in (400, 422), r.text[:500]
    assert len(r.content) <= MAX_ANSWER, len(r.content)
    assert elapsed <= 2.0, elapsed
    growth = after["VmHWM"] - before["VmRSS"]
    print(f"{name}: {r.status_code}, {len(r.content)} B in {elapsed:.2f} s, +{growth:.0f} MB")
    assert growth <= 200.0, (growth, before, after)
    doc = decode(r)
    assert set(doc) <= {"detail", "errors", "errors_omitted"}
    assert len(doc["errors"]) <= MAX_ISSUES
    assert post_plan(client, valid_request()).status_code == 200  # the worker serves on


def test_many_bad_fields_are_capped_with_a_count(client: httpx.Client) -> None:
    r = post_plan(client, nan_agents(40), "msgpack")
    assert r.status_code == 422
    doc = decode(r)
    assert len(doc["errors"]) == MAX_ISSUES
    assert doc["errors"][0]["loc"] == ["agents", 0, "states", 0, 0]
    assert doc["errors"][0]["type"] == "finite_number"
    assert doc["errors_omitted"] >= 76  # the first agent alone has 96 bad numbers
    assert "the first 20 listed" in doc["detail"]


def test_long_unknown_key_is_cut(client: httpx.Client) -> None:
    doc = valid_request()
    doc["x" * 1_000_000] = 1
    r = post_plan(client, doc)
    assert r.status_code == 422 and len(r.content) < 2048
    (err,) = decode(r)["errors"]
    assert err["type"] == "extra_forbidden" and len(err["loc"][0]) <= 64


def test_oversize_list_fails_before_its_items(client: httpx.Client) -> None:
    doc = valid_request()
    doc["agents"] = [doc["agents"][0]] * 1025  # 1025 valid (but repeated) agents
    r = post_plan(client, doc, "msgpack")
    assert r.status_code == 422
    (err,) = decode(r)["errors"]
    assert err["loc"] == ["agents"] and err["type"] == "too_long"


# ---------------------------------------------------------------------------------------------
# Slow clients
# ---------------------------------------------------------------------------------------------
def slow_socket(port: int, declared: int = 100_000) -> socket.socket:
    """A connection that sends its headers and the first byte of a ``declared``-byte body."""
    sock = socket.create_connection(("127.0.0.1", port), timeout=10)
    sock.sendall(
        b"POST /v1/plan HTTP/1.1\r\nHost: t\r\nContent-Type: application/json\r\n"
        b"Content-Length: %d\r\n\r\n{" % declared
    )
    return sock


def read_answer(sock: socket.socket, timeout: float) -> bytes:
    sock.settimeout(timeout)
    data = b""
    try:
        while chunk := sock.recv(65536):
            data += chunk
    except (TimeoutError, ConnectionResetError):
        pass
    return data


def test_eight_slow_sockets_do_not_stop_a_valid_plan(server: Server, client: httpx.Client) -> None:
    socks = [slow_socket(server.port) for _ in range(8)]
    try:
        time.sleep(0.2)  # every slow request is inside the handler, reading its body
        with server.client() as fresh:
            t0 = time.perf_counter()
            r = post_plan(fresh, valid_request(), "msgpack")
            elapsed = time.perf_counter() - t0
        assert r.status_code == 200, r.text[:300]
        assert elapsed <= 2.0, elapsed
        t0 = time.perf_counter()
        answers = [read_answer(s, BODY_TIMEOUT_S + 3.0) for s in socks]
        for a in answers:  # each is timed out with 408, its connection closed
            assert a.startswith(b"HTTP/1.1 408"), a[:200]
            assert b"did not arrive within 2 s" in a
        assert time.perf_counter() - t0 <= BODY_TIMEOUT_S + 2.0
    finally:
        for s in socks:
            s.close()
    metrics = client.get("/metrics").text
    assert 'riskmap_plan_requests_total{code="408",encoding="json"} 8.0' in metrics
    assert "riskmap_plan_in_flight 0.0" in metrics


def test_headers_that_never_finish_are_timed_out(server: Server) -> None:
    with socket.create_connection(("127.0.0.1", server.port), timeout=10) as sock:
        sock.sendall(b"POST /v1/plan HTTP/1.1\r\nHost: t\r\n")  # ... and nothing more
        t0 = time.perf_counter()
        answer = read_answer(sock, 6.0)
        assert answer.startswith(b"HTTP/1.1 408"), answer
        assert 1.5 <= time.perf_counter() - t0 <= 4.0
    with socket.create_connection(("127.0.0.1", server.port), timeout=10) as sock:
        assert read_answer(sock, 6.0).startswith(b"HTTP/1.1 408")  # connected, sent nothing


def test_a_client_that_never_reads_is_cut_off(server: Server, client: httpx.Client) -> None:
    """Three `full` answers of 2500 samples (megabytes each, pipelined on one connection) to a
    client that never reads: more than the kernel's socket buffers hold, so the rest waits in
    the server's transport; the connection is aborted after the send timeout, the buffer
    dropped, and the worker serves on."""
    doc = valid_request(num_samples=2500, **{"return": "full"})
    body, _ = encode(doc, "json")
    size = len(post_plan(client, doc).content)
    assert size > 2_000_000
    head = (
        "POST /v1/plan HTTP/1.1\r\nHost: t\r\nContent-Type: application/json\r\n"
        f"Content-Length: {len(body)}\r\n\r\n"
    ).encode()
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
        sock.connect(("127.0.0.1", server.port))
        sock.sendall((head + body) * 3)
        deadline = time.monotonic() + 60.0
        while "did not read its answer in time" not in server.log_text():
            assert time.monotonic() < deadline, "the connection was never cut off"
            time.sleep(0.2)
        sock.settimeout(5.0)
        got = 0
        try:
            while chunk := sock.recv(1 << 20):
                got += len(chunk)
        except (ConnectionResetError, TimeoutError):
            pass
    assert got < 3 * size  # not every answer: the rest was dropped
    assert post_plan(client, valid_request()).status_code == 200


# ---------------------------------------------------------------------------------------------
# Fail closed, liveness
# ---------------------------------------------------------------------------------------------
def launch(env: dict[str, str], log: Path, code: str | None = None) -> tuple[Any, str]:
    port = free_port()
    cmd = [sys.executable, "-m", "service"] if code is None else [sys.executable, "-c", code]
    with log.open("wb") as out:
        proc = subprocess.Popen(cmd, cwd=ROOT, env=service_env(port, env), stdout=out, stderr=out)
    return proc, f"http://127.0.0.1:{port}"


@pytest.mark.parametrize("case", ["missing", "empty", "unreadable"])
def test_missing_or_unreadable_model_folder_exits_non_zero(tmp_path: Path, case: str) -> None:
    folder = tmp_path / "model"
    if case != "missing":
        folder.mkdir()
    if case == "unreadable":
        (folder / "manifest.json").write_text('{"name": ')
    proc, _ = launch({"RISKMAP_MODEL_DIR": str(folder)}, tmp_path / "log")
    try:
        rc = proc.wait(timeout=60)
    finally:
        stop_process(proc)
    assert rc != 0
    text = (tmp_path / "log").read_text()
    needle = {"missing": "does not exist", "empty": "has no manifest.json"}.get(
        case, "cannot read the model manifest"
    )
    assert needle in text and str(folder) in text, text[-2000:]
    if case != "unreadable":
        assert "RISKMAP_MODEL=handset" in text


def test_a_failed_warm_up_fails_liveness(tmp_path: Path) -> None:
    # a real server whose warm-up scene is invalid (the plans of the warm-up fail)
    code = (
        "import service.runtime as r; good = r.warmup_request; "
        "r.warmup_request = lambda *a: dict(good(*a), ego={}); "
        "from service.main import main; raise SystemExit(main())"
    )
    proc, url = launch({"RISKMAP_MODEL": "handset"}, tmp_path / "log", code)
    try:
        deadline = time.monotonic() + 60
        health = None
        while time.monotonic() < deadline:
            try:
                health = httpx.get(f"{url}/healthz", timeout=2)
            except httpx.TransportError:
                time.sleep(0.2)
                continue
            if health.status_code == 503:
                break
            time.sleep(0.1)
        assert health is not None and health.status_code == 503, health
        assert "warm-up failed" in health.json()["detail"]
        ready = httpx.get(f"{url}/readyz", timeout=2)
        assert ready.status_code == 503 and "warm-up failed" in ready.json()["detail"]
    finally:
        stop_process(proc)


# ---------------------------------------------------------------------------------------------
# SIGTERM
# ---------------------------------------------------------------------------------------------
def slow_plan() -> dict[str, Any]:
    """900 samples among 32 agents: hundreds of milliseconds of planning."""
    agents = random_traffic(np.random.default_rng(7), 32)
    return plain(straight_road(lanes=3, ego_lane=1, agents=agents, num_samples=900))


def test_sigterm_drains_plans_in_flight_and_exits_within_its_bound(tmp_path: Path) -> None:
    lame_duck, graceful = 1, 8
    env = {
        "RISKMAP_MODEL": "handset",
        "RISKMAP_BUDGET_MS": "10000",
        "RISKMAP_WARMUP_RUNS": "1",
        "RISKMAP_LAME_DUCK_S": str(lame_duck),
        "RISKMAP_GRACEFUL_SHUTDOWN_S": str(graceful),
        "RISKMAP_BODY_TIMEOUT_S": "30",  # the slow client outlives the drain
    }
    log = tmp_path / "log"
    proc, url = launch(env, log)
    port = int(url.rsplit(":", 1)[1])
    try:
        wait_until_ready(proc, url, log, 60.0)
        body, headers = encode(slow_plan(), "msgpack")

        async def scenario() -> dict[str, Any]:
            async with httpx.AsyncClient(base_url=url, timeout=60.0) as c:
                plans = [
                    asyncio.create_task(c.post("/v1/plan", content=body, headers=headers))
                    for _ in range(3)
                ]
                for _ in range(500):  # until the three hold their slots
                    if "riskmap_plan_in_flight 3.0" in (await c.get("/metrics")).text:
                        break
                    await asyncio.sleep(0.01)
                else:
                    raise AssertionError("the three plans never ran together")
                slow = slow_socket(port)
                await asyncio.sleep(0.1)
                t_term = time.monotonic()
                proc.send_signal(signal.SIGTERM)
                await asyncio.sleep(0.1)
                async with httpx.AsyncClient(base_url=url, timeout=5.0) as fresh:
                    ready = await fresh.get("/readyz")  # a new connection, in the lame duck
                answers = await asyncio.gather(*plans)
                await asyncio.sleep(lame_duck + 0.5 - (time.monotonic() - t_term))
                refused = False
                try:
                    socket.create_connection(("127.0.0.1", port), timeout=2).close()
                except OSError:
                    refused = True
                rc = await asyncio.to_thread(proc.wait, graceful + lame_duck + 10)
                slow.close()
                return {
                    "ready": ready,
                    "answers": answers,
                    "refused": refused,
                    "rc": rc,
                    "exit_s": time.monotonic() - t_term,
                }

        out = asyncio.run(scenario())
    finally:
        stop_process(proc)
    assert out["ready"].status_code == 503 and out["ready"].json()["detail"] == "shutting down"
    for r in out["answers"]:
        assert r.status_code == 200, r.text[:300]
        assert len(decode(r)["trajectory"]) == 30
    assert out["refused"], "a new connection was accepted after the lame duck"
    assert out["rc"] in (0, -signal.SIGTERM, 128 + signal.SIGTERM), out["rc"]
    # the slow client holds its connection: the drain ends at the graceful bound, not later
    assert out["exit_s"] <= lame_duck + graceful + 4.0, out["exit_s"]
    text = log.read_text()
    assert "Shutting down" in text


# ---------------------------------------------------------------------------------------------
# Real map data (issue 18, item 5) through the service
# ---------------------------------------------------------------------------------------------
def degenerate_map_request() -> dict[str, Any]:
    doc = valid_request()
    m = doc["map"]
    first = m["route"][0]["centerline"][0]
    m["route"].insert(0, {"id": "stub", "centerline": [first, first]})  # zero length, first
    m["lanes"] = [
        {"id": "dup", "centerline": [first, first, first]},
        {"id": "ok", "centerline": [first, [first[0] + 10.0, first[1]]]},
    ]
    m["crosswalks"] = [{"id": "sliver", "polygon": [first, first, [first[0] + 1.0, first[1]]]}]
    m["traffic_lights"].append({"id": "dot", "stop_line": [first, first], "state": "red"})
    return doc


@pytest.mark.parametrize("enc", ["json", "msgpack"])
def test_degenerate_map_elements_are_dropped_with_warnings(client: httpx.Client, enc: str) -> None:
    doc = degenerate_map_request()
    r = post_plan(client, doc, enc)
    assert r.status_code == 200, r.text[:500]
    body = decode(r)
    assert body["status"] == "degraded"
    text = " | ".join(body["warnings"])
    for what in ("map.route: 1 degenerate", "map.lanes: 1 degenerate", "map.crosswalks: 1 de"):
        assert what in text, body["warnings"]
    assert "map.traffic_lights: 1 degenerate element dropped (a stop line of zero length)" in text
    # samples index the request's map.route: the dropped stub (0) is never a sample's line
    route_index = set(body["samples"]["route_index"])
    assert 0 not in route_index and route_index <= set(range(1, len(doc["map"]["route"])))
    # the same plan as without the stub route line (route indices shifted by one)
    clean = valid_request()
    clean["map"]["lanes"] = [doc["map"]["lanes"][1]]
    ref = decode(post_plan(client, clean, enc))
    np.testing.assert_allclose(body["trajectory"], ref["trajectory"], atol=1e-9)
    assert [i - 1 for i in body["samples"]["route_index"]] == ref["samples"]["route_index"]


def test_only_degenerate_route_lines_is_a_422(client: httpx.Client) -> None:
    doc = valid_request()
    for line in doc["map"]["route"]:
        line["centerline"] = [line["centerline"][0]] * 2
    r = post_plan(client, doc)
    assert r.status_code == 422
    assert decode(r)["errors"][0]["loc"] == ["map", "route", 0, "centerline"]


def test_examples_request_is_still_accepted(client: httpx.Client) -> None:
    doc = json.loads((ROOT / "examples" / "request.json").read_text())
    r = client.post(
        "/v1/plan", content=orjson.dumps(doc), headers={"content-type": "application/json"}
    )
    assert r.status_code == 200
