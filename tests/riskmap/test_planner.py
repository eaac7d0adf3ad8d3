"""The planner end to end on plan-v1 requests: behaviours, fallback, answer format, invariance."""

from __future__ import annotations

import copy

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from riskmap.context import DrivingContext
from riskmap.contract import PlanResponse, parse_request
from riskmap.geometry.se2 import wrap_angle
from riskmap.planner import EMERGENCY_DECEL, FALLBACK_DECEL, plan, plan_request
from riskmap.synthetic import LANE_WIDTH, straight_road


def _ego_traj(doc: dict) -> np.ndarray:
    doc = copy.deepcopy(doc)
    doc.setdefault("options", {})["output_frame"] = "ego"
    return np.asarray(plan_request(doc)["trajectory"])


def test_empty_straight_road_keeps_lane_near_the_speed_limit() -> None:
    traj = _ego_traj(straight_road(lanes=2, ego_speed=13.9, speed_limit=13.9))
    assert np.all(np.abs(traj[:, 2]) < 0.3)
    assert np.all(np.abs(traj[:, 4] - 13.9) < 1.0)
    assert np.all(np.abs(traj[:, 3]) < 0.05)


def test_slow_start_accelerates_towards_the_limit() -> None:
    traj = _ego_traj(straight_road(lanes=1, ego_speed=5.0, speed_limit=13.9))
    assert traj[-1, 4] > 8.0 and np.all(np.diff(traj[:, 4]) > -1e-6)


def test_parked_car_in_the_ego_lane_with_a_free_neighbour_changes_lane() -> None:
    doc = straight_road(lanes=2, ego_speed=10.0, obstacles=[(30.0, 0.0, 4.5, 2.0)])
    traj = _ego_traj(doc)
    assert abs(traj[-1, 2] - LANE_WIDTH) < 0.5, traj[-1]
    assert traj[-1, 1] > 25.0  # it keeps going instead of stopping


def test_parked_car_without_a_free_lane_slows_down_behind_it() -> None:
    doc = straight_road(lanes=1, ego_speed=10.0, obstacles=[(25.0, 0.0, 4.5, 2.0)])
    traj = _ego_traj(doc)
    assert traj[-1, 1] + 2.4 < 25.0 - 2.25  # the front stays behind the car's rear


def test_red_light_stops_before_the_line_green_drives_through() -> None:
    red = _ego_traj(straight_road(lanes=1, ego_speed=10.0, lights=[(30.0, "red")]))
    remaining = 30.0 - (red[:, 1] + 2.4)
    assert np.all(remaining >= 0.0)
    # it slows down and can still stop before the line at the end (6 m/s^2 for red)
    assert red[-1, 4] < 10.0 and red[-1, 4] ** 2 / (2 * 6.0) <= remaining[-1]
    green = _ego_traj(straight_road(lanes=1, ego_speed=10.0, lights=[(30.0, "green")]))
    assert green[-1, 1] + 2.4 > 30.0


@pytest.mark.parametrize("gap", [0.15, 0.6, 3.0])
def test_a_slow_ego_at_a_red_line_waits_short_of_it(gap: float) -> None:
    """A stopping ego's replanned stops must not creep it onto a red line cycle after cycle:
    from nearer than the buffer it moves at most STOP_LINE_CREEP_M, from farther it stops at
    least STOP_LINE_BUFFER_M short."""
    from riskmap.measurements import STOP_LINE_BUFFER_M, STOP_LINE_CREEP_M

    line = 2.4 + gap  # the ego's front is at x = 2.4
    traj = _ego_traj(straight_road(lanes=3, ego_lane=1, ego_speed=0.3, lights=[(line, "red")]))
    remaining = line - (traj[:, 1] + 2.4)
    assert remaining.min() >= min(STOP_LINE_BUFFER_M, gap - STOP_LINE_CREEP_M) - 1e-6
    green = _ego_traj(straight_road(lanes=3, ego_lane=1, ego_speed=0.3, lights=[(line, "green")]))
    assert green[-1, 1] + 2.4 > line  # the buffer binds red lines only


