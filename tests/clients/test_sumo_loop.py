"""The SUMO closed loop (``clients.sumo_loop``): its geometry and bookkeeping without SUMO, and
one 20 s closed-loop episode through a real service on loopback (hand-set cost) beside SUMO's
own driver on the same episode."""

from __future__ import annotations

import importlib.util
import json
import math
import subprocess
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from clients import sumo_loop as sl
from riskmap.scene import Lane
from tests.service.service_helpers import launch, stop, wait_ready

SUMO_MISSING = [
    m for m in ("libsumo", "traci", "sumo", "sumolib") if importlib.util.find_spec(m) is None
]
# a test-split network whose ego drives through a green light within 20 s (with either driver)
EPISODE_SEED = 59


# ---------------------------------------------------------------------------------------------
# Without SUMO
# ---------------------------------------------------------------------------------------------
def test_episode_seeds_are_test_split_networks() -> None:
    assert sl.episode_seeds(0, 4) == [9, 19, 29, 39]
    assert sl.episode_seeds(9, 2) == [9, 19]
    assert sl.episode_seeds(10, 2) == [19, 29]
    assert all(s % 10 == 9 for s in sl.episode_seeds(123, 50))


def test_yaw_to_compass_inverts_sumo_angles() -> None:
    from riskmap.sim.conversion import compass_to_yaw

    for yaw in np.linspace(-3.1, 3.1, 13):
        back = float(compass_to_yaw(np.array(sl.yaw_to_compass(float(yaw)))))
        assert math.isclose(math.remainder(back - yaw, 2 * math.pi), 0.0, abs_tol=1e-9)
    assert sl.yaw_to_compass(math.pi / 2) == 0.0  # north
    assert sl.yaw_to_compass(0.0) == 90.0  # east


def test_segment_crossings_forward_only() -> None:
    # a stop line across a lane heading +x at x = 10: [left end, right end]
    a = np.array([[10.0, 1.6], [10.0, 5.0]])
    b = np.array([[10.0, -1.6], [10.0, 1.8]])
    hit, fwd = sl.segment_crossings(np.array([9.5, 0.0]), np.array([10.5, 0.0]), a, b)
    assert hit.tolist() == [True, False] and fwd[0] > 0
    hit, fwd = sl.segment_crossings(np.array([10.5, 0.0]), np.array([9.5, 0.0]), a, b)
    assert hit[0] and fwd[0] < 0  # backwards
    hit, _ = sl.segment_crossings(np.array([8.0, 0.0]), np.array([9.9, 0.0]), a, b)
    assert not hit.any()  # short of the line


def _grid_lanes() -> dict[str, Lane]:
    """Two edges A (2 lanes) -> junction -> B, and A's left lane also turning into C."""
    lanes = [
        Lane("A_0", np.array([[0.0, 0.0], [50.0, 0.0]]), [":J_0_0"]),
        Lane("A_1", np.array([[0.0, 3.2], [50.0, 3.2]]), [":J_1_0"], right_id="A_0"),
        Lane(":J_0_0", np.array([[50.0, 0.0], [60.0, 0.0]]), ["B_0"]),
        Lane(":J_1_0", np.array([[50.0, 3.2], [55.0, 8.0], [56.0, 20.0]]), ["C_0"]),
        Lane("B_0", np.array([[60.0, 0.0], [160.0, 0.0]]), []),
        Lane("C_0", np.array([[56.0, 20.0], [56.0, 120.0]]), []),
    ]
    return {ln.id: ln for ln in lanes}


def test_lane_chain_and_route_lanes_follow_the_route() -> None:
    lanes = _grid_lanes()
    # the ego in the left lane, which turns away: the chain switches to the lane that goes on
    assert sl.lane_chain(lanes, ["A", "B"], "A_1") == ["A_0", ":J_0_0", "B_0"]
    assert sl.lane_chain(lanes, ["A", "C"], "A_1") == ["A_1", ":J_1_0", "C_0"]
    rl = sl.RouteLanes.build(lanes, ["A", "B"])
    assert rl.following == {"A_0", ":J_0_0", "B_0"}
    assert rl.diverging == {"A_1": "A"}
    chain = sl.RouteChain.build(lanes, ["A_0", ":J_0_0", "B_0"])
    assert math.isclose(chain.length, 160.0)
    assert np.allclose(chain.lane_end, [50.0, 60.0, 160.0])
    s, d = chain.locate(np.array([30.0, 1.0]), near=25.0)
    assert math.isclose(s, 30.0) and math.isclose(d, 1.0)
    assert np.allclose(chain.points_at(np.array([55.0, 500.0])), [[55.0, 0.0], [160.0, 0.0]])
    # every lane of the route's edges is on the route (the progress check): A_1, 3.2 m over
    assert math.isclose(rl.distance(np.array([20.0, 3.5])), 0.3)
    assert math.isclose(rl.distance(np.array([100.0, -1.5])), 1.5)  # beside B_0
    assert rl.distance(np.array([56.0, 60.0])) > 4.0  # on C_0, which the route does not take


