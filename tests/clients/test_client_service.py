"""The client library against a real service on loopback, in both encodings."""

from __future__ import annotations

import asyncio
import copy
from typing import Any

import numpy as np
import pytest
import service_helpers as helpers

from clients import (
    AsyncPlanClient,
    InvalidRequestError,
    PlanClient,
    PlanConnectionError,
    RetryEvent,
    UnauthorizedError,
)
from riskmap.contract import RISK_COMPONENTS, parse_request


@pytest.mark.parametrize("enc", ["json", "msgpack"])
def test_plan_in_both_encodings(server: Any, request_doc: dict[str, Any], enc: str) -> None:
    with PlanClient(server.url, encoding=enc) as client:
        res = client.plan(request_doc)
    assert res.encoding == enc and res.status == "ok" and res.attempts == 1
    assert res.request_id == "test-1" and res.frame == "map"
    assert res.trajectory.shape == (30, 6)
    assert np.allclose(res.t, np.arange(1, 31) * 0.1)
    # the plan starts at the ego (a city-sized map frame) and moves forward
    ego = np.asarray(request_doc["ego"]["states"][-1])
    assert np.linalg.norm(res.xy[0] - ego[1:3]) < 3.0
    assert np.linalg.norm(res.xy[-1] - ego[1:3]) > 10.0
    s = res.samples
    assert s is not None and s.count == s.cost.shape[0] == s.risk.shape[0] > 50
    assert set(s.components) == set(RISK_COMPONENTS)
    assert np.allclose(s.component_matrix.sum(axis=1), s.risk)  # docs/api.md
    assert s.points is None and s.point_risk is None  # summary, not full
    # the plan is the least-cost sample among the valid ones
    assert s.valid[res.selected_index]
    assert res.selected_cost == pytest.approx(float(s.cost[s.valid].min()))
    assert res.timing_ms["total"] > 0 and res.server_timing and "planning;dur=" in res.server_timing


def test_encodings_give_the_same_plan(server: Any, request_doc: dict[str, Any]) -> None:
    with PlanClient(server.url, encoding="json") as a, PlanClient(server.url) as b:
        ra, rb = a.plan(request_doc), b.plan(request_doc)
    assert ra.selected_index == rb.selected_index
    assert np.array_equal(ra.trajectory, rb.trajectory)  # float64 end to end in both


def test_full_return_has_per_point_arrays(server: Any, request_doc: dict[str, Any]) -> None:
    with PlanClient(server.url) as client:
        res = client.plan(request_doc, return_="full", num_samples=100)
    s = res.samples
    assert s is not None and s.full and s.points is not None and s.point_risk is not None
    S = s.count
    assert s.points.shape == (S, 30, 2) and s.point_risk.shape == (S, 30)
    assert s.valid.shape == s.route_index.shape == (S,)
    assert np.allclose(s.points[res.selected_index], res.xy)  # the chosen sample's points
    assert np.allclose(s.point_risk.mean(axis=1), s.risk)  # risk is the mean over 30 points
    assert set(np.unique(s.route_index)) <= set(range(len(request_doc["map"]["route"])))


def test_trajectory_return_and_ego_frame(server: Any, request_doc: dict[str, Any]) -> None:
    with PlanClient(server.url) as client:
        res = client.plan(request_doc, return_="trajectory", output_frame="ego")
    assert res.samples is None and res.frame == "ego"
    assert np.linalg.norm(res.xy[0]) < 3.0 and res.xy[-1, 0] > 10.0  # forward along ego x


def test_plan_request_model_is_accepted(server: Any, request_doc: dict[str, Any]) -> None:
    with PlanClient(server.url, encoding="json") as client:
        res = client.plan(parse_request(request_doc), request_id="typed")
    assert res.request_id == "typed" and res.trajectory.shape == (30, 6)