def test_slow_lead_vehicle_is_not_hit() -> None:
    doc = straight_road(lanes=1, ego_speed=12.0, agents=[{"x": 18.0, "y": 0.0, "vx": 4.0}])
    traj = _ego_traj(doc)
    lead_x = 18.0 + 4.0 * traj[:, 0]
    gap = lead_x - traj[:, 1] - (2.4 + 2.25)
    assert np.all(gap > 0.5), gap.min()


def test_no_acceptable_sample_gives_a_comfortable_stop() -> None:
    # a wall of obstacles across the road just ahead and a red light: nothing is acceptable
    doc = straight_road(lanes=1, ego_speed=8.0, obstacles=[(7.0, 0.0, 1.0, 12.0)])
    resp = plan_request(doc)
    assert resp["status"] == "fallback" and resp["selected_index"] == -1
    assert any("no acceptable sample" in w for w in resp["warnings"])
    traj = np.asarray(_ego_traj(doc))
    # the wall is nearer than a comfortable stop needs: the fallback brakes as hard as it may
    np.testing.assert_allclose(traj[:5, 5], -EMERGENCY_DECEL, atol=1e-6)
    assert traj[-1, 4] == pytest.approx(0.0, abs=1e-9)
    assert any("braking at 8.0 m/s^2" in w for w in resp["warnings"])


def test_fallback_brakes_harder_only_when_a_hazard_is_nearer_than_a_comfortable_stop() -> None:
    from riskmap.context import DrivingContext
    from riskmap.planner import stopping_decel, stopping_trajectory

    def ctx(agents: list[dict]) -> DrivingContext:
        return DrivingContext.from_request(
            parse_request(straight_road(lanes=1, ego_speed=12.0, agents=agents))
        )

    assert stopping_decel(ctx([])) == FALLBACK_DECEL
    assert stopping_decel(ctx([{"x": 60.0, "y": 0.0, "vx": 0.0}])) == FALLBACK_DECEL
    assert stopping_decel(ctx([{"x": 15.0, "y": 3.5, "vx": 0.0}])) == FALLBACK_DECEL  # next lane
    assert stopping_decel(ctx([{"x": 20.0, "y": 0.0, "vx": 11.0}])) == FALLBACK_DECEL  # moving
    near = ctx([{"x": 15.0, "y": 0.0, "vx": 0.0}])
    decel = stopping_decel(near)
    assert FALLBACK_DECEL < decel <= EMERGENCY_DECEL
    traj = stopping_trajectory(near, decel)
    front = traj[:, 1] + 0.5 * near.ego_size[0]
    rear_of_car = 15.0 - 0.5 * near.agent_sizes[0, 0]
    assert traj[-1, 4] == pytest.approx(0.0, abs=1e-9)
    assert front.max() <= rear_of_car - 0.9  # stops short of it, with the margin


@pytest.mark.parametrize("level", ["trajectory", "summary", "full"])
def test_response_document_matches_the_contract(level: str) -> None:
    doc = straight_road(
        lanes=2,
        ego_speed=9.0,
        origin=(1200.0, 800.0),
        heading=0.4,
        agents=[{"x": 20.0, "y": 3.5, "vx": 8.0}],
        options={"return": level},
    )
    resp = plan_request(doc)
    PlanResponse.model_validate(resp)
    traj = np.asarray(resp["trajectory"])
    assert traj.shape == (30, 6)
    np.testing.assert_allclose(traj[:, 0], np.arange(1, 31) * 0.1)
    # map frame by default: the trajectory starts next to the ego's map position
    assert np.hypot(traj[0, 1] - 1200.0, traj[0, 2] - 800.0) < 1.5
    assert abs(wrap_angle(traj[0, 3] - 0.4)) < 0.1
    if level == "trajectory":
        assert "samples" not in resp
        return
    s = resp["samples"]
    n = s["count"]
    assert len(s["cost"]) == len(s["risk"]) == len(s["valid"]) == n
    assert set(s["components"]) == {
        "reference_lane",
        "static_obstacle",
        "traffic_light",
        "collision",
    }
    i = resp["selected_index"]
    assert s["valid"][i] and s["cost"][i] == min(
        c for c, v in zip(s["cost"], s["valid"], strict=True) if v
    )
    total = sum(np.asarray(v) for v in s["components"].values())
    np.testing.assert_allclose(total, s["risk"], rtol=1e-9)
    if level == "full":
        pts = np.asarray(s["points"])
        assert pts.shape == (n, 30, 2)
        np.testing.assert_allclose(pts[i], traj[:, 1:3])
        assert np.asarray(s["point_risk"]).shape == (n, 30)
    else:
        assert s.get("points") is None


