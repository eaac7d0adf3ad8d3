"""Mutation fuzz of POST /v1/plan, in process: no mutated request may get a 5xx.

Each example mutates ``examples/request.json`` (delete or add keys and list items, swap types,
extreme finite numbers, small and large shifts, collapsed polylines, copied agents) and posts it
in JSON or msgpack to the app with the committed learned model. Every answer must be 200 or a
4xx with the contract's error body, and a valid request must still be answered afterwards. The
examples are derandomised (the same ones on every run), so the test is not flaky; it guards the
fixes of the first fuzz run (coordinates of 1e300 m, 20 km routes, a 1e-320 m wide ego).
"""

from __future__ import annotations

import copy
import json
import random
import time
from collections.abc import Iterator
from typing import Any

import msgpack
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from service.app import create_app
from service.settings import REPO_ROOT, Settings

TestClient = pytest.importorskip("fastapi.testclient").TestClient

BASE: dict[str, Any] = json.loads((REPO_ROOT / "examples" / "request.json").read_text())
ODD_VALUES: list[Any] = [
    None, True, 0, -1, 1e308, -1e308, 1e-320, 2**63, 9.9e6, -9.9e6, 149.0, 3599.0, "", "x",
    [], {}, [[]], [0], [0, 0], [[0, 0]], [1e9, 1e9], {"a": 1}, -0.0, "red", "vehicle",
]  # fmt: skip


def _paths(x: Any, p: tuple[Any, ...] = ()) -> Iterator[tuple[Any, ...]]:
    """Paths to the nodes of a document (the first three and the last item of each list)."""
    yield p
    if isinstance(x, dict):
        for k, v in x.items():
            yield from _paths(v, (*p, k))
    elif isinstance(x, list):
        idx = list(range(min(len(x), 3))) + ([len(x) - 1] if len(x) > 3 else [])
        for i in idx:
            yield from _paths(x[i], (*p, i))


def _node(x: Any, p: tuple[Any, ...]) -> Any:
    for k in p:
        x = x[k]
    return x


def mutate(doc: dict[str, Any], rng: random.Random) -> dict[str, Any]:
    """One to three random edits of a copy of ``doc``."""
    d = copy.deepcopy(doc)
    for _ in range(rng.choice((1, 1, 2, 3))):
        p = rng.choice([q for q in _paths(d) if q])
        parent, k = _node(d, p[:-1]), p[-1]
        v = parent[k]
        number = isinstance(v, int | float) and not isinstance(v, bool)
        op = rng.random()
        if op < (0.15 if isinstance(parent, dict) else 0.25):  # drop a key or an item
            del parent[k]
        elif op < 0.35 and isinstance(parent, list):
            parent.append(copy.deepcopy(v))
        elif op < 0.5 and number:
            parent[k] = v * rng.choice((-1, 0, 1e-6, 1.0, 1e3, 1e6)) + rng.choice(
                (0.0, 1e-9, 0.5, 50.0, -3000.0, 9.9e6)
            )
        elif op < 0.55 and isinstance(v, list) and v and isinstance(v[0], list):
            parent[k] = [copy.deepcopy(v[0]) for _ in v]  # every point the same
        elif op < 0.6 and isinstance(v, list) and v and isinstance(v[0], dict):
            parent[k] = [dict(copy.deepcopy(v[0]), id=f"c{j}") for j in range(rng.choice((2, 60)))]
        elif op < 0.65 and isinstance(parent, list) and len(parent) > 1:
            rng.shuffle(parent)
        else:
            parent[k] = copy.deepcopy(rng.choice(ODD_VALUES))
    return d


def encode(doc: dict[str, Any], rng: random.Random) -> tuple[bytes, str]:
    if rng.random() < 0.5:
        try:
            return msgpack.packb(doc), "application/msgpack"
        except OverflowError:  # 2**63 has no msgpack integer: send it as JSON
            pass
    return json.dumps(doc).encode(), "application/json"


@pytest.fixture(scope="module")
def client() -> Iterator[Any]:
    with TestClient(create_app(Settings(warmup_runs=1)), raise_server_exceptions=False) as c:
        deadline = time.monotonic() + 60.0
        while c.get("/readyz").status_code != 200:
            assert time.monotonic() < deadline, "not ready"
            time.sleep(0.05)
        yield c


@settings(
    max_examples=300,
    derandomize=True,
    deadline=None,
    database=None,
    suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow],
)
@given(seed=st.integers(min_value=0, max_value=2**32 - 1))
def test_no_mutated_request_gets_a_5xx(client: Any, seed: int) -> None:
    rng = random.Random(seed)
    doc = mutate(BASE, rng)
    body, media = encode(doc, rng)
    r = client.post("/v1/plan", content=body, headers={"content-type": media})
    assert r.status_code == 200 or 400 <= r.status_code < 500, (r.status_code, r.text[:300], doc)
    if r.status_code != 200:  # the error body, in the request's encoding
        msgpack_body = "msgpack" in r.headers["content-type"]
        assert "detail" in (msgpack.unpackb(r.content) if msgpack_body else r.json())


def test_a_valid_request_after_the_fuzz(client: Any) -> None:
    r = client.post("/v1/plan", json=BASE)
    assert r.status_code == 200 and r.json()["status"] in ("ok", "degraded", "fallback")
