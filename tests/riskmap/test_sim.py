"""Tests for riskmap.sim: SUMO networks, simulated scenes, reproducibility, extraction.

The SUMO parts skip when eclipse-sumo / libsumo are not installed (``pip install
'riskmap[sim]'``). Three short simulations (one process each) are shared by the module: two
with the same seed and one with another.
"""

from __future__ import annotations

import hashlib
import importlib.util
from pathlib import Path

import numpy as np
import pytest

from riskmap.contract import AGENT_TYPES, parse_request
from riskmap.extract import extract_request, extract_truth
from riskmap.geometry.polyline import nearest_on_polylines, project_points
from riskmap.metrics import collision_rates
from riskmap.scene import Scene, SceneError
from riskmap.sim.conversion import compass_to_yaw, local_linear, rear_from_path, runs

# the module, not the function riskmap.sim.simulate that the package exports under its name
sim_module = importlib.import_module("riskmap.sim.simulate")
HAVE_SUMO = all(importlib.util.find_spec(m) is not None for m in ("libsumo", "sumo", "sumolib"))
needs_sumo = pytest.mark.skipif(
    not HAVE_SUMO, reason="libsumo/eclipse-sumo not installed (pip install 'riskmap[sim]')"
)
VEHICLE = AGENT_TYPES.index("vehicle")
PEDESTRIAN = AGENT_TYPES.index("pedestrian")
SEED_A, SEED_B = 11, 12


# ---------------------------------------------------------------------------------------------
# Pure numpy helpers (no SUMO needed)
# ---------------------------------------------------------------------------------------------
def test_compass_to_yaw() -> None:
    yaw = compass_to_yaw(np.array([0.0, 90.0, 180.0, 270.0, 45.0]))
    assert np.allclose(yaw, [np.pi / 2, 0.0, -np.pi / 2, np.pi, np.pi / 4])


def test_local_linear_is_unbiased_at_run_ends() -> None:
    """Constant-velocity motion survives the fit exactly, also at the first and last frames."""
    K = 40
    t = np.arange(K, dtype=np.float64)
    xy = np.stack([3.0 + 1.5 * t, -2.0 + 0.5 * t], axis=-1)[None]  # (1, K, 2)
    valid = np.ones((1, K), dtype=bool)
    valid[0, 25:28] = False  # a gap: two runs
    label = runs(xy, valid)
    assert set(np.unique(label)) == {-1, 0, 1}
    level, slope, ok = local_linear(xy, label, sigma=2.0)
    assert ok[valid].all()
    assert np.allclose(level[valid], xy[valid], atol=1e-9)
    assert np.allclose(slope[valid], [1.5, 0.5], atol=1e-9)


def test_rear_from_path_straight_and_turning() -> None:
    """Straight: rear = front - L * heading; on a circle the rear lies on the path L behind."""
    K = 60
    s = np.arange(K) * 0.5  # front arc length, m
    straight = np.stack([s, np.zeros(K)], axis=-1)
    R = 10.0
    circle = np.stack([R * np.sin(s / R), R * (1 - np.cos(s / R))], axis=-1)
    front = np.stack([straight, circle])
    heading = np.zeros((2, K, 2))
    heading[..., 0] = 1.0  # both start heading +x
    rear = rear_from_path(front, heading, np.ones((2, K), dtype=bool), np.array([4.0, 4.0]))
    assert np.allclose(rear[0], straight - [4.0, 0.0])
    k = np.arange(20, K)  # where the path behind is longer than L (s >= 4 m), on the circle
    assert np.allclose(np.linalg.norm(rear[1, k] - [0.0, R], axis=-1), R, atol=0.02)
    assert np.all(np.linalg.norm(front[1, k] - rear[1, k], axis=-1) < 4.0)  # a chord


