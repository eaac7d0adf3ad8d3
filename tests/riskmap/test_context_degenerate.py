"""Real map data is not an error (issue 18, item 5): degenerate elements of the optional context
are dropped with a warning, a degenerate route line too while a usable one remains, and a
degenerate obstacle outline is kept as the small polygon around its points."""

from __future__ import annotations

import copy
from typing import Any

import numpy as np
import pytest

from riskmap.context import DEGENERATE_OBSTACLE_M, DrivingContext
from riskmap.contract import parse_request
from riskmap.errors import RequestError
from riskmap.planner import plan
from riskmap.prediction import constant_velocity
from riskmap.synthetic import straight_road


def base() -> dict[str, Any]:
    return straight_road(
        lanes=3,
        ego_lane=1,
        agents=[{"id": "lead", "x": 30.0, "y": 3.5, "vx": 8.0}],
        obstacles=[(60.0, -3.3, 4.5, 1.9)],
        lights=[(80.0, "red")],
        origin=(1200.0, -300.0),
        heading=0.4,
    )


def degenerate(doc: dict[str, Any]) -> dict[str, Any]:
    d = copy.deepcopy(doc)
    m = d["map"]
    p = m["route"][0]["centerline"][3]
    q = [p[0] + 5.0, p[1]]
    stubs = [{"id": "zero", "centerline": [p, p]}, {"id": "dups", "centerline": [p, p, p, p]}]
    m["lanes"] = [*stubs, *m.get("lanes", [])]
    m["crosswalks"] = [{"id": "sliver", "polygon": [p, p, q]}]
    m["traffic_lights"].append({"id": "dot", "stop_line": [p, p], "state": "red"})
    return d


def test_two_identical_points_are_valid_plan_v1() -> None:
    """plan-v1 asks for at least 2 points, not distinct ones."""
    d = degenerate(base())
    assert (
        parse_request(d).map.lanes[0].centerline[0] == parse_request(d).map.lanes[0].centerline[1]
    )


def test_degenerate_context_is_dropped_with_warnings_and_the_plan_is_unchanged() -> None:
    doc = base()
    clean = DrivingContext.from_request(doc)
    ctx = DrivingContext.from_request(degenerate(doc))
    assert ctx.lane_ids == clean.lane_ids  # "zero" and "dups" dropped
    assert ctx.crosswalk_ids == clean.crosswalk_ids
    assert ctx.light_ids == clean.light_ids and ctx.stop_lines.shape == clean.stop_lines.shape
    joined = " | ".join(ctx.warnings)
    assert "map.lanes: 2 degenerate elements dropped (fewer than 2 distinct points): 0, 1" in joined
    assert (
        "map.crosswalks: 1 degenerate element dropped (fewer than 3 distinct points): 0" in joined
    )
    assert "map.traffic_lights: 1 degenerate element dropped (a stop line of zero length)" in joined
    a = plan(clean, constant_velocity(clean), None, 200)
    b = plan(ctx, constant_velocity(ctx), None, 200)
    assert a.selected_index == b.selected_index and a.status == b.status
    np.testing.assert_array_equal(a.trajectory, b.trajectory)


@pytest.mark.parametrize("position", [0, 1, 2])
def test_a_degenerate_route_line_is_dropped_while_a_usable_one_remains(position: int) -> None:
    doc = base()
    d = copy.deepcopy(doc)
    p = d["map"]["route"][0]["centerline"][0]
    d["map"]["route"].insert(position, {"id": "stub", "centerline": [p, p]})
    ctx = DrivingContext.from_request(d)
    clean = DrivingContext.from_request(doc)
    assert ctx.route_ids == clean.route_ids
    expected = [i for i in range(len(d["map"]["route"])) if i != position]
    assert ctx.route_source.tolist() == expected
    assert (
        f"map.route: 1 degenerate element dropped (fewer than 2 distinct points): {position}"
        in (ctx.warnings)
    )
    np.testing.assert_allclose(ctx.route_speed_limits, clean.route_speed_limits)


@pytest.mark.parametrize("position", [0, 1, 3])
def test_samples_index_the_request_route_when_a_line_is_dropped(position: int) -> None:
    """``riskmap plan`` (plan_request) and the service build one answer: a sample's
    ``route_index`` indexes the request's ``map.route``, the dropped stub never among them."""
    from riskmap.planner import plan_request

    doc = base()
    d = copy.deepcopy(doc)
    p = d["map"]["route"][0]["centerline"][0]
    d["map"]["route"].insert(position, {"id": "stub", "centerline": [p, p]})
    got = plan_request(d)["samples"]["route_index"]
    ref = plan_request(doc)["samples"]["route_index"]
    assert position not in got
    assert [i - (i > position) for i in got] == ref


def test_no_usable_route_line_is_refused() -> None:
    d = base()
    for line in d["map"]["route"]:
        line["centerline"] = [line["centerline"][1]] * 3
    with pytest.raises(RequestError) as info:
        DrivingContext.from_request(d)
    assert info.value.issues[0].loc == ("map", "route", 0, "centerline")


@pytest.mark.parametrize("outline", ["point", "segment"])
def test_a_degenerate_obstacle_is_kept_around_its_points(outline: str) -> None:
    d = base()
    p = [1200.0 + 20.0, -300.0 + 8.0]
    pts = [p, p, p] if outline == "point" else [p, p, [p[0] + 3.0, p[1]]]
    d["map"]["static_obstacles"].append({"id": "bollard", "polygon": pts})
    ctx = DrivingContext.from_request(d)
    assert "bollard" in ctx.obstacle_ids
    poly = ctx.obstacles[ctx.obstacle_ids.index("bollard")]
    assert poly.shape == (8, 2)
    ego_pts = ctx.pose.inverse_transform_points(np.asarray(pts, dtype=float))
    # the 8-gon contains its points and reaches no further than the inflation's diagonal
    centre = ego_pts.mean(axis=0)
    assert np.all(np.linalg.norm(poly - centre, axis=1) <= np.ptp(ego_pts[:, 0]) + 0.2)
    assert np.ptp(poly[:, 1]) >= 2 * DEGENERATE_OBSTACLE_M - 1e-9
    assert any(
        "map.static_obstacles: 1 degenerate element kept as the 8-gon" in w for w in ctx.warnings
    )
