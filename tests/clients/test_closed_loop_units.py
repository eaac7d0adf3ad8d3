"""The closed loop's parts that need no simulation: what the planner is told (estimation), how a
plan is executed (relative poses), the route targets, the free-path rule of the standstill
metric, the report's new columns and the bench's goals."""

from __future__ import annotations

import math
from collections import Counter
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import numpy as np
import pytest

from clients.closed_loop.checks import STUCK_STEPS, _CheckMixin, corridor_boxes
from clients.closed_loop.config import STUCK_S, EpisodeConfig, EpisodeResult
from clients.closed_loop.drivers import Order, relative_pose, tracking_step
from clients.closed_loop.estimation import LAG, EgoEstimator, Estimation
from clients.closed_loop.failures import rerun_command
from clients.closed_loop.report import summarize, table_row
from clients.closed_loop.route import RouteChain
from clients.closed_loop.routes import (
    RouteDraw,
    RouteTarget,
    route_target,
    route_tier,
)
from clients.closed_loop.tracker import Tracker
from riskmap.contract import DT
from riskmap.kinematic import MAX_CURVATURE
from riskmap.scene import Lane


# ---------------------------------------------------------------------------------------------
# Estimation
# ---------------------------------------------------------------------------------------------
def _straight(v0: float, a: float, n: int, t0: float = 0.0) -> np.ndarray:
    """(n, 5) box states along +x: speed v0 + a t from time t0, position of that motion."""
    t = t0 + DT * np.arange(n)
    x = v0 * t + 0.5 * a * t**2
    v = v0 + a * t
    return np.stack([x, np.zeros(n), np.zeros(n), v, np.zeros(n)], axis=1)


def test_speed_from_positions_lags_half_a_step() -> None:
    truth = _straight(12.0, -3.0, 40)
    est = EgoEstimator(Estimation(speed_from_positions=True), 0, truth[:16])
    for k in range(16, 40):
        est.push(truth[k])
    rows = est.rows  # the last 16 steps, 24..39
    t = DT * np.arange(24, 40)
    # the mean velocity over the last step = the true velocity half a step earlier
    assert np.allclose(rows[:, 3], 12.0 - 3.0 * (t - 0.5 * DT), atol=1e-9)
    assert np.allclose(rows[:, 3] - truth[24:, 3], 1.5 * DT, atol=1e-9)  # braking: too fast
    assert np.allclose(rows[:, :3], truth[24:, :3])  # positions and yaw as they were
    # at constant speed the differenced speed is the speed itself
    flat = _straight(8.0, 0.0, 20)
    est = EgoEstimator(Estimation(speed_from_positions=True), 0, flat[:16])
    assert np.allclose(est.push(flat[16])[:, 3], 8.0)
    # the exact estimate is the truth
    exact = EgoEstimator(Estimation(), 0, truth[:16])
    assert np.array_equal(exact.push(truth[16]), truth[1:17])


def test_position_and_speed_noise_have_the_asked_std_and_are_seeded() -> None:
    truth = _straight(10.0, 0.0, 3016)
    est = EgoEstimator(Estimation(False, 0.1, 0.2), 5, truth[:16])
    pos_err, spd_err = [], []
    prev_rows = est.rows
    for k in range(16, 3016):
        rows = est.push(truth[k])
        assert np.array_equal(rows[:-1], prev_rows[1:])  # a logged estimate never changes
        prev_rows = rows
        pos_err.append(rows[-1, :2] - truth[k, :2])
        spd_err.append(np.hypot(rows[-1, 3], rows[-1, 4]) - 10.0)
    pos = np.asarray(pos_err)
    spd = np.asarray(spd_err)
    assert abs(pos.std(axis=0) - 0.1).max() < 0.01 and abs(pos.mean(axis=0)).max() < 0.01
    assert abs(spd.std() - 0.2) < 0.015 and abs(spd.mean()) < 0.015
    assert np.allclose(np.asarray(prev_rows)[:, 2], 0.0)  # yaw untouched
    # same seed, same noise; another seed, other noise
    again = EgoEstimator(Estimation(False, 0.1, 0.2), 5, truth[:16])
    other = EgoEstimator(Estimation(False, 0.1, 0.2), 6, truth[:16])
    assert np.array_equal(again.rows, EgoEstimator(Estimation(False, 0.1, 0.2), 5, truth[:16]).rows)
    assert not np.allclose(again.rows[:, :2], other.rows[:, :2])
    assert Estimation(True, 0.1, 0.2) == LAG and not LAG.exact and Estimation().exact


