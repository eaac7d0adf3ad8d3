"""The closed loop's scenario kinds, routes, estimation options and standstill metric with the
real SUMO (netconvert, randomTrips, libsumo in spawned processes; no service needed)."""

from __future__ import annotations

import importlib.util
import multiprocessing as mp
import xml.etree.ElementTree as ET
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np
import pytest

from clients.closed_loop import EpisodeConfig, run_episodes
from clients.closed_loop.config import route_ordinal
from clients.closed_loop.episode import request_trace
from clients.closed_loop.route import lane_links
from clients.closed_loop.routes import route_target
from riskmap.sim.netmap import read_net_map
from riskmap.sim.turnlanes import TurnLaneConfig, make_turn_lane_network

SUMO_MISSING = [
    m for m in ("libsumo", "traci", "sumo", "sumolib") if importlib.util.find_spec(m) is None
]
needs_sumo = pytest.mark.skipif(bool(SUMO_MISSING), reason=f"SUMO is missing: {SUMO_MISSING}")
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
# a seed per kind whose drawn route is exactly what its ordinal asks for (route_tier 0)
KIND_SEEDS = {"generated": 29, "random": 5, "grid": 1, "turns": 0, "city": 2}


# ---------------------------------------------------------------------------------------------
# Networks
# ---------------------------------------------------------------------------------------------
@needs_sumo
def test_turn_lane_junction_has_dedicated_lanes_and_a_protected_left(tmp_path: Path) -> None:
    cfg = TurnLaneConfig(nx=1, ny=1, block_m=200.0, arm_m=150.0, pocket_m=60.0)
    net = make_turn_lane_network(0, tmp_path, cfg)
    nm = read_net_map(net)
    assert nm.node_arms["J00"] == 4 and nm.tls_ids == ["J00"]
    assert len(nm.crosswalks) == 4  # one per arm
    lanes = {ln.id: ln for ln in nm.lanes}
    expected = {1: {"r"}, 2: {"s"}, 3: {"s"}, 4: {"l"}}
    pockets = [e for e in nm.edges if e.endswith("_pocket")]
    assert len(pockets) == 4
    for pocket in pockets:
        for index, dirs in expected.items():
            lane = lanes[f"{pocket}_{index}"]
            exits = {  # through the junction lanes into the exit edges
                nm.turns[(pocket, path[-1].rsplit("_", 1)[0])].direction
                for path in lane_links(lanes, lane.id, None)
            }
            assert exits == dirs, (pocket, index, exits)
        # two lanes before the pocket fan out into four, nothing merges
        main = pocket.removesuffix("_pocket")
        fan = [set(lanes[f"{main}_{i}"].successors) for i in (1, 2)]
        assert all(len(f) == 2 for f in fan) and not fan[0] & fan[1]
    # each left-turn lane has a protected phase: its link green, every straight link red
    groups = {g.lane_id: g for g in nm.signals}
    straight = [i for p in pockets for k in (2, 3) for i in groups[f"{p}_{k}"].link_indices]
    phases = [ph.get("state", "") for ph in ET.parse(net).getroot().iter("phase")]
    for pocket in pockets:
        (left,) = groups[f"{pocket}_4"].link_indices
        assert any(s[left] == "G" and all(s[i] == "r" for i in straight) for s in phases)
        assert any(s[left] == "g" for s in phases)  # and yields to oncoming traffic otherwise


@needs_sumo
def test_city_networks_are_read_from_the_installed_sumo(tmp_path: Path) -> None:
    from riskmap.sim._tools import sumo_home
    from riskmap.sim.kinds import CITY_NETWORKS, city_network, city_region
    from riskmap.sim.traffic import write_region_weights

    seen = set()
    for seed, (name, rel) in enumerate(CITY_NETWORKS):
        if name in seen:
            continue
        seen.add(name)
        got, path = city_network(seed, tmp_path)
        assert got == name
        if rel.endswith(".gz"):  # unpacked into the episode's folder, the original untouched
            assert path.parent == tmp_path and (sumo_home() / rel).exists()
        else:  # read where it is installed
            assert path == sumo_home() / rel
    _, path = city_network(0, tmp_path)  # the largest: traffic keeps to a region
    nm = read_net_map(path)
    assert len(nm.tls_ids) >= 10 and len(nm.crosswalks) > 100
    region = city_region(nm, np.random.default_rng(0))
    assert region is not None and region[2] - region[0] == pytest.approx(900.0)
    assert write_region_weights(nm, region, "passenger", tmp_path / "w")
    ids = [e.split('"')[1] for e in (tmp_path / "w.src.xml").read_text().split("<edge ")[1:]]
    assert ids and all(region[0] <= nm.edges[i].midpoint[0] <= region[2] for i in ids)
    assert all("passenger" in nm.edges[i].allows for i in ids)
    assert len(ids) < 0.5 * len(nm.edges)