def test_plan_result_is_deterministic() -> None:
    ctx = DrivingContext.from_request(straight_road(lanes=3, ego_lane=1, ego_speed=10.0))
    a, b = plan(ctx), plan(ctx)
    assert a.selected_index == b.selected_index
    np.testing.assert_array_equal(a.costs.cost, b.costs.cost)


@settings(max_examples=12, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    x=st.floats(-9000.0, 9000.0),
    y=st.floats(-9000.0, 9000.0),
    heading=st.floats(-np.pi, np.pi),
    seed=st.integers(0, 2**16),
)
def test_plan_is_invariant_to_the_map_frame(x: float, y: float, heading: float, seed: int) -> None:
    rng = np.random.default_rng(seed)
    agents = [
        {
            "x": float(rng.uniform(8, 40)),
            "y": float(rng.choice([0.0, 3.5])),
            "vx": float(rng.uniform(2, 12)),
        }
        for _ in range(3)
    ]
    obstacles = [(float(rng.uniform(20, 40)), 0.0, 4.5, 2.0)] if rng.random() < 0.5 else []
    kw = {
        "lanes": 2,
        "ego_speed": float(rng.uniform(4, 14)),
        "agents": agents,
        "obstacles": obstacles,
        "lights": [(float(rng.uniform(30, 60)), str(rng.choice(["red", "green"])))],
    }
    base = _ego_traj(straight_road(**kw))
    moved = _ego_traj(straight_road(**kw, origin=(x, y), heading=heading))
    np.testing.assert_allclose(moved[:, 1:3], base[:, 1:3], atol=1e-4)
    np.testing.assert_allclose(moved[:, 3:], base[:, 3:], atol=1e-4)


def test_fallback_facing_against_the_route_stops_in_place() -> None:
    doc = straight_road(lanes=1, ego_speed=8.0, obstacles=[(7.0, 0.0, 1.0, 12.0)])
    line = doc["map"]["route"][0]["centerline"]
    doc["map"]["route"][0]["centerline"] = line[::-1]  # the route runs against the ego
    ctx = DrivingContext.from_request(doc)
    from riskmap.planner import stopping_trajectory

    traj = stopping_trajectory(ctx)
    # no jump onto the (reversed) line: the stop starts at the ego and runs along its heading
    assert np.hypot(traj[0, 1], traj[0, 2]) < 8.0 * 0.1 + 1e-6
    assert np.all(np.abs(traj[:, 2]) < 1e-9) and np.all(np.abs(traj[:, 3]) < 1e-9)
    assert np.all(np.diff(traj[:, 1]) >= 0.0) and traj[-1, 4] == 0.0
    # in the plan (no sample can turn back onto the line) the fallback brakes hard enough to
    # stop short of the wall 7 m ahead, along the ego's heading
    result = plan(ctx)
    assert result.status == "fallback"
    assert result.trajectory[:, 1].max() + 2.4 < 7.0 - 0.5
    assert np.all(np.abs(result.trajectory[:, 3]) < 1e-9)


def test_broken_predictions_fail_loudly() -> None:
    from riskmap.prediction import constant_velocity

    ctx = DrivingContext.from_request(
        straight_road(lanes=1, ego_speed=10.0, agents=[{"x": 15.0, "y": 0.0, "vx": 0.0}])
    )
    for field, value, msg in (
        ("sigma", np.nan, "non-finite"),
        ("sigma", 0.0, "sigma must be"),
        ("rho", 1.0, "rho"),
    ):
        pred = constant_velocity(ctx)
        getattr(pred, field)[0, 0, 10] = value
        with pytest.raises(ValueError, match=msg):
            plan(ctx, pred)


