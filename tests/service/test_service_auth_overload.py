"""API key (401) and load shedding (503 + Retry-After), each on a server of its own."""

from __future__ import annotations

import asyncio
from collections.abc import Callable

import httpx
import numpy as np
import pytest
from service_helpers import Server, decode, encode, plain, post_plan, valid_request

from riskmap.synthetic import random_traffic, straight_road

API_KEY = "s3cret-key"


@pytest.fixture(scope="module")
def auth_server(start_server: Callable[..., Server]) -> Server:
    return start_server(cli=True, RISKMAP_API_KEY=API_KEY)  # through `riskmap serve`


@pytest.fixture(scope="module")
def overload_server(start_server: Callable[..., Server]) -> Server:
    # one plan in flight per worker; a long budget so that the slow requests stay slow
    return start_server(RISKMAP_CONCURRENCY_LIMIT="1", RISKMAP_BUDGET_MS="10000")


# ---------------------------------------------------------------------------------------------
# API key
# ---------------------------------------------------------------------------------------------
@pytest.mark.parametrize(
    "headers",
    [
        {},
        {"x-api-key": "wrong"},
        {"authorization": "Bearer wrong"},
        {"authorization": f"Basic {API_KEY}"},
        {"x-api-key": ""},
    ],
)
@pytest.mark.parametrize("enc", ["json", "msgpack"])
def test_missing_or_wrong_key_is_401(
    auth_server: Server, headers: dict[str, str], enc: str
) -> None:
    with auth_server.client() as c:
        r = post_plan(c, valid_request(), enc, **headers)
        assert r.status_code == 401
        assert "bearer" in r.headers["www-authenticate"].lower()
        body = decode(r)
        assert set(body) == {"detail", "errors"} and "API key" in body["detail"]
        assert c.get("/v1/model", headers=headers).status_code == 401
        # the next, authorised request is served
        assert post_plan(c, valid_request(), enc, **{"x-api-key": API_KEY}).status_code == 200


@pytest.mark.parametrize(
    "headers", [{"x-api-key": API_KEY}, {"authorization": f"Bearer {API_KEY}"}]
)
def test_right_key_is_served(auth_server: Server, headers: dict[str, str]) -> None:
    with auth_server.client(headers=headers) as c:
        r = post_plan(c, valid_request(), "msgpack", path="/plan")
        assert r.status_code == 200
        assert len(decode(r)["trajectory"]) == 30
        assert c.get("/v1/model").json()["kind"] == "onnx"  # the committed default model


def test_health_ready_metrics_stay_open(auth_server: Server) -> None:
    with auth_server.client() as c:
        for path in ("/healthz", "/readyz", "/metrics", "/openapi.json"):
            assert c.get(path).status_code == 200, path
        assert 'code="401"' in c.get("/metrics").text


# ---------------------------------------------------------------------------------------------
# Overload
# ---------------------------------------------------------------------------------------------
def slow_request() -> dict:
    """900 samples among 32 agents: hundreds of milliseconds of planning."""
    agents = random_traffic(np.random.default_rng(7), 32)
    return plain(straight_road(lanes=3, ego_lane=1, agents=agents, num_samples=900))


async def _fire(url: str, n: int, body: bytes, headers: dict[str, str]) -> list[httpx.Response]:
    async with httpx.AsyncClient(base_url=url, timeout=60.0) as c:
        return await asyncio.gather(
            *(c.post("/v1/plan", content=body, headers=headers) for _ in range(n))
        )


@pytest.mark.parametrize("enc", ["json", "msgpack"])
def test_overload_sheds_with_503_and_retry_after(overload_server: Server, enc: str) -> None:
    body, headers = encode(slow_request(), enc)
    responses = asyncio.run(_fire(overload_server.url, 4, body, headers))
    codes = sorted(r.status_code for r in responses)
    shed = [r for r in responses if r.status_code == 503]
    assert shed, codes
    assert set(codes) <= {200, 503}, codes
    assert 200 in codes, codes
    for r in shed:
        assert int(r.headers["retry-after"]) >= 1
        doc = decode(r)
        assert "overloaded" in doc["detail"] and doc["errors"] == []
        if enc == "msgpack":
            assert r.headers["content-type"] == "application/msgpack"
    for r in responses:
        if r.status_code == 200:
            assert len(decode(r)["trajectory"]) == 30
    # the slot is free again: the next request is planned
    with overload_server.client() as c:
        assert post_plan(c, valid_request(), enc).status_code == 200
        metrics = c.get("/metrics").text
    assert "riskmap_plan_shed_total" in metrics
    assert 'riskmap_plan_requests_total{code="503"' in metrics
    assert "riskmap_plan_in_flight 0.0" in metrics


def test_shed_before_reading_the_body(overload_server: Server) -> None:
    """While a plan holds the only slot, even a malformed body is shed (never read)."""

    async def scenario() -> tuple[int, int]:
        slow, headers = encode(slow_request(), "json")
        async with httpx.AsyncClient(base_url=overload_server.url, timeout=60.0) as c:
            first = asyncio.create_task(c.post("/v1/plan", content=slow, headers=headers))
            for _ in range(200):  # wait until the slow plan holds the slot
                if "riskmap_plan_in_flight 1.0" in (await c.get("/metrics")).text:
                    break
                await asyncio.sleep(0.01)
            second = await c.post("/v1/plan", content=b"{", headers=headers)
            return (await first).status_code, second.status_code

    first, second = asyncio.run(scenario())
    assert (first, second) == (200, 503)