# ---------------------------------------------------------------------------------------------
# Episodes
# ---------------------------------------------------------------------------------------------
@needs_sumo
def test_each_kind_yields_an_episode_on_its_route() -> None:
    configs = [
        EpisodeConfig(seed=s, kind=k, driver="sumo", duration_s=3.0) for k, s in KIND_SEEDS.items()
    ]
    results = run_episodes(configs, processes=2)
    for cfg, r in zip(configs, results, strict=True):
        assert "error" not in r, (cfg.kind, r.get("error"))
        assert r["kind"] == cfg.kind and r["world"].split("/")[0] == cfg.kind
        target = route_target(route_ordinal(cfg.seed, cfg.kind))
        assert r["route_target"] == {"turn": target.turn, "signals": target.signals}
        assert r["route_tier"] == 0, (cfg.kind, r["route_turns"], r["route_signals"])
        assert 400.0 <= r["route_m"] <= 700.0
        assert r["route_signals"] == target.signals and r["route_junctions"] >= 1
        assert r["steps"] == 30 and r["goal_m"] >= 390.0
        if cfg.kind in ("random", "grid", "turns"):  # every junction signalised
            assert r["route_turns"][0] == target.turn
    # the turn mix is set by the ordinal, not by chance
    assert {r["route_target"]["turn"] for r in results} >= {"left", "right"}


def _trace(cfg: EpisodeConfig) -> list[dict]:
    return request_trace(cfg, 12)


@needs_sumo
def test_estimation_options_change_what_the_planner_is_told(tmp_path: Path) -> None:
    base = {"seed": 2, "kind": "turns", "workdir": str(tmp_path)}
    configs = [
        EpisodeConfig(**base),
        EpisodeConfig(**base, speed_from_positions=True),
        EpisodeConfig(**base, position_noise_m=0.1),
    ]
    with ProcessPoolExecutor(2, mp_context=mp.get_context("spawn"), max_tasks_per_child=1) as ex:
        exact, lagged, noisy = list(ex.map(_trace, configs))
    assert len(exact) == len(lagged) == len(noisy) == 12
    truth = np.array([s["truth"] for s in exact])
    assert np.array_equal(truth, np.array([s["truth"] for s in lagged]))  # the same run
    assert np.array_equal(truth, np.array([s["truth"] for s in noisy]))
    assert np.hypot(truth[:, 3], truth[:, 4]).min() > 1.0  # the ego is moving

    def last(trace: list[dict]) -> np.ndarray:
        return np.array([s["request"]["ego"]["states"][-1] for s in trace])  # [t, x, y, yaw, ..]

    assert np.allclose(last(exact)[:, 1:], truth, atol=1e-9)
    lag = last(lagged)
    assert np.allclose(lag[:, 1:4], truth[:, :3], atol=1e-9)
    differenced = np.diff(truth[:, :2], axis=0) / 0.1
    assert np.allclose(lag[1:, 4:6], differenced, atol=1e-9)
    assert not np.allclose(lag[1:, 4:6], truth[1:, 3:5], atol=1e-3)
    noise = last(noisy)[:, 1:3] - truth[:, :2]
    assert 0.03 < noise.std() < 0.3 and np.abs(noise).max() < 0.6
    assert np.allclose(last(noisy)[:, 3:], truth[:, 2:], atol=1e-9)  # yaw and velocity exact
    # a past row keeps its noise in later requests
    rows0 = np.array(noisy[4]["request"]["ego"]["states"])[:, 1:3]
    rows1 = np.array(noisy[5]["request"]["ego"]["states"])[:, 1:3]
    assert np.array_equal(rows0[1:], rows1[:-1])


@needs_sumo
def test_standstill_on_a_free_road_is_stuck_and_drawn(tmp_path: Path) -> None:
    """A driver that halts on its route (brakes to a standstill and stays) with nothing ahead
    is stuck after 10 s, and the moment is drawn; SUMO's driver on the same episode is not."""
    draw = tmp_path / "failures"
    halt, sumo = run_episodes(
        [
            EpisodeConfig(seed=2, kind="turns", driver=d, duration_s=15.0, draw_failures=str(draw))
            for d in ("halt", "sumo")
        ],
        processes=2,
    )
    assert "error" not in halt and "error" not in sumo
    assert halt["stuck"] and 10.0 < halt["stuck_longest_s"] <= 15.0
    assert halt["standstill_free_s"] >= halt["stuck_longest_s"]
    (event,) = halt["stuck_events"]
    assert event[0] < 5.0 and event[1] == halt["stuck_longest_s"]  # halted within 5 s
    assert not sumo["stuck"] and sumo["stuck_longest_s"] < 10.0
    (png,) = halt["failure_drawings"]
    assert Path(png) == draw / "turns-00002-halt-exact-stuck.png"
    data = Path(png).read_bytes()
    assert data[:8] == PNG_MAGIC and len(data) > 10_000
    assert sumo["failure_drawings"] == []
