"""The client's retry, error and parsing logic against in-process mock transports (no server)."""

from __future__ import annotations

import asyncio
from collections.abc import Callable
from datetime import UTC, datetime
from typing import Any

import httpx
import msgpack
import numpy as np
import orjson
import pytest

from clients import (
    AsyncPlanClient,
    BadRequestError,
    InternalServerError,
    InvalidRequestError,
    PlanClient,
    PlanConnectionError,
    PlanResponseError,
    PlanServerError,
    PlanTimeoutError,
    RetryEvent,
    RetryPolicy,
    ServiceUnavailableError,
    build_document,
)
from clients.client import parse_retry_after

REQUEST = {"request_id": "r-1", "ego": {}, "map": {}}  # never validated by the mock


def response_doc(samples: bool = True, full: bool = False, count: int = 4) -> dict[str, Any]:
    t = np.round(np.arange(1, 31) * 0.1, 6)
    traj = np.column_stack([t, 10 * t, np.zeros(30), np.zeros(30), np.full(30, 10.0), 0 * t])
    doc: dict[str, Any] = {
        "request_id": "r-1",
        "status": "ok",
        "warnings": [],
        "model": {"name": "m", "version": "1", "sha256": ""},
        "frame": "map",
        "trajectory": traj.tolist(),
        "selected_index": 1,
        "timing_ms": {"decode": 0.1, "total": 1.0},
    }
    if samples:
        comp = np.arange(count, dtype=float)
        doc["samples"] = {
            "count": count,
            "cost": (comp + 1).tolist(),
            "risk": (4 * comp).tolist(),
            "components": {
                k: comp.tolist()
                for k in ("reference_lane", "static_obstacle", "traffic_light", "collision")
            },
            "valid": [True] * count,
            "route_index": [0] * count,
        }
        if full:
            doc["samples"]["points"] = np.zeros((count, 30, 2)).tolist()
            doc["samples"]["point_risk"] = np.ones((count, 30)).tolist()
    return doc


def scripted(answers: list[Any], seen: list[httpx.Request]) -> Callable[[httpx.Request], Any]:
    """A handler answering each call with the next item: an ``httpx.Response`` or an exception
    to raise."""

    def handler(request: httpx.Request) -> httpx.Response:
        seen.append(request)
        item = answers[min(len(seen) - 1, len(answers) - 1)]
        if isinstance(item, Exception):
            raise item
        return item

    return handler


def ok(doc: dict[str, Any] | None = None) -> httpx.Response:
    return httpx.Response(200, json=doc or response_doc())


def shed(retry_after: str | None = "1") -> httpx.Response:
    headers = {"retry-after": retry_after} if retry_after else {}
    return httpx.Response(
        503, json={"detail": "overloaded: 1 plans already in flight", "errors": []}, headers=headers
    )


def client_with(answers: list[Any], **kw: Any) -> tuple[PlanClient, list[httpx.Request], list]:
    seen: list[httpx.Request] = []
    events: list[RetryEvent] = []
    kw.setdefault("backoff", 0.001)
    kw.setdefault("retry_after_cap", 0.02)
    client = PlanClient(
        "http://test",
        transport=httpx.MockTransport(scripted(answers, seen)),
        on_retry=events.append,
        seed=1,
        **kw,
    )
    return client, seen, events


def test_503_is_retried_honouring_retry_after_up_to_the_cap() -> None:
    client, seen, events = client_with([shed(), shed(), ok()], retries=3, retry_after_cap=0.02)
    with client:
        res = client.plan(REQUEST)
    assert res.attempts == 3 and res.retries == 2 and len(seen) == 3
    assert [e.status for e in events] == [503, 503]
    for e in events:
        assert e.retry_after == 1.0
        # at least the capped Retry-After, at most that plus one back-off of jitter
        assert 0.02 <= e.delay_s <= 0.02 + 0.001 + 1e-9


def test_503_exhausted_raises_the_typed_error() -> None:
    client, seen, events = client_with([shed()], retries=2)
    with client, pytest.raises(ServiceUnavailableError) as info:
        client.plan(REQUEST)
    err = info.value
    assert err.status == 503 and err.attempts == 3 and len(seen) == 3 and len(events) == 2
    assert err.retry_after == 1.0 and "overloaded" in err.detail and err.request_id == "r-1"
    assert err.code == "unavailable"


