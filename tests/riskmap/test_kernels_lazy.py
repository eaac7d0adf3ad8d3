"""The exact lazy selection (riskmap.planner.plan_trajectory) answers what plan answers.

Over more than 200 scenes of varied kinds: the benchmark's urban scenes (0-64 agents, 100-900
samples), every AV2 frame with history (the six-mode and the constant-velocity prediction),
and random roads with agents near and far, many and few, blocking ones that leave no
acceptable sample (the fallback), stopped egos and red lights, and learned-like cost
parameters (time-varying weights, a zero collision weight).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from test_kernels import bench_module

from riskmap.context import DrivingContext
from riskmap.cost import CostParams, default_params
from riskmap.extract import extract_request, frames_with_history
from riskmap.io.av2 import read_av2_scenario
from riskmap.planner import PlanResult, plan, plan_trajectory
from riskmap.prediction import Prediction, constant_velocity
from riskmap.synthetic import LANE_WIDTH, straight_road


def same_answer(full: PlanResult, lazy: PlanResult) -> None:
    """What a ``return: "trajectory"`` answer holds is identical."""
    assert lazy.selected_index == full.selected_index
    assert lazy.status == full.status
    assert lazy.warnings == full.warnings
    np.testing.assert_array_equal(lazy.trajectory, full.trajectory)
    if full.selected_index >= 0:  # the chosen sample's full cost is exact in both
        i = full.selected_index
        assert lazy.costs.cost[i] == full.costs.cost[i] and lazy.valid[i]


class Tally:
    """Counts of the scenes compared and of what they exercised."""

    def __init__(self) -> None:
        self.scenes = 0
        self.fallback = 0
        self.share: list[float] = []

    def check(
        self,
        ctx: DrivingContext,
        pred: Prediction,
        samples: int,
        params: CostParams | None = None,
    ) -> None:
        full = plan(ctx, pred, params, samples)
        lazy = plan_trajectory(ctx, pred, params, samples)
        same_answer(full, lazy)
        self.scenes += 1
        self.fallback += full.status == "fallback"
        if "evaluated" in lazy.timing_ms:
            self.share.append(lazy.timing_ms["evaluated"] / max(int(lazy.lattice.count), 1))


@pytest.fixture(scope="module")
def tally() -> Tally:
    return Tally()


def test_bench_scenes(tally: Tally) -> None:
    bench = bench_module()
    for agents in (0, 1, 4, 8, 32, 64):
        for sc in bench.build_scenes(7, agents, 5):
            for samples in (100, 400, 900):
                tally.check(sc.ctx, sc.pred, samples)


def test_av2_frames(tally: Tally, av2_scenario_dir: Path) -> None:
    bench = bench_module()
    scene = read_av2_scenario(av2_scenario_dir)
    frames = frames_with_history(scene, history=16, horizon=None)
    assert len(frames) >= 90
    for i, k in enumerate(frames):
        ctx = DrivingContext.from_request(extract_request(scene, k))
        tally.check(ctx, bench.six_mode_prediction(ctx), 400)
        if i % 3 == 0:
            tally.check(ctx, constant_velocity(ctx), 400)


def random_road(rng: np.random.Generator, kind: str) -> DrivingContext:
    """A random straight road of one ``kind``: near, far, many, few, blocked, stopped, red."""
    lanes = int(rng.integers(1, 4))
    ego_lane = int(rng.integers(0, lanes))
    n = {"many": 48, "few": 1, "blocked": 12}.get(kind, int(rng.integers(3, 16)))
    spread = {"near": (-8.0, 25.0), "far": (40.0, 150.0)}.get(kind, (-30.0, 90.0))
    agents = []
    for j in range(n):
        x = float(rng.uniform(*spread))
        y = float(rng.uniform(-0.5, lanes * LANE_WIDTH - 3.0))
        if kind == "blocked" and j < 8:  # a ring of agents tight around the ego
            ang = 2 * np.pi * j / 8
            x, y = 6.0 * np.cos(ang), ego_lane * LANE_WIDTH + 3.2 * np.sin(ang)
        agents.append({"id": f"a{j}", "x": x, "y": y, "vx": float(rng.uniform(-8.0, 12.0))})
    lights = [(float(rng.uniform(8.0, 40.0)), "red")] if kind == "red" else None
    doc = straight_road(
        lanes=lanes,
        ego_lane=ego_lane,
        ego_speed=0.0 if kind == "stopped" else float(rng.uniform(2.0, 15.0)),
        agents=agents,
        obstacles=[(float(rng.uniform(10, 60)), -3.0, 4.5, 1.9)],
        lights=lights,
    )
    return DrivingContext.from_request(doc)


def learned_like(rng: np.random.Generator) -> CostParams:
    """Positive, time-varying beta and w_col (the learned heads' shapes), or a zero w_col."""
    base = default_params()
    w_col = rng.uniform(0.0, 40.0, 30) if rng.random() < 0.7 else np.array(0.0)
    beta = np.abs(base.beta)[:, None] * rng.uniform(0.5, 2.0, (3, 30))
    return CostParams(
        beta=beta, lam=base.lam, w_col=w_col, w_smooth=base.w_smooth, w_d=float(base.w_d)
    )


def test_random_roads_of_every_kind(tally: Tally) -> None:
    rng = np.random.default_rng(2026)
    bench = bench_module()
    for kind in ("near", "far", "many", "few", "blocked", "stopped", "red"):
        for _ in range(6):
            ctx = random_road(rng, kind)
            samples = int(rng.choice([100, 400, 900]))
            pred = bench.six_mode_prediction(ctx) if rng.random() < 0.5 else None
            pred = pred if pred is not None else constant_velocity(ctx)
            tally.check(ctx, pred, samples)
            tally.check(ctx, pred, samples, learned_like(rng))


def test_a_negative_collision_weight_takes_the_full_path() -> None:
    ctx = random_road(np.random.default_rng(3), "near")
    base = default_params()
    params = CostParams(
        beta=base.beta, lam=base.lam, w_col=np.array(-1.0), w_smooth=base.w_smooth, w_d=base.w_d
    )
    lazy = plan_trajectory(ctx, None, params, 400)
    same_answer(plan(ctx, None, params, 400), lazy)
    assert "evaluated" not in lazy.timing_ms  # no bound: every sample was evaluated


def test_the_comparison_covered_enough(tally: Tally) -> None:
    """Runs last in this module: the scenes above numbered >= 200, included fallbacks, and the
    lazy path integrated P_col for a minority of the samples in a typical scene."""
    share = float(np.median(tally.share))
    print(f"\nlazy: {tally.scenes} scenes, {tally.fallback} fallbacks, median share {share:.2f}")
    assert tally.scenes >= 200, tally.scenes
    assert tally.fallback >= 3, tally.fallback
    assert np.median(tally.share) < 0.5, np.median(tally.share)