# ---------------------------------------------------------------------------------------------
# Networks
# ---------------------------------------------------------------------------------------------
@needs_sumo
@pytest.mark.parametrize("kind", ["grid", "spider", "random"])
def test_network_lights_only_at_junctions(kind: str, tmp_path: Path) -> None:
    import sumolib

    from riskmap.sim import NetworkConfig, make_network

    config = NetworkConfig(
        kind=kind,
        grid_x=3,
        grid_y=3,
        block_m=120.0,
        attach_m=60.0,
        arms=4,
        circles=2,
        iterations=20,
        min_lanes=1,
        max_lanes=3,
        sidewalks=kind != "spider",
    )
    net_path = make_network(5, tmp_path, config)
    net = sumolib.net.readNet(str(net_path))
    lights = dead_ends = 0
    for node in net.getNodes():
        neighbours = {e.getFromNode().getID() for e in node.getIncoming()} | {
            e.getToNode().getID() for e in node.getOutgoing()
        }
        is_light = node.getType().startswith("traffic_light")
        lights += is_light
        if len(neighbours - {node.getID()}) <= 1:
            dead_ends += 1
            assert not is_light, f"traffic light at dead end {node.getID()}"
        if is_light:
            assert len(node.getIncoming()) >= 3
    assert lights > 0
    if kind != "spider":
        assert dead_ends > 0  # the check above was exercised
    vehicle_lanes = [ln for e in net.getEdges() for ln in e.getLanes() if ln.allows("passenger")]
    assert len({round(ln.getSpeed(), 2) for ln in vehicle_lanes}) >= 2  # varied limits
    per_edge = [sum(ln.allows("passenger") for ln in e.getLanes()) for e in net.getEdges()]
    assert min(per_edge) >= 1 and max(per_edge) <= 3


# ---------------------------------------------------------------------------------------------
# Simulated scenes (three short runs, one process each)
# ---------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def scenes(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Scene]:
    if not HAVE_SUMO:
        pytest.skip("libsumo/eclipse-sumo not installed (pip install 'riskmap[sim]')")
    from riskmap.sim import NetworkConfig, SimConfig, TrafficMix, generate_scenes

    config = SimConfig(
        network=NetworkConfig(
            kind="grid",
            grid_x=3,
            grid_y=3,
            block_m=130.0,
            attach_m=60.0,
            min_lanes=2,
            max_lanes=2,
            sidewalks=True,
            crossings=True,
            tls_cycle_s=40,
        ),
        traffic=TrafficMix(vehicles=40, pedestrians=12),
        warmup_s=30.0,
        duration_s=40.0,
        parked=2,
    )
    out: dict[str, Scene] = {}
    jobs = [SEED_A, SEED_A, SEED_B]
    for n, (seed, scene) in enumerate(
        generate_scenes(
            jobs, tmp_path_factory.mktemp("sumo"), processes=2, progress=False, config=config
        )
    ):
        key = "b" if seed == SEED_B else ("a" if "a" not in out else "a2")
        out[key] = scene
        assert n < 3
    assert set(out) == {"a", "a2", "b"}
    return out


def _digest(scene: Scene) -> str:
    h = hashlib.sha256()
    tr = scene.tracks
    for arr in (tr.states, tr.valid, tr.sizes, tr.types, scene.timestamps):
        h.update(np.ascontiguousarray(arr).tobytes())
    h.update("\0".join(tr.track_ids).encode())
    for tl in scene.map.traffic_lights:
        h.update(tl.id.encode() + tl.states.tobytes() + tl.stop_line.tobytes())
    for ob in scene.map.static_obstacles:
        h.update(ob.polygon.tobytes())
    for ln in scene.map.lanes:
        h.update(ln.id.encode() + ln.centerline.tobytes() + "|".join(ln.successors).encode())
    return h.hexdigest()


def test_same_seed_same_bytes_other_seed_differs(scenes: dict[str, Scene]) -> None:
    assert _digest(scenes["a"]) == _digest(scenes["a2"])
    assert _digest(scenes["a"]) != _digest(scenes["b"])