def test_yaw_is_wrapped_in_the_ego_frame_too() -> None:
    radius = 20.0
    ang = np.linspace(-4.0, 2.5, 400)  # a ring that starts well behind the ego
    ring = np.column_stack((radius * np.sin(ang), radius * (1 - np.cos(ang))))
    doc = straight_road(lanes=1, ego_speed=6.0)
    doc["map"]["route"][0]["centerline"] = ring.tolist()
    yaw = _ego_traj(doc)[:, 3]
    assert np.all((yaw >= -np.pi) & (yaw < np.pi))


def _lead_doc(ego_speed: float, gap: float, lead_speed: float, decel: float = 0.0) -> dict:
    """One lane, a 4.5 m lead ``gap`` m (bumper to bumper) ahead at ``lead_speed``, whose
    history brakes at ``decel`` m/s^2 (0: constant speed)."""
    x0 = 2.4 + gap + 2.25
    doc = straight_road(
        lanes=1,
        ego_speed=ego_speed,
        agents=[{"x": x0, "y": 0.0, "vx": lead_speed, "vy": 0.0, "length": 4.5, "width": 1.9}],
    )
    rows = doc["agents"][0]["states"]
    for row in rows:
        t = row[0]
        row[1] = x0 + lead_speed * t - 0.5 * decel * t**2
        row[4] = lead_speed - decel * t
    return doc


def _end_gap_ok(doc: dict, lead_x: float, lead_v: float = 0.0) -> bool:
    """Whether the plan ends where it can stop (at 6 m/s^2, + 1 m) behind a 4.5 m lead centred
    at ``lead_x`` at ``lead_v`` (which could itself brake at 8 m/s^2)."""
    traj = _ego_traj(doc)
    x_end, v_end = traj[-1, 1], traj[-1, 4]
    need = v_end**2 / 12.0 - lead_v**2 / 16.0 + 1.0
    return x_end + 2.4 + need <= lead_x - 2.25 + 1e-6


def test_a_sample_ending_too_close_behind_a_slower_lead_is_excluded() -> None:
    # 14 m/s behind a 5 m/s lead 30 m ahead: holding speed collides only after the horizon
    doc = _lead_doc(14.0, 30.0, 5.0)
    ctx = DrivingContext.from_request(doc)
    res = plan(ctx)
    lat, m = res.lattice, res.measurements
    assert m.too_close is not None
    hold = np.flatnonzero(lat.feasible & (np.abs(lat.v_end - 14.0) < 1.0) & (lat.d_end == 0))
    assert len(hold) and np.all(m.p_col[hold].max(axis=1) < 0.5)  # no collision within 3 s
    assert np.all(m.too_close[hold])
    assert res.exclusions["following_distance"] > 0
    assert _end_gap_ok(doc, 2.4 + 30.0 + 2.25 + 5.0 * 3.0, 5.0)
    # far behind, or standing behind a standing car, nothing is held back
    far = plan(DrivingContext.from_request(_lead_doc(10.0, 150.0, 10.0)))
    assert far.measurements.too_close is not None and not far.measurements.too_close.any()
    queued = plan(DrivingContext.from_request(_lead_doc(0.0, 3.0, 0.0)))
    assert queued.status == "ok" and np.all(queued.trajectory[:, 4] < 0.5)


def test_a_braking_lead_is_followed_to_where_it_stops() -> None:
    # the lead brakes at 3 m/s^2 from 6 m/s: it stops 6 m on, where constant velocity would put
    # it 18 m on; the ego must end where it can stop behind the stopping point
    braking = _lead_doc(10.0, 20.0, 6.0, decel=3.0)
    stop_x = 2.4 + 20.0 + 2.25 + 6.0**2 / (2 * 3.0)
    assert _end_gap_ok(braking, stop_x)
    # with the same prediction and a steady history the ego may end closer
    steady = _lead_doc(10.0, 20.0, 6.0)
    assert not _end_gap_ok(steady, stop_x)


