"""The planner's kernels in the service: start-up log, /v1/model, the metric, the numpy fallback,
and the lazy selection behind ``return: "trajectory"`` (real uvicorn servers on loopback)."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import pytest
from service_helpers import Server, decode, plain, post_plan

from riskmap.synthetic import LANE_WIDTH, straight_road


@pytest.fixture(scope="module")
def compiled_server(start_server: Callable[..., Server]) -> Server:
    return start_server(RISKMAP_BUDGET_MS="10000")  # no deadline cuts: the same samples


@pytest.fixture(scope="module")
def numpy_server(start_server: Callable[..., Server]) -> Server:
    return start_server(RISKMAP_KERNELS="numpy", RISKMAP_BUDGET_MS="10000")


@pytest.mark.parametrize("which", ["compiled", "numpy"])
def test_the_kernels_in_use_are_logged_shown_and_exported(
    which: str, compiled_server: Server, numpy_server: Server
) -> None:
    server = compiled_server if which == "compiled" else numpy_server
    with server.client() as c:
        kernels = c.get("/v1/model").json()["kernels"]
        metrics = c.get("/metrics").text
    backend = kernels["backend"]
    if which == "numpy":
        assert backend == "numpy" and "RISKMAP_KERNELS=numpy" in kernels["reason"]
    else:
        assert backend in ("c-avx2", "c-scalar"), kernels
    assert f"planner kernels: {backend}" in server.log_text()
    assert f'riskmap_kernels_info{{backend="{backend}"' in metrics


def busy_request(level: str) -> dict[str, Any]:
    """Three lanes with 12 vehicles around the ego (P_col shapes the choice), 400 samples."""
    agents = [
        {"id": f"v{k}", "x": -15.0 + 9.0 * k, "y": (k % 3) * LANE_WIDTH, "vx": 6.0 + (k % 4)}
        for k in range(12)
        if not (k % 3 == 1 and abs(-15.0 + 9.0 * k) < 8.0)  # none on the ego
    ]
    doc = straight_road(
        lanes=3, ego_lane=1, agents=agents, origin=(4000.0, -1400.0), heading=0.7,
        options={"return": level, "num_samples": 400},
    )  # fmt: skip
    return plain(doc)


def test_trajectory_answers_equal_the_summary_choice(
    compiled_server: Server, numpy_server: Server
) -> None:
    """``return: "trajectory"`` (lazy) picks the sample ``summary`` (every sample evaluated)
    picks, with the compiled kernels and with numpy; ``summary`` still has every sample."""
    answers = {}
    for name, server in (("compiled", compiled_server), ("numpy", numpy_server)):
        with server.client() as c:
            for level in ("trajectory", "summary"):
                r = post_plan(c, busy_request(level))
                assert r.status_code == 200, r.text
                answers[name, level] = decode(r)
    for name in ("compiled", "numpy"):
        lazy, full = answers[name, "trajectory"], answers[name, "summary"]
        assert "samples" not in lazy and full["samples"]["count"] >= 300
        assert len(full["samples"]["cost"]) == full["samples"]["count"]
        assert lazy["selected_index"] == full["selected_index"] >= 0
        assert lazy["trajectory"] == full["trajectory"]
        assert lazy["status"] == full["status"] and lazy["warnings"] == full["warnings"]
    assert answers["compiled", "summary"]["trajectory"] == answers["numpy", "summary"]["trajectory"]