def test_scene_is_valid_and_complete(scenes: dict[str, Scene]) -> None:
    scene = scenes["a"]
    tr = scene.tracks
    K = scene.num_frames
    assert scene.source == "sumo" and K == 400 and scene.dt == pytest.approx(0.1)
    assert np.allclose(np.diff(scene.timestamps), 0.1)
    assert (tr.types == VEHICLE).sum() >= 20 and (tr.types == PEDESTRIAN).sum() >= 1
    assert tr.types[tr.ego_index] == VEHICLE
    assert (tr.sizes[tr.types == VEHICLE, 0] >= 3.5).all()
    assert (tr.sizes[tr.types == PEDESTRIAN] < 1.0).all()

    lanes = scene.map.lane_by_id()
    vehicle = [ln for ln in scene.map.lanes if ln.lane_type == "vehicle"]
    assert len(vehicle) > 50
    with_succ = [ln for ln in vehicle if ln.successors]
    assert len(with_succ) >= 0.8 * len(vehicle)
    assert all(s in lanes for ln in with_succ for s in ln.successors)
    # a normal lane leads through an internal (junction) lane to another normal lane
    normal = next(ln for ln in with_succ if not ln.id.startswith(":"))
    internal = lanes[normal.successors[0]]
    assert internal.id.startswith(":") and internal.successors
    assert np.linalg.norm(normal.centerline[-1] - internal.centerline[0]) < 0.5
    for ln in scene.map.lanes:  # neighbours are mutual and on the same edge
        if ln.left_id is not None:
            assert lanes[ln.left_id].right_id == ln.id
        assert ln.speed_limit is not None and 0 < ln.speed_limit < 20
    assert any(ln.left_id for ln in vehicle)

    lights = scene.map.traffic_lights
    assert lights and all(tl.states.shape == (K,) for tl in lights)
    assert all(((tl.states == 0).any() and (tl.states == 2).any()) for tl in lights)
    assert all(tl.lane_id in lanes for tl in lights)
    assert scene.map.crosswalks

    obstacles = scene.map.static_obstacles
    assert len(obstacles) >= 1
    assert not any(t.startswith("parked") for t in tr.track_ids)
    for ob in obstacles:  # a car-sized box standing on a vehicle lane
        centre = ob.polygon.mean(axis=0)
        dist, _ = nearest_on_polylines(centre, [ln.centerline for ln in vehicle])
        assert dist.min() < 0.3
        sides = np.linalg.norm(np.diff(np.vstack([ob.polygon, ob.polygon[:1]]), axis=0), axis=1)
        assert 1.5 < sides.min() < sides.max() < 6.0


def test_positions_are_box_centres(scenes: dict[str, Scene]) -> None:
    """Box centre, not front bumper: the first car waiting at a red light has its *front* ~1 m
    before the stop line (its centre length/2 further back); cars keep to lane centrelines."""
    scene = scenes["a"]
    tr = scene.tracks
    S, V = tr.states, tr.valid
    speed = np.linalg.norm(S[..., 3:5], axis=-1)
    veh = tr.types == VEHICLE
    lanes = scene.map.lane_by_id()
    gaps = []
    for tl in scene.map.traffic_lights:
        cl = lanes[tl.lane_id].centerline
        d = (cl[-1] - cl[-2]) / np.linalg.norm(cl[-1] - cl[-2])
        n = np.array([-d[1], d[0]])
        for k in np.flatnonzero(tl.states == 0)[::20]:
            rel = S[:, k, :2] - cl[-1]
            lon, lat = rel @ d, rel @ n
            aligned = np.cos(S[:, k, 2] - np.arctan2(d[1], d[0])) > 0.98
            c = V[:, k] & veh & (speed[:, k] < 0.05) & aligned & (abs(lat) < 1.0)
            c &= (lon < 0) & (lon > -15)
            if c.any():
                i = np.flatnonzero(c)[np.argmax(lon[c])]
                gaps.append(-lon[i] - 0.5 * tr.sizes[i, 0])  # front bumper to stop line
    assert len(gaps) >= 20
    assert 0.3 < np.median(gaps) < 2.0  # SUMO stops 1 m short; a front position gives ~ -1.4

    # lateral offset from the nearest aligned lane where the heading follows the lane (< 1 deg)
    vehicle_lanes = [ln.centerline for ln in scene.map.lanes if ln.lane_type == "vehicle"]
    rng = np.random.default_rng(0)
    cand = np.argwhere(V & veh[:, None] & (speed > 3.0))
    offsets = []
    for n, k in cand[rng.choice(len(cand), size=min(400, len(cand)), replace=False)]:
        dist, heading = nearest_on_polylines(S[n, k, :2], vehicle_lanes)
        dyaw = np.abs(np.angle(np.exp(1j * (heading - S[n, k, 2]))))
        ok = dyaw < np.radians(20)
        i = np.flatnonzero(ok)[np.argmin(dist[ok])]
        if dyaw[i] < np.radians(1.0):
            offsets.append(dist[i])
    assert len(offsets) > 150
    assert np.median(offsets) < 0.05 and np.percentile(offsets, 90) < 0.2
    assert np.percentile(offsets, 98) < 0.5


def test_yaw_follows_motion_and_accelerations_are_physical(scenes: dict[str, Scene]) -> None:
    tr = scenes["a"].tracks
    S, V = tr.states, tr.valid
    speed = np.linalg.norm(S[..., 3:5], axis=-1)
    moving = V & (tr.types == VEHICLE)[:, None] & (speed > 3.0)
    diff = np.abs(np.angle(np.exp(1j * (S[..., 2] - np.arctan2(S[..., 4], S[..., 3])))))
    assert np.percentile(diff[moving], 95) < np.radians(5.0)
    assert np.percentile(diff[moving], 99.5) < np.radians(15.0)
    # longitudinal acceleration from the (smoothed) velocities: no SUMO -9 m/s^2 spikes
    ok = V[:, 2:] & V[:, :-2] & (tr.types == VEHICLE)[:, None]
    accel = (speed[:, 2:] - speed[:, :-2]) / 0.2
    assert np.abs(accel[ok]).max() < 8.5
    assert np.percentile(np.abs(accel[ok]), 99) < 3.5