def test_lag_options_of_the_config() -> None:
    cfg = EpisodeConfig(seed=3, kind="turns", speed_from_positions=True, position_noise_m=0.1)
    assert cfg.lagged and not EpisodeConfig(seed=3).lagged
    assert cfg.estimation == {
        "speed_from_positions": True,
        "position_noise_m": 0.1,
        "speed_noise_mps": 0.0,
    }
    cmd = rerun_command(cfg)
    assert "--kind turns --seeds 3" in cmd and "--speed-from-positions" in cmd
    assert "--position-noise 0.1" in cmd and "--speed-noise" not in cmd
    for bad in ({"kind": "moon"}, {"position_noise_m": -1.0}, {"speed_noise_mps": 9.0}):
        try:
            EpisodeConfig(seed=0, **bad)
        except ValueError:
            continue
        raise AssertionError(f"accepted {bad}")


# ---------------------------------------------------------------------------------------------
# Execution of a plan
# ---------------------------------------------------------------------------------------------
def test_relative_pose_moves_the_plan_to_the_true_pose() -> None:
    # the planner was told (10, 0) heading +x; the row is 1 m ahead and turned by 0.1 rad
    row = np.array([11.0, 0.0, 0.1])
    told = np.array([10.0, 0.0, 0.0])
    assert relative_pose(row, told, told) == (11.0, 0.0, 0.1)  # told the truth: the row itself
    assert relative_pose(row, None, np.array([0.0, 0.0, 1.0])) == (11.0, 0.0, 0.1)
    # the truth is (0, 5) heading +y: 1 m ahead along +y, the same turn
    x, y, yaw = relative_pose(row, told, np.array([0.0, 5.0, math.pi / 2]))
    assert math.isclose(x, 0.0, abs_tol=1e-12) and math.isclose(y, 6.0)
    assert math.isclose(yaw, math.pi / 2 + 0.1)


# ---------------------------------------------------------------------------------------------
# Routes
# ---------------------------------------------------------------------------------------------
def test_route_targets_cycle_through_every_combination() -> None:
    targets = [route_target(o) for o in range(15)]
    # every turn with every signal count in 15 ordinals: left and right twice, straight once
    counts = Counter((t.turn, t.signals) for t in targets)
    assert counts == {
        (turn, n): 1 if turn == "straight" else 2
        for turn in ("left", "right", "straight")
        for n in (1, 2, 3)
    }
    turns = [t.turn for t in targets]
    assert turns.count("left") == 6 and turns.count("right") == 6 and turns.count("straight") == 3
    assert sorted({t.signals for t in targets}) == [1, 2, 3]
    assert route_target(15) == route_target(0)


def test_route_tier_orders_what_matters() -> None:
    crossing = {"node": "J", "junction": True, "signalised": True, "turn": "left"}
    ok = RouteDraw(["a", "b"], 450.0, [crossing])
    target = RouteTarget("left", 1)
    assert route_tier(ok, target) == 0
    assert route_tier(RouteDraw(["a", "b"], 450.0, [crossing], lane_ok=False), target) == 1
    assert route_tier(ok, RouteTarget("left", 2)) == 2
    assert route_tier(RouteDraw(["a", "b"], 800.0, [crossing]), target) == 4
    assert route_tier(ok, RouteTarget("right", 1)) == 8
    unsignalised = RouteDraw(["a", "b"], 450.0, [{**crossing, "signalised": False}])
    assert route_tier(unsignalised, target) >= 32
    assert ok.first_turn == "left" and ok.turns == ["left"] and ok.signals == ok.junctions == 1


# ---------------------------------------------------------------------------------------------
# The free-path rule of the standstill metric
# ---------------------------------------------------------------------------------------------
class _Scene(_CheckMixin):
    """The state the free-path rule reads, on a straight 200 m route along +x (no lights)."""

    def __init__(self) -> None:
        lane = Lane("E_0", np.array([[0.0, 0.0], [200.0, 0.0]]), [])
        self.chain = RouteChain.build({"E_0": lane}, ["E_0"])
        self.ego = "ego"
        self.ego_size = np.array([4.6, 1.8])
        self.s_near = 50.0  # the ego's centre at x = 50
        self.off_route = False
        self.parked_obs: list[tuple[str, np.ndarray]] = []
        self.tracker = Tracker(frames=4, capacity=8)
        self.signal_of_lane: dict[str, Any] = {}
        self.route_signals: list[Any] = []
        self.edge_end = {"E": 200.0}
        self.ls = SimpleNamespace(vehicle=SimpleNamespace(getLaneID=lambda vid: "E_0"))
        self.result = EpisodeResult(seed=0, driver="halt")
        self.stuck_steps = 0

    def agents(self, recs: dict[str, tuple[float, float, float, float]]) -> None:
        """One tracker frame: id -> (front x, front y, compass angle, speed)."""
        self.tracker.push({"ego": (52.3, 0.0, 90.0, 0.0), **recs}, lambda oid: (4.6, 1.8, 0, "car"))


