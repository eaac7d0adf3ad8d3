"""The planner in a kinematic closed loop (riskmap.kinematic): red lights under estimation lag
and noise, standstill at any heading, keeping up with traffic, creep-free stops.

Hand-set cost and constant-velocity prediction (riskmap only); each cycle executes the plan's
first 0.1 s. With position noise the ego executes the plan's commands from its true state
(``execution="tracking"``): moving the vehicle to the plan's absolute first row would move it
by the noise of the position it was told, which no vehicle does.
"""

from __future__ import annotations

import numpy as np
import pytest

from riskmap.kinematic import (
    Estimation,
    ScriptedAgent,
    World,
    initial_history,
    light_schedule,
    run_loop,
    straight_world,
)
from riskmap.measurements import emergency_stop_distance
from riskmap.planner import plan_request

HALF_LENGTH = 2.4  # the ego's front is 2.4 m ahead of its centre (4.8 m long)

ESTIMATIONS = {
    "exact": (Estimation(), "plan"),
    "lag": (Estimation(speed_from_positions=True), "plan"),
    "lag+noise": (
        Estimation(speed_from_positions=True, position_noise=0.1, speed_noise=0.2, seed=5),
        "tracking",
    ),
}


def _red_run(v0: float, dist: float, est: Estimation, execution: str) -> float | None:
    """Speed at which the ego's front crosses a line that turned red when it was ``dist`` m
    ahead (None: it did not cross in 10 s)."""
    x_line = HALF_LENGTH + dist
    world = straight_world(
        lanes=1, speed_limit=16.0, lights=[(x_line, light_schedule([(0, "red")]))]
    )
    crossed: list[float] = []

    def stop(row: np.ndarray) -> bool:
        if row[1] + HALF_LENGTH * np.cos(row[3]) > x_line:
            crossed.append(float(row[4]))
            return True
        return row[4] < 0.01

    run_loop(
        world,
        plan_request,
        initial_history(0.0, 0.0, 0.0, v0),
        steps=100,
        estimation=est,
        execution=execution,
        stop=stop,
    )
    return crossed[0] if crossed else None


@pytest.mark.slow
@pytest.mark.parametrize("mode", list(ESTIMATIONS))
def test_a_red_light_is_never_run_while_a_stop_is_possible(mode: str) -> None:
    """A light turns red at 0-80 m ahead of an ego at 8-15 m/s: wherever an emergency stop
    (8 m/s^2 after a jerk-limited ramp) still fits, with a metre to spare, it stops before the
    line, with a lagging speed estimate and with noisy positions and speeds."""
    est, execution = ESTIMATIONS[mode]
    ran, stoppable = [], 0
    for v0 in (8.0, 11.5, 15.0):
        for dist in np.arange(0.0, 81.0, 10.0):
            if emergency_stop_distance(v0, 0.0) + 1.0 > dist:
                continue
            stoppable += 1
            speed = _red_run(v0, float(dist), est, execution)
            if speed is not None:
                ran.append((v0, float(dist), round(speed, 1)))
    assert stoppable >= 20
    assert not ran, f"ran red lights (speed, distance, crossing speed): {ran}"


def test_braking_under_a_lagging_speed_reaches_the_planned_deceleration() -> None:
    """Speeds differenced from positions (half a step late): once the plans brake, the
    vehicle slows at the rate they ask for within a few cycles (with the former two-row start
    state it slowed at about half of it and ran the light)."""
    world = straight_world(
        lanes=1, speed_limit=16.0, lights=[(HALF_LENGTH + 40.0, light_schedule([(0, "red")]))]
    )
    trace = run_loop(
        world,
        plan_request,
        initial_history(0.0, 0.0, 0.0, 12.0),
        steps=60,
        estimation=Estimation(speed_from_positions=True),
        stop=lambda row: row[4] < 0.5,
    )
    planned = trace.first_accel  # (K,) the answers' row-1 acceleration
    realised = np.diff(trace.v) / 0.1  # (K,) what the vehicle did over that cycle
    braking = np.flatnonzero(planned < -1.0)
    assert len(braking) > 10
    later = braking[3:]  # after a few cycles
    ratio = realised[later] / planned[later]
    assert 0.75 < float(np.median(ratio)) < 1.3, ratio


@pytest.mark.parametrize(("heading_deg", "y0"), [(0.0, 0.0), (45.0, -2.0), (90.0, -5.0)])
def test_from_standstill_at_any_heading_the_ego_joins_its_line(
    heading_deg: float, y0: float
) -> None:
    """Standing at up to 90 degrees from its reference line (with room to turn): the plans move
    the car along its heading into the lane and up to speed, without alternating statuses."""
    world = straight_world(lanes=1, speed_limit=13.9)
    trace = run_loop(
        world, plan_request, initial_history(0.0, y0, np.deg2rad(heading_deg), 0.0), steps=80
    )
    assert set(trace.status) == {"ok"}
    assert abs(trace.xy[-1, 1]) < 0.3 and abs(trace.yaw[-1]) < 0.05
    assert trace.v[-1] > 10.0
    # the first cycles keep the current yaw (no snap to the line's heading)
    assert abs(trace.yaw[1] - np.deg2rad(heading_deg)) < 0.05