@pytest.mark.parametrize("speed", [0.5, 3.0, 12.0])
def test_fallback_stop_starts_along_the_heading_and_merges_into_the_line(speed: float) -> None:
    """Heading 0.25 rad off its line: the stop's first row turns no more than a car can over
    the distance it moves (it used to take the line's heading at once: a 0.25 rad jump at any
    speed), and a stop long enough to need it ends heading along the line."""
    from riskmap.planner import stopping_trajectory

    doc = straight_road(lanes=1, ego_speed=speed)
    rows = np.asarray(doc["ego"]["states"], dtype=np.float64)
    rows[:, 3] = 0.25
    rows[:, 4:6] = speed * np.array([np.cos(0.25), np.sin(0.25)])
    doc["ego"]["states"] = rows.tolist()
    ctx = DrivingContext.from_request(doc)
    traj = stopping_trajectory(ctx)
    step = float(np.hypot(traj[0, 1], traj[0, 2]))
    assert step == pytest.approx(speed * 0.1, abs=0.05)
    assert abs(traj[0, 3]) <= 0.25 * step + 1e-3  # the ego frame's heading is 0
    assert np.all(np.diff(traj[:, 4]) <= 1e-9) and np.all(np.diff(traj[:, 1]) >= -1e-9)
    if speed >= 12.0:  # 27 m travelled: merged into the line's heading
        assert abs(traj[-1, 3] + 0.25) < 0.05


def test_target_speed_slows_before_and_in_a_curve() -> None:
    """The hand-set target: the limit on the straight, the 2.5 m/s^2 curve speed in a 25 m
    radius turn, and in between never falling faster than 2 m/s^2 of deceleration would."""
    from riskmap.geometry.polyline import ReferenceLine
    from riskmap.planner import CURVE_PREVIEW_DECEL, curve_speed_envelope

    straight = np.column_stack((np.linspace(-10.0, 60.0, 71), np.zeros(71)))
    ang = np.linspace(0.0, np.pi / 2, 40)
    arc = np.column_stack((60.0 + 25.0 * np.sin(ang), 25.0 - 25.0 * np.cos(ang)))
    ref = ReferenceLine.from_points(np.vstack((straight, arc[1:])))
    env = curve_speed_envelope(ref)
    s = np.arange(len(env)) * ref.spacing
    in_turn = (s > 75.0) & (s < 100.0)  # well inside the arc (starts at s = 70)
    np.testing.assert_allclose(env[in_turn], np.sqrt(2.5 * 25.0), rtol=0.08)
    assert env[s < 10.0].min() > 13.9  # far before the turn: the limit binds, not the curve
    v2 = env**2
    assert np.all(np.diff(v2) >= -2.0 * CURVE_PREVIEW_DECEL * ref.spacing - 1e-6)


def test_target_speed_profile_is_one_per_line_and_rises_out_of_a_curve() -> None:
    """The target is a reference drive along the line from the ego's station, the same for
    every sample of the line: a car standing at the end of a curve gets a target that rises
    as the reference leaves it, so standing is not cheaper than moving on (read at each
    sample's own station, a standing sample kept the curve's low target)."""
    from riskmap.lattice import sample_lattice
    from riskmap.planner import target_speeds

    ang = np.linspace(0.0, np.pi / 2, 30)
    arc = np.column_stack((20.0 * np.sin(ang), 20.0 - 20.0 * np.cos(ang)))
    out = np.column_stack((np.full(40, 20.0), np.linspace(20.5, 120.0, 40)))
    doc = straight_road(lanes=1, ego_speed=0.0)
    line = np.vstack((arc, out)) - arc[-3]  # the ego stands near the curve's end
    doc["map"]["route"] = [{"id": "r", "centerline": line.tolist(), "speed_limit": 13.9}]
    for row in doc["ego"]["states"]:
        row[3] = float(np.arctan2(*(arc[-2] - arc[-4])[::-1]))
    ctx = DrivingContext.from_request(doc)
    lat = sample_lattice(ctx, 100)
    vt = target_speeds(ctx, lat)
    assert np.all(vt == vt[:1])  # one profile for all samples of the line
    assert vt[0, -1] > vt[0, 0] + 2.0 and np.all(np.diff(vt[0]) >= -1e-9)
    assert plan(ctx, num_samples=100).trajectory[-1, 4] > 1.0  # it moves on


