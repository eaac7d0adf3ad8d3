"""One planning cycle for every caller (riskmap.planner.cycle): the command line's plan_request
and the service run the same run_cycle, so they answer the same document for the same request;
a sample budget degrades the answer; a clipped context degrades it; return "trajectory"
selects lazily and chooses what full evaluation chooses."""

from __future__ import annotations

from typing import Any

import numpy as np

from riskmap.context import ContextLimits, DrivingContext
from riskmap.contract import TIMING_STAGES, PlanRequest, parse_request
from riskmap.planner import plan, plan_request, run_cycle
from riskmap.prediction import constant_velocity
from riskmap.synthetic import SyntheticAgent, straight_road


def _scene(**options: Any) -> dict[str, Any]:
    agents: list[SyntheticAgent] = [
        {"id": "lead", "type": "vehicle", "x": 25.0, "y": 0.0, "vx": 6.0},
        {"id": "side", "type": "vehicle", "x": 5.0, "y": 3.5, "vx": 9.0},
        {"id": "cyc", "type": "cyclist", "x": 40.0, "y": -2.0, "vx": 4.0},
    ]
    doc = straight_road(lanes=2, ego_speed=9.0, agents=agents)
    doc["options"].update(options)
    return doc


def test_plan_request_is_run_cycle_with_its_stage_timings() -> None:
    doc = _scene(num_samples=200)
    answer = plan_request(doc)
    timing = answer.pop("timing_ms")
    assert list(timing) == [*TIMING_STAGES[:4], "total"]  # no encode stage in the CLI
    assert timing["total"] >= sum(timing[k] for k in TIMING_STAGES[:4]) - 1e-6
    cycle = run_cycle(parse_request(doc))
    assert cycle.document == answer
    assert cycle.status == answer["status"] == "ok" and cycle.samples == cycle.requested == 200
    assert cycle.marks[0] <= cycle.marks[1] <= cycle.marks[2]


def test_a_sample_budget_degrades_the_answer_and_says_why() -> None:
    req = parse_request(_scene(num_samples=400))
    seen: list[float] = []

    def half(ctx: DrivingContext, r: PlanRequest, t_inference: float) -> tuple[int, list[str]]:
        seen.append(t_inference)
        return r.options.num_samples // 2, ["deadline: half of them"]

    cycle = run_cycle(req, sample_count=half)
    assert seen == [cycle.marks[1]]  # asked once, with the clock after inference
    assert cycle.samples == 200 and cycle.requested == 400
    assert cycle.degraded == ["deadline"] and cycle.status == "degraded"
    assert cycle.document["status"] == "degraded"
    assert "deadline: half of them" in cycle.document["warnings"]
    assert abs(cycle.document["samples"]["count"] - 200) <= 20  # the lattice's nearest grid
    full = run_cycle(req)
    assert full.document["samples"]["count"] > cycle.document["samples"]["count"]


def test_a_clipped_context_degrades_an_ok_answer() -> None:
    req = parse_request(_scene(num_samples=100))
    cycle = run_cycle(req, limits=ContextLimits(max_agents=1))
    assert cycle.ctx.warnings and cycle.degraded == ["clipped"]
    assert cycle.result.status == "ok" and cycle.status == "degraded"
    assert run_cycle(req).status == "ok"


def test_return_trajectory_selects_lazily_and_chooses_as_full_evaluation() -> None:
    doc = _scene(num_samples=400, **{"return": "trajectory"})
    cycle = run_cycle(parse_request(doc))
    assert "samples" not in cycle.document
    ctx = DrivingContext.from_request(doc)
    full = plan(ctx, constant_velocity(ctx), None, 400)
    assert cycle.result.selected_index == full.selected_index
    np.testing.assert_allclose(cycle.result.trajectory, full.trajectory, atol=1e-9)
    # lazily: the collision term was integrated for fewer samples than full evaluation
    assert cycle.result.timing_ms.get("evaluated", full.lattice.count) < full.lattice.count
