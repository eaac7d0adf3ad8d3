"""DrivingContext: ego frame, resampling onto the 0.1 s grid, limits and typed errors."""

from __future__ import annotations

import copy

import numpy as np
import pytest

from riskmap.context import (
    HISTORY_T,
    ContextLimits,
    DrivingContext,
    resample_many,
    resample_rows,
)
from riskmap.errors import RequestError
from riskmap.synthetic import straight_road


def test_ego_frame_round_trip_with_city_coordinates() -> None:
    doc = straight_road(lanes=2, origin=(4215.25, -3120.5), heading=2.1, ego_speed=8.0)
    ctx = DrivingContext.from_request(doc)
    assert ctx.pose.x == pytest.approx(4215.25) and ctx.pose.y == pytest.approx(-3120.5)
    # the current ego state is the origin, heading +x, speed along x
    np.testing.assert_allclose(ctx.ego_states[-1], [0.0, 0.0, 0.0, 8.0, 0.0], atol=1e-9)
    # route points map back onto the request's points exactly
    route_map = np.asarray(doc["map"]["route"][0]["centerline"])
    np.testing.assert_allclose(ctx.pose.transform_points(ctx.route_points[0]), route_map, atol=1e-9)
    # the ego 1.5 s ago was 12 m behind, on the x axis of the ego frame
    np.testing.assert_allclose(ctx.ego_states[0, :2], [-12.0, 0.0], atol=1e-9)
    back = ctx.pose.inverse_transform_points(ctx.pose.transform_points(np.array([[3.0, -2.0]])))
    np.testing.assert_allclose(back, [[3.0, -2.0]], atol=1e-12)


def test_resample_tolerates_jitter() -> None:
    rng = np.random.default_rng(3)
    t = HISTORY_T + np.concatenate((rng.uniform(-0.02, 0.02, 15), [0.0]))
    rows = np.column_stack((t, 5.0 * t, np.zeros(16), np.zeros(16), np.full(16, 5.0), np.zeros(16)))
    states, mask = resample_rows(rows)
    assert mask.all()
    np.testing.assert_allclose(states[:, 0], 5.0 * HISTORY_T, atol=1e-9)


def test_resample_masks_gaps_instead_of_inventing() -> None:
    t = np.array([-1.5, -1.4, -1.3, -1.2, -1.1, -1.0, -0.5, -0.4, -0.3])
    rows = np.column_stack((t, t, t, np.zeros_like(t), np.ones_like(t), np.ones_like(t)))
    states, mask = resample_rows(rows)
    expected = np.isin(np.round(HISTORY_T, 2), np.round(t, 2))
    np.testing.assert_array_equal(mask, expected)  # -0.9..-0.6 and -0.2..0 are gaps
    assert np.all(states[~mask] == 0.0)


def test_resample_interpolates_yaw_across_pi() -> None:
    rows = np.array([[-0.14, 0, 0, 3.1, 1, 0], [0.0, 0, 0, -3.1, 1, 0]])
    states, mask = resample_rows(rows)
    assert mask[-2:].all() and not mask[:-2].any()
    # 4/14 of the short way (+0.083 rad through pi), not of the long way through 0
    assert states[-2, 2] == pytest.approx(3.1 + (0.04 / 0.14) * (2 * np.pi - 6.2), abs=1e-9)


def test_resampling_many_histories_at_once_matches_one_at_a_time() -> None:
    # mixed lengths, gaps, jitter, a single row and rows beyond the grid's ends
    rng = np.random.default_rng(5)
    grid = np.round(np.arange(-2.5, 0.31, 0.05), 3)
    histories = []
    for k in (1, 2, 7, 16, 30, 40):
        t = np.sort(rng.choice(grid, k, replace=False)) + rng.normal(0.0, 0.01, k)
        t = np.sort(t)
        xy, v = rng.normal(0, 50, (k, 2)), rng.normal(0, 5, (k, 2))
        histories.append(np.column_stack((t, xy, rng.uniform(-4, 4, k), v)))
    states, mask = resample_many(histories)
    assert states.shape == (6, 16, 5) and mask.shape == (6, 16)
    for i, rows in enumerate(histories):
        one, one_mask = resample_rows(rows)
        np.testing.assert_array_equal(mask[i], one_mask)
        np.testing.assert_allclose(states[i], one, atol=1e-12)
    # the loop the batch replaced: each history searched on its own
    for i, rows in enumerate(histories):
        j = np.searchsorted(rows[:, 0], HISTORY_T, side="left")
        snapped = np.abs(rows[np.clip(j, 0, len(rows) - 1), 0] - HISTORY_T) <= 0.05 + 1e-9
        assert np.all(mask[i][snapped])
    empty_states, empty_mask = resample_many([])
    assert empty_states.shape == (0, 16, 5) and empty_mask.shape == (0, 16)