def test_a_stop_is_planned_in_the_lane_the_ego_is_in() -> None:
    """Stops onto the next lane's line are flagged; stops in the ego's lane are not; half-way
    across both lanes' stops are allowed."""
    from riskmap.lattice import sample_lattice
    from riskmap.planner import lane_change_stops

    def lattice(shift: float) -> object:
        doc = straight_road(lanes=2, ego_speed=8.0)
        for row in doc["ego"]["states"]:
            row[2] += shift
        return sample_lattice(DrivingContext.from_request(parse_request(doc)), 200)

    lat = lattice(0.0)
    flagged = lane_change_stops(lat)
    stops = lat.v[:, -1] < 0.1
    far = np.abs(lat.d[:, 0]) > 0.5 * LANE_WIDTH  # the neighbour lane's line
    assert stops.any() and far.any() and (stops & ~far).any()
    assert np.array_equal(flagged, stops & far)  # exactly the stops into the other lane
    assert not lane_change_stops(lattice(0.5 * LANE_WIDTH)).any()  # half-way: either lane


@pytest.mark.parametrize(
    ("y0", "vy", "lead0", "lead1"),
    [(1.2, 2.0, 16.0, 18.0), (1.0, 1.5, 15.0, 17.0), (0.6, 1.2, 14.0, 16.0)],
)
def test_a_stop_mid_lane_change_ends_along_the_lane(
    y0: float, vy: float, lead0: float, lead1: float
) -> None:
    """Braking into queues in both lanes half-way through a lane change (8 m/s, drifting left
    at 1.2-2 m/s): every stop sample ends along its line, and the plan's stop too (they ended
    0.3-0.7 rad across the road with lateral motion planned in time)."""
    from riskmap.lattice import sample_lattice
    from riskmap.synthetic import _rows

    doc = straight_road(
        lanes=2,
        ego_speed=8.0,
        agents=[
            {"x": lead0, "y": 0.0, "vx": 0.0, "vy": 0.0},
            {"x": lead1, "y": LANE_WIDTH, "vx": 0.0, "vy": 0.0},
        ],
    )
    heading = float(np.arctan2(vy, 8.0))
    doc["ego"]["states"] = _rows(0.0, y0, heading, 8.0, vy, 16, (0.0, 0.0), 0.0)
    ctx = DrivingContext.from_request(parse_request(doc))
    lat = sample_lattice(ctx, 400)
    stops = (lat.v[:, -1] < 0.1) & lat.feasible
    assert stops.any()
    # the road runs along +x of the map: ego-frame yaw + heading is the road-frame heading
    assert np.all(np.abs(wrap_angle(lat.yaw[stops, -1] + heading)) < 1e-6)
    traj = _ego_traj(doc)
    assert traj[-1, 4] < 0.1  # it stops behind the queue
    assert abs(wrap_angle(traj[-1, 3] + heading)) < 0.02, traj[-1]


def _edge_gap(
    traj: np.ndarray, x0: float, y0: float, vx: float, size: tuple[float, float]
) -> float:
    """Least box-to-box gap (m, axis-aligned: the road is straight) between the plan's ego
    (4.8 x 2.0) and an agent moving at vx along +x from (x0, y0), over the plan's steps."""
    ax = x0 + vx * traj[:, 0]
    dx = np.abs(traj[:, 1] - ax) - (2.4 + size[0] / 2)
    dy = np.abs(traj[:, 2] - y0) - (1.0 + size[1] / 2)
    return float(np.min(np.hypot(np.maximum(dx, 0.0), np.maximum(dy, 0.0))))


def test_a_cyclist_is_passed_with_room_or_followed() -> None:
    """A cyclist at the right edge of a one-lane road: the ego never comes within
    VRU_CLEARANCE_M of it; the same-sized agent typed a vehicle is passed closer (the
    clearance is what keeps the ego off)."""
    from riskmap.measurements import VRU_CLEARANCE_M

    gaps = {}
    for kind in ("cyclist", "vehicle"):
        agent = {"x": 8.0, "y": -1.0, "vx": 4.0, "vy": 0.0, "length": 1.8, "width": 0.65}
        doc = straight_road(lanes=1, ego_speed=8.0, agents=[{**agent, "type": kind}])
        gaps[kind] = _edge_gap(_ego_traj(doc), 8.0, -1.0, 4.0, (1.8, 0.65))
    assert gaps["cyclist"] >= VRU_CLEARANCE_M, gaps
    assert gaps["vehicle"] < gaps["cyclist"], gaps