def test_extract_request_from_sumo_scene(scenes: dict[str, Scene]) -> None:
    from riskmap.sim import ego_windows, with_ego

    scene = scenes["a"]
    windows = ego_windows(scene, history=16, horizon=30, stride=5)
    assert len(windows) > 500
    rng = np.random.default_rng(1)
    near = []
    for i in rng.choice(len(windows), size=25, replace=False):
        n, k = windows[i]
        s = with_ego(scene, n)
        doc = extract_request(s, k)
        req = parse_request(doc)
        assert len(req.ego.states) == 16
        line = np.asarray(doc["map"]["route"][0]["centerline"])
        near.append(float(project_points(s.tracks.states[n, k, :2][None], line)[0][0]))
        assert doc["map"]["route"][0].get("speed_limit") is not None
    assert np.mean(np.array(near) < 1.5) >= 0.9, near
    assert np.max(near) < 4.0


def test_with_ego_is_cheap_and_checked(scenes: dict[str, Scene]) -> None:
    from riskmap.sim import with_ego

    scene = scenes["a"]
    tr = scene.tracks
    other = int(
        np.flatnonzero((tr.types == VEHICLE) & (np.arange(tr.num_tracks) != tr.ego_index))[0]
    )
    s = with_ego(scene, other)
    assert s.tracks.ego_index == other and scene.tracks.ego_index == tr.ego_index
    assert s.tracks.states is tr.states and s.map is scene.map
    assert s.scene_id == f"{scene.scene_id}@{tr.track_ids[other]}"
    assert s.meta["base_scene_id"] == scene.scene_id
    ped = int(np.flatnonzero(tr.types == PEDESTRIAN)[0])
    with pytest.raises(SceneError, match="not a vehicle"):
        with_ego(scene, ped)


def test_logged_futures_rarely_collide(scenes: dict[str, Scene]) -> None:
    """Replaying a vehicle's logged future against the other tracks: collisions are rare (SUMO's
    vehicles bend along lanes, boxes do not, so adjacent turning vehicles can touch)."""
    from riskmap.sim import ego_windows, with_ego

    scene = scenes["a"]
    windows = ego_windows(scene, stride=10)
    rng = np.random.default_rng(2)
    flags = []
    for i in rng.choice(len(windows), size=min(150, len(windows)), replace=False):
        n, k = windows[i]
        s = with_ego(scene, n)
        truth = extract_truth(s, k, 30)
        if not truth.agent_ids:
            flags.append(False)
            continue
        boxes = truth.agent_boxes[None]
        hit = collision_rates(
            truth.ego[None, :, :2],
            truth.ego[None, :, 2],
            s.tracks.sizes[n][None],
            boxes[..., :2],
            boxes[..., 2],
            boxes[:, :, 0, 3:5],
            truth.agent_valid[None],
        )[3.0]
        flags.append(bool(hit[0]))
    rate = float(np.mean(flags))
    print(
        f"logged-future collision rate at 3 s: {rate:.3f} over {len(flags)} windows; "
        f"SUMO-reported collisions: {len(scene.meta['collisions'])}"
    )
    assert rate <= 0.05


def test_one_simulation_per_process(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    from riskmap.sim import SimConfig, SimError, simulate

    monkeypatch.setattr(sim_module, "_SIMULATIONS_IN_PROCESS", 1)
    with pytest.raises(SimError, match="one simulation per process"):
        simulate(SimConfig(), 0, tmp_path)


@needs_sumo
def test_generate_scenes_can_skip_failures(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from riskmap.sim import NetworkConfig, SimConfig, SimError, generate_scenes

    broken = SimConfig(network=NetworkConfig(kind="random", iterations=0))  # no nodes at all
    assert (
        list(generate_scenes([1], tmp_path, progress=False, config=broken, skip_errors=True)) == []
    )
    assert "sumo seed 1 skipped" in capsys.readouterr().err
    with pytest.raises(SimError, match="netconvert"):
        list(generate_scenes([1], tmp_path / "again", progress=False, config=broken))