@pytest.mark.parametrize(
    ("status", "cls"),
    [(400, BadRequestError), (422, InvalidRequestError), (500, InternalServerError)],
)
def test_4xx_and_500_are_not_retried(status: int, cls: type) -> None:
    body = {
        "detail": "invalid request",
        "errors": [{"loc": ["ego", "states", 3, 1], "msg": "bad", "type": "finite_number"}],
    }
    client, seen, events = client_with([httpx.Response(status, json=body), ok()], retries=3)
    with client, pytest.raises(cls) as info:
        client.plan(REQUEST)
    assert len(seen) == 1 and events == [] and info.value.attempts == 1
    assert info.value.locations == [("ego", "states", 3, 1)]
    assert "ego.states.3.1: bad" in str(info.value)


def test_msgpack_error_body_is_decoded() -> None:
    body = msgpack.packb(
        {"detail": "invalid request", "errors": [{"loc": ["map"], "msg": "x", "type": "t"}]}
    )
    resp = httpx.Response(422, content=body, headers={"content-type": "application/msgpack"})
    client, _, _ = client_with([resp])
    with client, pytest.raises(InvalidRequestError) as info:
        client.plan(REQUEST)
    assert info.value.errors[0].loc == ("map",) and info.value.body["detail"] == "invalid request"


def test_non_contract_error_body_keeps_the_text() -> None:
    resp = httpx.Response(502, text="<html>bad gateway</html>")
    client, seen, _ = client_with([resp], retries=3)
    with client, pytest.raises(PlanServerError) as info:
        client.plan(REQUEST)
    assert len(seen) == 1 and info.value.status == 502 and type(info.value) is PlanServerError
    assert "bad gateway" in info.value.detail


def test_timeouts_are_retried_then_raised() -> None:
    exc = httpx.ReadTimeout("timed out")
    client, seen, events = client_with([exc], retries=2)
    with client, pytest.raises(PlanTimeoutError) as info:
        client.plan(REQUEST)
    assert info.value.attempts == 3 and len(seen) == 3
    assert [e.reason for e in events] == ["ReadTimeout", "ReadTimeout"]
    assert isinstance(info.value, PlanConnectionError)
    assert isinstance(info.value.__cause__, httpx.ReadTimeout)


def test_connection_error_then_success() -> None:
    client, seen, events = client_with([httpx.ConnectError("refused"), ok()], retries=1)
    with client:
        res = client.plan(REQUEST)
    assert res.attempts == 2 and len(seen) == 2
    assert events[0].reason == "ConnectError" and events[0].status is None


def test_request_is_encoded_as_asked_and_options_merged() -> None:
    for enc in ("json", "msgpack"):
        client, seen, _ = client_with([ok()], encoding=enc)
        doc = {"request_id": "r-1", "options": {"num_samples": 100}}
        with client:
            client.plan(doc, return_="full", deadline_ms=20.0, request_id="r-2")
        req = seen[0]
        assert req.headers["content-type"] == f"application/{enc}"
        assert req.headers["accept"] == f"application/{enc}"
        sent = orjson.loads(req.content) if enc == "json" else msgpack.unpackb(req.content)
        assert sent["options"] == {"num_samples": 100, "return": "full", "deadline_ms": 20.0}
        assert sent["request_id"] == "r-2"
        assert doc == {"request_id": "r-1", "options": {"num_samples": 100}}  # not modified


def test_numpy_in_the_request_is_sent_as_numbers() -> None:
    doc = {"ego": {"states": np.zeros((2, 6))}, "x": np.float64(1.5)}
    for enc in ("json", "msgpack"):
        client, seen, _ = client_with([ok()], encoding=enc)
        with client:
            client.plan(doc)
        sent = orjson.loads(seen[0].content) if enc == "json" else msgpack.unpackb(seen[0].content)
        assert sent["ego"]["states"] == [[0.0] * 6] * 2 and sent["x"] == 1.5


def test_api_key_header() -> None:
    client, seen, _ = client_with([ok()], api_key="k")
    with client:
        client.plan(REQUEST)
    assert seen[0].headers["x-api-key"] == "k"


def test_result_arrays_and_views() -> None:
    client, _, _ = client_with([ok(response_doc(full=True))])
    with client:
        res = client.plan(REQUEST)
    assert res.trajectory.shape == (30, 6) and res.trajectory.dtype == np.float64
    assert res.xy.shape == (30, 2) and np.isclose(res.t[-1], 3.0)
    s = res.samples
    assert s is not None and s.count == 4 and s.cost.shape == (4,) and s.valid.dtype == np.bool_
    assert s.component_matrix.shape == (4, 4) and s.full
    assert s.points is not None and s.points.shape == (4, 30, 2)
    assert s.point_risk is not None and s.point_risk.shape == (4, 30)
    assert res.selected_cost == 2.0 and res.selected_components == {
        "reference_lane": 1.0,
        "static_obstacle": 1.0,
        "traffic_light": 1.0,
        "collision": 1.0,
    }