@pytest.mark.parametrize("enc", ["json", "msgpack"])
def test_422_is_typed_located_and_not_retried(
    server: Any, request_doc: dict[str, Any], enc: str
) -> None:
    bad = copy.deepcopy(request_doc)
    bad["ego"]["states"][3] = bad["ego"]["states"][3][:5]  # a 5-column row
    bad["agents"][1]["type"] = "truck"
    events: list[RetryEvent] = []
    with PlanClient(server.url, encoding=enc, retries=3, on_retry=events.append) as client:
        with pytest.raises(InvalidRequestError) as info:
            client.plan(bad)
        err = info.value
        assert err.status == 422 and err.attempts == 1 and events == []
        assert err.request_id == "test-1"
        assert err.body["errors"] and all(isinstance(e.loc, tuple) for e in err.errors)
        locs = err.locations
        assert any(loc[:3] == ("ego", "states", 3) for loc in locs), locs
        assert ("agents", 1, "type") in locs, locs
        # the next request is served normally
        assert client.plan(request_doc).status == "ok"


def test_api_key(start_server: Any, request_doc: dict[str, Any]) -> None:
    guarded = start_server(RISKMAP_API_KEY="s3cret")
    with PlanClient(guarded.url, retries=3) as client:
        with pytest.raises(UnauthorizedError) as info:
            client.plan(request_doc)
        assert info.value.status == 401 and info.value.attempts == 1
        assert "API key" in info.value.detail
        assert client.health() == {"status": "alive"}  # open without a key
    with PlanClient(guarded.url, api_key="s3cret") as client:
        assert client.plan(request_doc).trajectory.shape == (30, 6)
        assert client.model()["kind"] == "handset"


def test_health_ready_model(server: Any) -> None:
    with PlanClient(server.url) as client:
        assert client.health() == {"status": "alive"}
        ready = client.ready()
        assert ready.ready and ready.status_code == 200 and ready.model is not None
        model = client.model()
        assert model["kind"] == "handset" and model["name"] == ready.model.name
        assert client.wait_ready(timeout=5.0).ready


def test_connection_refused_is_retried_then_raised() -> None:
    port = helpers.free_port()  # nothing listens there
    events: list[RetryEvent] = []
    with PlanClient(
        f"http://127.0.0.1:{port}", retries=2, backoff=0.01, on_retry=events.append
    ) as client:
        with pytest.raises(PlanConnectionError) as info:
            client.plan({"request_id": "nowhere"})
        assert info.value.attempts == 3 and info.value.request_id == "nowhere"
        assert [e.reason for e in events] == ["ConnectError", "ConnectError"]
        assert [e.attempt for e in events] == [1, 2]
        with pytest.raises(PlanConnectionError):
            client.health(retries=0)


def test_async_client(server: Any, request_doc: dict[str, Any]) -> None:
    bad = copy.deepcopy(request_doc)
    bad["options"] = {"num_samples": 5}  # below the minimum of 10

    async def go() -> tuple[list[Any], InvalidRequestError, dict[str, Any]]:
        async with (
            AsyncPlanClient(server.url, encoding="json") as aj,
            AsyncPlanClient(server.url, encoding="msgpack") as am,
        ):
            results = await asyncio.gather(
                aj.plan(request_doc), am.plan(request_doc), am.plan(request_doc, return_="full")
            )
            try:
                await aj.plan(bad)
            except InvalidRequestError as exc:
                err = exc
            else:  # pragma: no cover - the assertion below reports it
                raise AssertionError("no 422")
            assert (await am.ready()).ready
            return results, err, await am.health()

    results, err, health = asyncio.run(go())
    assert [r.encoding for r in results] == ["json", "msgpack", "msgpack"]
    assert all(r.trajectory.shape == (30, 6) for r in results)
    full = results[2].samples
    assert full is not None and full.points is not None
    assert full.points.shape == (full.count, 30, 2)
    assert err.locations == [("options", "num_samples")] and err.attempts == 1
    assert health == {"status": "alive"}