def test_tracker_boxes_from_front_bumpers() -> None:
    tr = sl.Tracker(frames=8, capacity=2)
    for k in range(6):  # a 4 m car driving east at 10 m/s, front bumper at x = k
        recs = {"car": (float(k), 0.0, 90.0, 10.0)}
        if k >= 3:
            recs["ped"] = (5.0, 5.0 + 0.1 * k, 0.0, 1.0)
        if k == 5:
            recs["bus"] = (0.0, -10.0, 90.0, 0.0)  # a third object: the tracker grows
        tr.push(recs, lambda oid: (4.0, 1.8, 0, "car") if oid != "ped" else (0.4, 0.6, 1, "p"))
    assert set(tr.slot) == {"car", "ped", "bus"}
    slots = np.array([tr.slot["car"], tr.slot["ped"]])
    states, valid = tr.boxes(slots, 4)
    assert valid[0].all() and valid[1, -3:].all() and not valid[1, 0]
    # centre 2 m behind the front, heading east, SUMO's speed along it
    assert np.allclose(states[0, -1], [3.0, 0.0, 0.0, 10.0, 0.0], atol=1e-9)
    assert np.allclose(states[1, -1, 2], math.pi / 2)
    # a jump beyond JUMP_M restarts the track; a missing frame does too
    tr.push({"car": (100.0, 0.0, 90.0, 10.0)}, lambda oid: (4.0, 1.8, 0, "car"))
    s = tr.slot["car"]
    assert tr.valid[s].sum() == 1
    assert "ped" in tr.slot and not tr.valid[tr.slot["ped"], -1]
    empty, ok = tr.boxes(np.zeros(0, dtype=np.int64), 4)
    assert empty.shape == (0, 4, 5) and ok.shape == (0, 4)


def _fake(seed: int, **kw: Any) -> dict[str, Any]:
    r = sl.EpisodeResult(seed=seed, driver="service", steps=200, steps_planned=200).as_dict()
    r.update(ran_all_steps=True, goal_m=50.0, latencies_ms=[10.0, 20.0], **kw)
    return r


def test_summarize_and_progress_ratio() -> None:
    results = [
        _fake(9, progress_m=40.0, route_completion=0.8, collision=True, collisions_sumo=1),
        _fake(19, progress_m=60.0, route_completion=1.0, route_completed=True),
        {"seed": 29, "driver": "service", "error": "EpisodeSetupError: no car"},
    ]
    reference = [_fake(9, progress_m=50.0), _fake(19, progress_m=50.0)]
    s = sl.summarize(results)
    assert s["episodes"] == 2 and s["errors"] == 1
    assert s["collision_episodes_pct"] == 50.0 and s["sumo_collision_episodes_pct"] == 50.0
    assert s["route_completed_pct"] == 50.0 and math.isclose(s["route_completion_mean"], 0.9)
    assert s["latency_ms_p50"] == 15.0
    ratio = sl.progress_ratio(results, reference)
    assert ratio["episodes"] == 2 and math.isclose(ratio["progress_vs_reference_pct"], 100.0)
    assert math.isclose(ratio["median_episode_pct"], 100.0)
    assert sl.TABLE_HEADER.split()[0] == "driver"
    assert sl.table_row("x", s, ratio).startswith("x")


# ---------------------------------------------------------------------------------------------
# With SUMO and a real service
# ---------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def handset_service(tmp_path_factory: pytest.TempPathFactory) -> Iterator[str]:
    """A real service on loopback with the hand-set cost (an empty model folder) and a budget
    that a busy machine cannot overrun (plans never degraded by time)."""
    empty = tmp_path_factory.mktemp("no-model")
    log = tmp_path_factory.mktemp("sumo-loop-server") / "server.log"
    proc: subprocess.Popen[bytes]
    proc, port = launch(
        {
            "RISKMAP_MODEL": "handset",  # fail closed: the hand-set model only by name
            "RISKMAP_MODEL_DIR": str(empty),
            "RISKMAP_BUDGET_MS": "10000",
            "RISKMAP_WARMUP_RUNS": "1",
        },
        log,
    )
    url = f"http://127.0.0.1:{port}"
    try:
        wait_ready(proc, url, log, timeout=90.0)
        yield url
    finally:
        stop(proc)


