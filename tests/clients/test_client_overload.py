"""Retries against a real service that sheds load (``RISKMAP_CONCURRENCY_LIMIT=1``).

The service takes a plan's concurrency slot once the whole body has arrived (issue 20: a slow
client holds no slot), so the slot is held by a plan that takes seconds (2500 samples among 128
agents, under the test servers' 10 s budget): while it runs, every other plan is shed with
503 + ``Retry-After: 1``, deterministically.
"""

from __future__ import annotations

import threading
import time
from typing import Any

import httpx
import numpy as np
import orjson
import pytest
import service_helpers as helpers

from clients import PlanClient, RetryEvent, ServiceUnavailableError
from clients.load import LoadConfig, run_load
from riskmap.synthetic import random_traffic, straight_road


def slow_request() -> dict[str, Any]:
    """A valid request that plans for seconds: 2500 samples among 128 agents."""
    agents = random_traffic(np.random.default_rng(5), 128)
    return helpers.plain(straight_road(lanes=4, ego_lane=1, agents=agents, num_samples=2500))


class SlotHolder:
    """A slow plan request in a thread; entered once it holds the service's only slot."""

    def __init__(self, url: str, doc: dict[str, Any] | None = None) -> None:
        self.url = url
        self.body = orjson.dumps(slow_request())
        self.status: int | None = None
        self.thread = threading.Thread(target=self._post, daemon=True)

    def _post(self) -> None:
        r = httpx.post(
            f"{self.url}/v1/plan",
            content=self.body,
            headers={"content-type": "application/json"},
            timeout=120.0,
        )
        self.status = r.status_code

    def __enter__(self) -> SlotHolder:
        self.thread.start()
        deadline = time.monotonic() + 20.0
        while time.monotonic() < deadline:  # until the held request has the slot
            if "riskmap_plan_in_flight 1.0" in httpx.get(f"{self.url}/metrics").text:
                return self
            time.sleep(0.01)
        raise RuntimeError("the held request never took the slot")

    def release(self, *_: object) -> None:
        """Nothing to release: the slow plan frees the slot when it is done."""

    def __exit__(self, *exc: object) -> None:
        self.thread.join(120.0)


def test_shed_request_is_retried_until_served(
    overload_server: Any, request_doc: dict[str, Any]
) -> None:
    with SlotHolder(overload_server.url, request_doc) as holder:
        events: list[RetryEvent] = []

        def on_retry(ev: RetryEvent) -> None:
            events.append(ev)
            holder.release()  # the slot frees up once the slow plan is done

        with PlanClient(
            overload_server.url, retries=300, retry_after_cap=0.2, on_retry=on_retry
        ) as client:
            res = client.plan(request_doc)
    assert res.status == "ok" and res.trajectory.shape == (30, 6)
    assert res.attempts > 1 and res.attempts == len(events) + 1
    first = events[0]
    assert first.status == 503 and first.reason == "503" and first.retry_after == 1.0
    # the capped Retry-After (0.2 s) plus jitter; later waits may grow with the exponential
    # back-off, since the slow plan holds the slot for seconds
    assert 0.2 <= first.delay_s <= 0.2 + 0.05
    assert all(e.delay_s >= 0.2 for e in events if e.status == 503)
    assert res.elapsed_ms >= res.latency_ms
    assert holder.status == 200  # the held request itself was planned


def test_retries_exhausted_raise_the_typed_503(
    overload_server: Any, request_doc: dict[str, Any]
) -> None:
    with SlotHolder(overload_server.url, request_doc):
        events: list[RetryEvent] = []
        with (
            PlanClient(
                overload_server.url,
                encoding="json",
                retries=2,
                retry_after_cap=0.01,
                on_retry=events.append,
            ) as client,
            pytest.raises(ServiceUnavailableError) as info,
        ):
            client.plan(request_doc)
    err = info.value
    assert err.status == 503 and err.attempts == 3 and len(events) == 2
    assert err.retry_after == 1.0 and "overloaded" in err.detail and err.errors == []
    assert err.request_id == "test-1"


def test_load_counts_shed_requests_as_503(
    overload_server: Any, request_doc: dict[str, Any]
) -> None:
    with SlotHolder(overload_server.url, request_doc):
        report = run_load(
            request_doc, LoadConfig(url=overload_server.url, concurrency=2, count=6, retries=0)
        )
    assert report["requests"] == 6 and report["ok"] == 0
    assert report["errors"] == {"503": 6} and report["status_codes"] == {"503": 6}
    assert report["latency_ms"]["count"] == 0 and report["error_latency_ms"]["count"] == 6