def test_a_standing_ego_keeps_its_yaw_and_does_not_alternate() -> None:
    """A red light just ahead of a car standing 0.6 rad off its line: it stays, with its own
    yaw, and every answer is the same kind."""
    world = straight_world(lanes=1, speed_limit=13.9, lights=[(4.0, light_schedule([(0, "red")]))])
    trace = run_loop(world, plan_request, initial_history(0.0, -0.5, 0.6, 0.0), steps=30)
    assert len(set(trace.status)) == 1
    assert np.allclose(trace.yaw, 0.6, atol=1e-6) and np.allclose(trace.xy[:, 0], 0.0, atol=0.05)


def test_a_stop_mid_left_turn_completes_the_turn_when_the_junction_clears() -> None:
    """Stopped inside a junction, 0.8 rad off the exit lane, crossing traffic until t = 3 s:
    afterwards the ego turns into the exit lane and drives on."""
    exit_lane = np.stack((np.full(40, 12.0), np.linspace(2.0, 90.0, 40)), axis=-1)

    def crossing(t: float) -> tuple[float, float, float, float, float]:
        return (30.0 - 10.0 * (t + 1.5), 6.0, np.pi, -10.0, 0.0)

    world = World(
        route=[{"id": "exit", "centerline": exit_lane.tolist(), "speed_limit": 10.0}],
        agents=[ScriptedAgent("crossing", crossing)],
    )
    trace = run_loop(
        world, plan_request, initial_history(8.0, 3.0, np.pi / 2 - 0.8, 0.0), steps=100
    )
    assert trace.xy[-1, 1] > 30.0  # well up the exit lane
    assert abs(trace.xy[-1, 0] - 12.0) < 0.5 and abs(trace.yaw[-1] - np.pi / 2) < 0.05
    switches = sum(a != b for a, b in zip(trace.status, trace.status[1:], strict=False))
    assert switches <= 2  # waiting for the crossing car, then going


def test_from_a_stop_on_a_free_lane_80_percent_of_the_limit_within_8_s() -> None:
    world = straight_world(
        lanes=1, speed_limit=13.9, lights=[(6.0, light_schedule([(0, "red"), (2.0, "green")]))]
    )
    trace = run_loop(world, plan_request, initial_history(0.0, 0.0, 0.0, 0.0), steps=110)
    assert trace.v[20] < 0.05  # waits while red
    green = trace.t >= 2.0
    reached = trace.t[green & (trace.v >= 0.8 * 13.9)]
    assert len(reached) and reached[0] - 2.0 <= 8.0


def test_following_a_lead_at_its_speed() -> None:
    lead = ScriptedAgent("lead", lambda t: (32.4 + 8.0 * t, 0.0, 0.0, 8.0, 0.0))
    trace = run_loop(
        straight_world(lanes=1, speed_limit=13.9, agents=[lead]),
        plan_request,
        initial_history(0.0, 0.0, 0.0, 12.0),
        steps=200,
    )
    gap = 32.4 + 8.0 * trace.t - trace.xy[:, 0] - (2.4 + 2.25)
    assert abs(trace.v[-1] - 8.0) < 0.5 and gap.min() > 2.0


@pytest.mark.parametrize(("lanes", "car_y"), [(2, 0.0), (1, -1.9)])
def test_passing_a_parked_car(lanes: int, car_y: float) -> None:
    """A parked car in the ego's lane (2 lanes: change lanes) or at the kerb (1 lane: shift
    within it): passed without stopping."""
    world = straight_world(lanes=lanes, speed_limit=13.9, obstacles=[(40.0, car_y, 4.5, 1.8)])
    trace = run_loop(world, plan_request, initial_history(0.0, 0.0, 0.0, 10.0), steps=100)
    assert trace.xy[-1, 0] > 100.0 and trace.v.min() > 5.0


@pytest.mark.parametrize("what", ["standing car", "red light"])
def test_stops_are_creep_free(what: str) -> None:
    """After stopping behind a standing car or at a red line the ego stays put (it used to
    creep on at a decaying speed, one freshly replanned stop per cycle), with room to spare."""
    if what == "standing car":
        car = ScriptedAgent("standing", lambda t: (40.0, 0.0, 0.0, 0.0, 0.0))
        world = straight_world(lanes=1, speed_limit=13.9, agents=[car])
        limit = 40.0 - 2.25 - 2.0  # 2 m behind its rear bumper
    else:
        world = straight_world(
            lanes=1, speed_limit=13.9, lights=[(40.0, light_schedule([(0, "red")]))]
        )
        limit = 40.0
    trace = run_loop(world, plan_request, initial_history(0.0, 0.0, 0.0, 10.0), steps=150)
    front = trace.xy[:, 0] + HALF_LENGTH
    assert front.max() <= limit + 0.05
    assert abs(trace.xy[-1, 0] - trace.xy[-50, 0]) < 0.02  # still for the last 5 s
    # the fitted speed of a car at rest carries mm/s of residue that the quick stop halves each
    # cycle: the position (above) is the creep criterion, the speed only a bound on it
    assert trace.v[-1] < 0.01