def test_free_path_rule() -> None:
    ego = np.array([50.0, 0.0, 0.0, 0.0, 0.0])
    s = _Scene()
    s.agents({})
    assert s._path_free(ego)
    s.agents({"ahead": (70.0, 0.0, 90.0, 0.0)})  # standing 15 m ahead in the corridor
    assert not s._path_free(ego)
    s.agents({"beside": (70.0, 4.0, 90.0, 0.0)})  # in the next lane
    assert s._path_free(ego)
    s.agents({"behind": (44.0, 0.0, 90.0, 8.0)})  # closing in from behind: the ego blocks it
    assert s._path_free(ego)
    # crossing towards the corridor at 10 m/s from 15 m to its side: there within 3 s
    s.agents({"crossing": (62.0, -15.0, 0.0, 10.0)})
    assert not s._path_free(ego)
    s.agents({"far": (62.0, -60.0, 0.0, 10.0)})  # 60 m away: not within 3 s
    assert s._path_free(ego)
    s.agents({})
    s.parked_obs = [("parked0", np.array([65.0, 0.5, 0.0, 4.6, 1.8]))]
    assert not s._path_free(ego)
    s.parked_obs = []
    s.off_route = True
    assert not s._path_free(ego)
    s.off_route = False
    s.s_near = 196.0  # the route ends at the bumper
    assert not s._path_free(ego)


def test_standstill_stretches() -> None:
    s = _Scene()
    s.agents({})
    ego = np.array([50.0, 0.0, 0.0, 0.0, 0.0])
    crossed = [s._standstill(DT * (k + 1), ego, 0.0) for k in range(STUCK_STEPS + 5)]
    assert crossed.index(True) == STUCK_STEPS and sum(crossed) == 1  # once, just past 10 s
    assert s.result.stuck and math.isclose(s.result.stuck_longest_s, STUCK_S + 0.5)
    s._standstill(2.0, ego, 1.0)  # moving: the stretch ends
    assert s.result.stuck_events == [[0.0, STUCK_S + 0.5, 50.0, 0.0]]
    for k in range(30):
        s._standstill(3.0 + DT * k, ego, 0.1)  # slower than 0.2 m/s is standing still
    assert math.isclose(s.result.standstill_free_s, STUCK_S + 0.5 + 3.0)
    assert len(s.result.stuck_events) == 1  # 3 s is no event


def test_corridor_boxes_cover_the_route_ahead() -> None:
    s = _Scene()
    boxes = corridor_boxes(s.chain, 52.3, 77.3, 2.8)
    assert boxes.shape == (10, 5)
    assert boxes[0, 0] - 0.5 * boxes[0, 3] < 52.3 + 0.2 and boxes[-1, 0] + 0.5 * boxes[-1, 3] > 77.0
    assert np.allclose(boxes[:, [1, 2]], 0.0) and np.allclose(boxes[:, 4], 2.8)


# ---------------------------------------------------------------------------------------------
# Report and bench
# ---------------------------------------------------------------------------------------------
def _episode(seed: int, **kw: Any) -> dict[str, Any]:
    r = EpisodeResult(seed=seed, driver="service", steps=400, steps_planned=400).as_dict()
    r.update(ran_all_steps=True, goal_m=450.0, route_m=450.0, latencies_ms=[10.0], **kw)
    return r


def test_summary_counts_stuck_episodes_and_the_route_mix() -> None:
    eps = [
        _episode(0, stuck=True, stuck_longest_s=12.5, route_turns=["left"], route_signals=1),
        _episode(1, stuck_longest_s=4.0, route_turns=["right", "left"], route_signals=2),
        _episode(2, route_tier=2, route_turns=["left"], route_signals=2),
    ]
    s = summarize(eps)
    assert s["stuck_episodes"] == 1 and s["stuck_longest_s"] == 12.5
    assert s["first_turns"] == {"left": 2, "right": 1} and s["signals"] == {"1": 1, "2": 2}
    assert math.isclose(s["route_tier0_pct"], 200.0 / 3)
    assert " 1  12.5" in table_row("x", s)