@pytest.mark.slow
@pytest.mark.skipif(bool(SUMO_MISSING), reason=f"SUMO is not importable: {SUMO_MISSING}")
def test_closed_loop_episode_through_the_service(handset_service: str, tmp_path: Path) -> None:
    out = tmp_path / "closed_loop.json"
    argv = ["--url", handset_service, "--seeds", str(EPISODE_SEED), "--duration", "20"]
    argv += ["--samples", "100", "--reference", "--json", str(out)]
    assert sl.main(argv) == 0
    doc = json.loads(out.read_text())
    (ep,) = doc["episodes"]
    (ref,) = doc["reference"]["episodes"]
    assert "error" not in ep, ep.get("error")
    assert "error" not in ref, ref.get("error")
    assert ep["driver"] == "service" and ref["driver"] == "sumo"
    assert ep["ego_id"] == ref["ego_id"]  # the same ego, chosen before anyone drives
    for r in (ep, ref):
        assert set(sl.EPISODE_KEYS) <= set(r)
        assert r["steps"] == r["steps_planned"] == 200 and r["ran_all_steps"]
        assert r["progress_m"] > 20.0  # it drove along its route
    # every metric of the service episode is there and finite
    for key in sl.EPISODE_KEYS:
        value = ep[key]
        if key in ("first_collision_s", "recording", "record_ms_p50") and value is None:
            continue  # no collision; not recorded
        if key in ("statuses", "fallback_reasons"):
            assert all(isinstance(v, int) for v in value.values()), key
        elif isinstance(value, bool | str | dict | list):
            continue
        else:
            assert isinstance(value, int | float) and math.isfinite(value), key
    assert sum(ep["statuses"].values()) == 200 and ep["plan_errors"] == 0
    assert len(ep["latencies_ms"]) == 200 and ep["latency_ms_p99"] >= ep["latency_ms_p50"] > 0
    assert doc["progress_vs_reference"]["episodes"] == 1
    assert doc["summary"]["episodes"] == 1


@pytest.mark.skipif(bool(SUMO_MISSING), reason=f"SUMO is not importable: {SUMO_MISSING}")
def test_checks_catch_a_blind_driver(tmp_path: Path) -> None:
    """A driver blind to lights and traffic (8 m/s along the route) runs red lights and hits
    the queue in front of it: the checks must see both, and draw them, and SUMO's own driver
    neither."""
    draw = str(tmp_path / "failures")
    blind, sumo = sl.run_episodes(
        [
            sl.EpisodeConfig(seed=79, driver="blind", duration_s=20.0, draw_failures=draw),
            sl.EpisodeConfig(seed=79, driver="sumo", duration_s=20.0, draw_failures=draw),
        ]
    )
    assert "error" not in blind and "error" not in sumo
    assert blind["ego_id"] == sumo["ego_id"]
    assert blind["red_light_violations"] >= 1
    assert {e[2] for e in blind["light_events"]} == {"red"}
    assert blind["collision"] and blind["collisions_sumo"] >= 1 and blind["collision_steps_box"]
    assert math.isclose(blind["progress_m"], 8.0 * 20.0, rel_tol=0.02)
    assert sumo["red_light_violations"] == 0 and not sumo["collision"]
    assert sumo["steps"] == 200 and sumo["mean_abs_jerk"] > 0
    drawn = sorted(Path(p).name for p in blind["failure_drawings"])
    assert drawn == [
        "generated-00079-blind-exact-collision.png",
        "generated-00079-blind-exact-red-light.png",
    ]
    assert all(Path(p).read_bytes()[:4] == b"\x89PNG" for p in blind["failure_drawings"])
    assert sumo["failure_drawings"] == []


@pytest.mark.slow
@pytest.mark.skipif(bool(SUMO_MISSING), reason=f"SUMO is not importable: {SUMO_MISSING}")
def test_braking_into_a_queue_mid_lane_change_leaves_no_rear_in_the_next_lane(
    handset_service: str,
) -> None:
    """``grid`` seed 9 under lag: the ego changes lanes at 8 m/s and must brake into a queue.
    Its stops used to end 0.2-0.3 rad across the lane line (lateral motion planned in time),
    and a car from behind in the next lane hit the ego's rear at 13.7 s."""
    cfg = sl.EpisodeConfig(
        seed=9,
        kind="grid",
        driver="service",
        url=handset_service,
        duration_s=16.0,
        speed_from_positions=True,
        position_noise_m=0.1,
        speed_noise_mps=0.2,
    )
    (ep,) = sl.run_episodes([cfg])
    assert "error" not in ep, ep.get("error")
    assert ep["ran_all_steps"] and ep["progress_m"] > 30.0
    assert not ep["collision"], ep["collision_events"]