def test_trajectory_only_result_has_no_samples() -> None:
    client, _, _ = client_with([ok(response_doc(samples=False))])
    with client:
        res = client.plan(REQUEST, return_="trajectory")
    assert res.samples is None and res.cost is None and res.selected_cost is None


@pytest.mark.parametrize(
    "breaks",
    [
        lambda d: d.update(trajectory=d["trajectory"][:29]),
        lambda d: d.update(status="great"),
        lambda d: d["samples"].update(cost=[1.0]),
        lambda d: d.pop("model"),
    ],
)
def test_malformed_200_raises_response_error(breaks: Callable[[dict], None]) -> None:
    doc = response_doc()
    breaks(doc)
    client, _, _ = client_with([ok(doc)])
    with client, pytest.raises(PlanResponseError):
        client.plan(REQUEST)


def test_retry_after_forms() -> None:
    now = datetime(2026, 1, 1, 12, 0, 0, tzinfo=UTC)
    assert parse_retry_after("2") == 2.0
    assert parse_retry_after("Thu, 01 Jan 2026 12:00:03 GMT", now) == pytest.approx(3.0)
    assert parse_retry_after("Thu, 01 Jan 2026 11:00:00 GMT", now) == 0.0
    assert parse_retry_after("soon") is None and parse_retry_after(None) is None


def test_backoff_grows_and_is_capped() -> None:
    import random

    policy = RetryPolicy(retries=10, backoff=0.1, backoff_max=0.5)
    rng = random.Random(0)
    delays = [policy.delay(i, None, rng) for i in range(6)]
    assert all(0.05 <= d <= 0.1 for d in delays[:1])
    assert all(d <= 0.5 for d in delays) and max(delays) >= 0.25
    assert policy.delay(0, 60.0, rng) <= 5.0 + 0.1  # Retry-After capped


def test_build_document_from_plan_request(request_doc: dict[str, Any]) -> None:
    from riskmap.contract import parse_request

    doc = build_document(parse_request(request_doc), return_="trajectory")
    assert doc["options"]["return"] == "trajectory" and "return_" not in doc["options"]
    assert len(doc["ego"]["states"]) == len(request_doc["ego"]["states"])


def test_async_client_retries_like_the_sync_one() -> None:
    seen: list[httpx.Request] = []
    events: list[RetryEvent] = []

    async def handler(request: httpx.Request) -> httpx.Response:
        return scripted([shed(), httpx.Response(422, json={"detail": "d", "errors": []})], seen)(
            request
        )

    async def go() -> None:
        async with AsyncPlanClient(
            "http://test",
            transport=httpx.MockTransport(handler),
            retries=3,
            retry_after_cap=0.01,
            on_retry=events.append,
        ) as client:
            with pytest.raises(InvalidRequestError) as info:
                await client.plan(REQUEST)
            assert info.value.attempts == 2

    asyncio.run(go())
    assert len(seen) == 2 and [e.status for e in events] == [503]


def test_the_client_needs_no_service_dependencies() -> None:
    """With torch, onnxruntime, fastapi, starlette, uvicorn and the service package made
    unimportable, the library and the command line still import and plan (mock transport)."""
    import subprocess
    import sys

    code = """
import sys, importlib.abc
BLOCKED = {"torch", "onnxruntime", "fastapi", "starlette", "uvicorn", "service", "model_export"}
class Block(importlib.abc.MetaPathFinder):
    def find_spec(self, name, path=None, target=None):
        if name.split(".")[0] in BLOCKED:
            raise ImportError(f"blocked: {name}")
        return None
sys.meta_path.insert(0, Block())
import httpx, numpy as np
import clients, clients.cli, clients.load, clients.replay, clients.plot
t = np.round(np.arange(1, 31) * 0.1, 6)
doc = {"status": "ok", "model": {"name": "m", "version": "1", "sha256": ""},
       "trajectory": np.column_stack([t] + [t * 0] * 5).tolist(), "selected_index": -1}
mock = httpx.MockTransport(lambda r: httpx.Response(200, json=doc))
with clients.PlanClient(transport=mock) as c:
    assert c.plan({}).trajectory.shape == (30, 6)
print("ok")
"""
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0 and out.stdout.strip() == "ok", out.stderr