def _bench() -> Any:
    from bench import closed_loop  # the script (bench/ is a namespace package of the repo root)

    return closed_loop


def test_bench_goals_and_sections(tmp_path: Path) -> None:
    bench = _bench()
    good = {"red_light_violations": 0, "collision_episodes_pct": 3.0, "stuck_episodes": 0}
    g = bench.goals(good, {"progress_vs_reference_pct": 90.0})
    assert all(v["met"] for v in g.values())
    bad = {"red_light_violations": 1, "collision_episodes_pct": 3.4, "stuck_episodes": 2}
    g = bench.goals(bad, {"progress_vs_reference_pct": 89.9})
    assert not any(v["met"] for v in g.values())
    assert not bench.goals(good, None)["progress >= 90 % of SUMO's driver"]["met"]
    eps = [_episode(0), _episode(1)]
    run = {"summary": summarize(eps), "progress_vs_sumo": {"progress_vs_reference_pct": 95.0}}
    run["goals"] = bench.goals(run["summary"], run["progress_vs_sumo"])
    block = {"seeds": [0, 1], "sumo": {"summary": summarize(eps)}, "runs": {"learned, lag": run}}
    doc = {"kinds": {"turns": block}}
    table = bench.acceptance_table(doc)
    assert table.splitlines()[1].split() == ["turns", "lag", "MET", "MET", "MET", "MET"]
    assert "learned, lag" in bench.kind_table(block)
    doc_md = tmp_path / "closed_loop.md"
    doc_md.write_text(f"# t\n\n{bench.BEGIN}\nold\n{bench.END}\ntail\n")
    bench.write_doc(doc_md, f"{bench.BEGIN}\nnew\n{bench.END}")
    assert doc_md.read_text() == f"# t\n\n{bench.BEGIN}\nnew\n{bench.END}\ntail\n"


def test_tracking_executes_the_plans_change_from_the_true_state() -> None:
    """Told a speed 0.5 m/s too high and a pose 0.3 m off, the ego still brakes by the plan's
    step (-0.6 m/s) from its true 10 m/s and turns at the plan's curvature for the distance it
    travels, never by the error; a plan that turns without moving does not turn it."""
    origin = np.array([0.3, 0.0, 0.0])  # where the estimate put it
    row = np.array([0.1, 1.35, 0.0, 0.02, 9.9, -6.0])  # the plan's first row (from 10.5 m/s)
    order = Order(row, origin, speed_step=-0.6)
    x, y, yaw, v = tracking_step(order, np.array([0.0, 0.0, 0.0, 10.0, 0.0]))
    assert v == pytest.approx(9.4)
    assert yaw == pytest.approx(0.02 * 0.97 / 1.05)  # 0.02 rad per 1.05 m of the plan, 0.97 m
    assert x == pytest.approx(0.97, abs=1e-3) and abs(y) < 0.02  # 0.1 s at 9.7 m/s
    # a first row that turns 0.28 rad over 4 cm (beyond any car's steering) at creeping speed
    turn = Order(np.array([0.1, 0.34, 0.0, 0.28, 0.3, 0.0]), origin, speed_step=0.0)
    x, _, yaw, v = tracking_step(turn, np.array([0.0, 0.0, 0.0, 0.4, 0.0]))
    assert v == pytest.approx(0.4) and x == pytest.approx(0.04, abs=1e-4)
    assert yaw == pytest.approx(MAX_CURVATURE * 0.04)  # the tightest turn over 4 cm
    standing = Order(np.array([0.1, 0.3, 0.0, 0.3, 0.0, 0.0]), origin, speed_step=0.0)
    assert tracking_step(standing, np.zeros(5))[2] == 0.0
    # a plan stopped by its first row (its next step's change is 0 -> 0) stops a creeping ego
    stop = Order(np.array([0.1, 0.3, 0.0, 0.0, 0.0, 0.0]), origin, speed_step=0.0)
    assert tracking_step(stop, np.array([0.0, 0.0, 0.0, 0.5, 0.0]))[3] == 0.0
    # a stop is never a reversal
    _, _, _, v = tracking_step(Order(row, origin, -2.0), np.array([0.0, 0.0, 0.0, 0.5, 0.0]))
    assert v == 0.0