def test_agent_rows_are_resampled_and_masked() -> None:
    doc = straight_road(agents=[{"x": 20.0, "y": 3.5, "vx": 5.0}])
    doc["agents"][0]["states"] = doc["agents"][0]["states"][:10]  # lost 0.6 s ago
    ctx = DrivingContext.from_request(doc)
    assert ctx.agent_mask[0, :10].all() and not ctx.agent_mask[0, 10:].any()
    np.testing.assert_allclose(ctx.agent_states[0, 9, :2], [20.0 - 5.0 * 0.6, 3.5], atol=1e-9)


def test_too_many_agents_are_clipped_nearest_first_with_a_warning() -> None:
    agents = [{"id": f"a{i}", "x": 10.0 + 2 * i, "y": 3.5, "vx": 1.0} for i in range(12)]
    ctx = DrivingContext.from_request(straight_road(agents=agents), ContextLimits(max_agents=5))
    assert ctx.agent_ids == [f"a{i}" for i in range(5)]
    assert any("agents: 12 given" in w for w in ctx.warnings)


def _bad(mutate) -> RequestError:  # type: ignore[no-untyped-def]
    doc = copy.deepcopy(straight_road(agents=[{"x": 20.0, "y": 0.0, "vx": 5.0}]))
    mutate(doc)
    with pytest.raises(RequestError) as info:
        DrivingContext.from_request(doc)
    return info.value


@pytest.mark.parametrize(
    ("mutate", "loc"),
    [
        (lambda d: d["ego"]["states"][3].__setitem__(2, float("nan")), ("ego", "states", 3, 2)),
        (
            lambda d: d["agents"][0]["states"][2].__setitem__(1, float("inf")),
            ("agents", 0, "states", 2, 1),
        ),
        (lambda d: d["ego"]["states"].__setitem__(4, [0.0, 1.0, 2.0]), ("ego", "states", 4, 3)),
        (lambda d: d["ego"]["states"][5].__setitem__(0, -2.0), ("ego", "states")),
        (lambda d: d["map"].__setitem__("route", []), ("map", "route")),
        (lambda d: d["agents"][0].__setitem__("type", "truck"), ("agents", 0, "type")),
        (
            lambda d: d["map"]["traffic_lights"].append(
                {"id": "T", "stop_line": [[0, 0], [1, 1]], "state": "blue"}
            ),
            ("map", "traffic_lights", 0, "state"),
        ),
        (lambda d: d["ego"]["states"][-1].__setitem__(0, 0.5), ("ego", "states")),
        (  # every route line degenerate: nothing to plan along (one of two is dropped instead)
            lambda d: [r.update(centerline=[[1.0, 1.0], [1.0, 1.0]]) for r in d["map"]["route"]],
            ("map", "route", 0, "centerline"),
        ),
        # finite but beyond the physical bounds: the geometry would overflow or allocate GBs
        (lambda d: d["ego"]["states"][2].__setitem__(1, 1e300), ("ego", "states", 2, 1)),
        (
            lambda d: d["agents"][0]["states"][0].__setitem__(4, 400.0),
            ("agents", 0, "states", 0, 4),
        ),
        (
            lambda d: d["map"]["static_obstacles"].append(
                {"id": "S", "polygon": [[0, 0], [1, 0], [1, -2e7]]}
            ),
            ("map", "static_obstacles", 0, "polygon", 2, 1),
        ),
        (  # a 2-point route 20 km long: 40 000 resampled points, over the 5 km limit
            lambda d: d["map"]["route"][0].__setitem__("centerline", [[0.0, 0.0], [2e4, 0.0]]),
            ("map", "route", 0, "centerline"),
        ),
    ],
)
def test_bad_input_names_the_field(mutate, loc) -> None:  # type: ignore[no-untyped-def]
    err = _bad(mutate)
    locs = [i.loc[: len(loc)] for i in err.issues]
    assert loc in locs, err
    assert ".".join(str(p) for p in loc) in str(err)


def test_every_bad_field_is_reported_at_once() -> None:
    def mutate(d):  # type: ignore[no-untyped-def]
        d["ego"]["states"][0][1] = float("nan")
        d["options"] = {"num_samples": 3, "return": "everything"}

    err = _bad(mutate)
    locs = {i.loc for i in err.issues}
    assert ("ego", "states", 0, 1) in locs
    assert ("options", "num_samples") in locs and ("options", "return") in locs


def test_non_object_body() -> None:
    with pytest.raises(RequestError, match="must be an object"):
        DrivingContext.from_request([1, 2, 3])  # type: ignore[arg-type]


def test_too_many_route_lines_are_rejected() -> None:
    doc = straight_road(lanes=1)
    doc["map"]["route"] = doc["map"]["route"] * 9
    with pytest.raises(RequestError, match="at most 8 items"):
        DrivingContext.from_request(doc)
