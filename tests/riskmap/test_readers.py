"""The AV2 Sensor and Lyft readers, their errors, and the one extraction path for every source.

Real-data tests use the shared samples (skipped where ``../shared/data`` is absent): the AV2
motion-forecasting scenario, the AV2 sensor log and the Lyft zarr scene. Synthetic tests write
tiny logs / stores into ``tmp_path`` and pin the frame transforms without any shared data.
"""

from __future__ import annotations

import json
import os
import shutil
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.feather as feather
import pytest
import zarr

from riskmap.contract import AGENT_TYPES, parse_request
from riskmap.extract import extract_request, extract_truth, frames_with_history
from riskmap.io import read_av2_scenario, read_av2_sensor_log, read_lyft_zarr
from riskmap.io.av2_sensor import (
    EGO_CENTER_OFFSET_M,
    finite_difference_velocities,
    interpolate_poses,
    quaternion_yaw,
)
from riskmap.metrics import boxes_overlap, collision_rates
from riskmap.scene import Scene, SceneError, TrafficLight

AV2_SENSOR_LOG = Path("av2") / "sensor_logs" / "adcf7d18-0510-35b0-a2fa-b4cea13a6d76"
LYFT_ZARR = Path("lyft") / "single_scene.zarr"
ANN, POSES = "annotations.feather", "city_SE3_egovehicle.feather"
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def _angle_diff(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """|a - b| wrapped to [0, pi], any shape, rad."""
    return np.abs(np.angle(np.exp(1j * (np.asarray(a) - np.asarray(b)))))


# ---------------------------------------------------------------------------------------------
# Fixtures (real data; skip where absent)
# ---------------------------------------------------------------------------------------------
@pytest.fixture(scope="session")
def av2_sensor_dir(shared_data: Path) -> Path:
    """The AV2 sensor-log sample folder."""
    folder = shared_data / AV2_SENSOR_LOG
    if not folder.is_dir():
        pytest.skip(f"AV2 sensor log sample {folder} is absent")
    return folder


@pytest.fixture(scope="session")
def lyft_zarr(shared_data: Path) -> Path:
    """The Lyft (l5kit) single-scene zarr store."""
    store = shared_data / LYFT_ZARR
    if not store.is_dir():
        pytest.skip(f"Lyft sample store {store} is absent")
    return store


@pytest.fixture(scope="module")
def sensor_scene(av2_sensor_dir: Path) -> Scene:
    return read_av2_sensor_log(av2_sensor_dir)


@pytest.fixture(scope="module")
def lyft_scene(lyft_zarr: Path) -> Scene:
    return read_lyft_zarr(lyft_zarr)


@pytest.fixture(scope="module", params=["av2-motion", "av2-sensor", "lyft"])
def any_scene(request: pytest.FixtureRequest) -> Scene:
    """One scene of each source: AV2 forecasting, AV2 sensor, Lyft."""
    name = {"av2-motion": "av2_scenario_dir", "av2-sensor": "av2_sensor_dir", "lyft": "lyft_zarr"}
    where: Path = request.getfixturevalue(name[request.param])
    reader: Callable[[Path], Scene] = {
        "av2-motion": read_av2_scenario,
        "av2-sensor": read_av2_sensor_log,
        "lyft": read_lyft_zarr,
    }[request.param]
    scene = reader(where)
    assert scene.source == request.param
    return scene


def _writable_copy(src: Path, dst: Path) -> Path:
    """Copy a (read-only) sample folder and make the copy writable."""
    shutil.copytree(src, dst)
    for p in [dst, *dst.rglob("*")]:
        os.chmod(p, 0o755 if p.is_dir() else 0o644)
    return dst


def _truncate(path: Path, keep: float = 0.5) -> None:
    data = path.read_bytes()
    path.write_bytes(data[: int(len(data) * keep)])


# ---------------------------------------------------------------------------------------------
# Geometry helpers
# ---------------------------------------------------------------------------------------------
def test_quaternion_yaw() -> None:
    yaw = np.array([0.0, 0.5, -2.0, np.pi - 1e-9, 3.0])
    q = np.stack([np.cos(yaw / 2), 0 * yaw, 0 * yaw, np.sin(yaw / 2)])
    np.testing.assert_allclose(quaternion_yaw(*q), yaw, atol=1e-9)
    # a small pitch leaves the yaw of the rotated x axis alone
    pitch = 0.05
    qy = np.array([np.cos(pitch / 2), 0.0, np.sin(pitch / 2), 0.0])
    qz = np.array([np.cos(0.7 / 2), 0.0, 0.0, np.sin(0.7 / 2)])
    w1, x1, y1, z1 = qz
    w2, x2, y2, z2 = qy
    qzy = [
        w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2,
        w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
        w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2,
        w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2,
    ]
    assert quaternion_yaw(*qzy) == pytest.approx(0.7, abs=1e-9)


def test_interpolate_poses_short_arc_and_linear() -> None:
    t_src = np.array([0.0, 1.0, 3.0])
    xy = np.array([[0.0, 0.0], [10.0, 0.0], [10.0, 20.0]])
    yaw = np.array([3.0, -3.0, -3.0])  # crosses +-pi: the short arc is 0.28 rad, not 6 rad
    out_xy, out_yaw = interpolate_poses(t_src, xy, yaw, np.array([0.0, 0.5, 1.0, 2.0, 3.0]))
    np.testing.assert_allclose(out_xy, [[0, 0], [5, 0], [10, 0], [10, 10], [10, 20]])
    assert _angle_diff(out_yaw[1], np.pi) < 1e-9
    np.testing.assert_allclose(out_yaw[[0, 2, 4]], [3.0, -3.0, -3.0])


def test_finite_differences_central_one_sided_and_masked() -> None:
    row = np.array([0, 0, 0, 1, 2, 2])
    t = np.array([0.0, 0.1, 0.3, 0.0, 0.2, 0.0])  # track 2 given out of order
    xy = np.array([[0, 0], [1, 0], [3, 2], [5, 5], [2, 0], [0, 0]], dtype=float)
    v, ok = finite_difference_velocities(row, t, xy)
    np.testing.assert_allclose(v[0], [10, 0])  # forward at the start
    np.testing.assert_allclose(v[1], [10, 20 / 3])  # central: (3-0, 2-0) / 0.3
    np.testing.assert_allclose(v[2], [10, 10])  # backward at the end
    np.testing.assert_array_equal(ok, [True, True, True, False, True, True])
    np.testing.assert_allclose(v[3], [0, 0])  # single observation: masked
    np.testing.assert_allclose(v[[4, 5]], [[10, 0], [10, 0]])


# ---------------------------------------------------------------------------------------------
# AV2 sensor: synthetic log (frames and transforms, no shared data)
# ---------------------------------------------------------------------------------------------
def _quat(yaw: np.ndarray) -> dict[str, np.ndarray]:
    yaw = np.asarray(yaw, dtype=float)
    return {"qw": np.cos(yaw / 2), "qx": 0 * yaw, "qy": 0 * yaw, "qz": np.sin(yaw / 2)}


def _write_synthetic_log(folder: Path) -> None:
    """Ego drives +y at 10 m/s, heading +90 deg; one car 8 m ahead in the ego frame, one cone
    fixed in the city frame at (3, 12), one pedestrian seen once. Poses at 50 Hz from t = -0.02 s,
    annotations at 10 Hz."""
    (folder / "map").mkdir(parents=True)
    tp = np.arange(-1, 60) * 0.02
    poses = {"timestamp_ns": (1_000_000_000 + tp * 1e9).astype(np.int64)}
    poses |= _quat(np.full(tp.size, np.pi / 2))
    poses |= {"tx_m": np.zeros(tp.size), "ty_m": 10.0 * tp, "tz_m": np.zeros(tp.size)}
    feather.write_feather(pa.table(poses), folder / POSES)
    ta = np.arange(10) * 0.1
    ns = (1_000_000_000 + ta * 1e9).astype(np.int64)
    rows: dict[str, list] = {k: [] for k in ("timestamp_ns", "track_uuid", "category")}
    num: dict[str, list] = {
        k: [] for k in ("length_m", "width_m", "height_m", "yaw", "tx_m", "ty_m", "tz_m")
    }

    def add(k: int, uuid: str, cat: str, lw: tuple[float, float], yaw: float, txy: tuple) -> None:
        rows["timestamp_ns"].append(ns[k])
        rows["track_uuid"].append(uuid)
        rows["category"].append(cat)
        for key, val in zip(
            ("length_m", "width_m", "height_m", "yaw", "tx_m", "ty_m", "tz_m"),
            (*lw, 1.5, yaw, *txy, 0.0),
            strict=True,
        ):
            num[key].append(val)

    for k in range(10):
        add(k, "car", "REGULAR_VEHICLE", (4.0, 2.0), 0.0, (8.0, 0.0))
        ego_y = 10.0 * ta[k]
        # city (3, 12) in the ego frame (heading +y): x_e = y_c - ego_y, y_e = -(x_c - 0)
        add(k, "cone", "CONSTRUCTION_CONE", (0.4, 0.4), 0.3, (12.0 - ego_y, -3.0))
    add(4, "ped", "PEDESTRIAN", (0.5, 0.5), 0.0, (2.0, 4.0))
    yaw = np.array(num.pop("yaw"))
    table = pa.table({**rows, **num, **_quat(yaw), "num_interior_pts": np.ones(yaw.size, int)})
    feather.write_feather(table, folder / ANN)
    lane = {
        "id": 1,
        "lane_type": "VEHICLE",
        "is_intersection": False,
        "left_lane_boundary": [{"x": -2.0, "y": -10.0, "z": 0}, {"x": -2.0, "y": 50.0, "z": 0}],
        "right_lane_boundary": [
            {"x": 2.0, "y": -10.0, "z": 0},
            {"x": 2.0, "y": 20.0, "z": 0},
            {"x": 2.0, "y": 50.0, "z": 0},
        ],
        "successors": [],
        "predecessors": [],
        "left_neighbor_id": None,
        "right_neighbor_id": None,
    }
    doc = {"lane_segments": {"1": lane}, "pedestrian_crossings": {}, "drivable_areas": {}}
    (folder / "map" / "log_map_archive_synthetic____XYZ_city_1.json").write_text(json.dumps(doc))


def test_synthetic_sensor_log_frames_transforms_and_obstacles(tmp_path: Path) -> None:
    _write_synthetic_log(tmp_path / "log")
    scene = read_av2_sensor_log(tmp_path / "log")
    tr = scene.tracks
    assert scene.source == "av2-sensor" and scene.num_frames == 10
    np.testing.assert_allclose(scene.timestamps, np.arange(10) * 0.1, atol=1e-9)
    assert scene.meta["city"] == "XYZ"
    # the ego box centre is EGO_CENTER_OFFSET_M ahead of the rear-axle pose
    e = tr.ego_index
    assert tr.ego_id == "ego" and tr.valid[e].all()
    np.testing.assert_allclose(tr.states[e, :, 0], 0.0, atol=1e-9)
    np.testing.assert_allclose(tr.states[e, :, 1], np.arange(10) + EGO_CENTER_OFFSET_M, atol=1e-9)
    np.testing.assert_allclose(tr.states[e, :, 2], np.pi / 2)
    np.testing.assert_allclose(tr.states[e, :, 3:], np.tile([0.0, 10.0], (10, 1)), atol=1e-6)
    np.testing.assert_allclose(tr.sizes[e], [4.87, 1.85])
    # the car, 8 m ahead of the rear axle in the ego frame, is 8 m further along +y in the city
    car = tr.track_ids.index("car")
    np.testing.assert_allclose(
        tr.states[car, :, :2], np.c_[np.zeros(10), np.arange(10) + 8.0], atol=1e-9
    )
    np.testing.assert_allclose(tr.states[car, :, 2], np.pi / 2)
    np.testing.assert_allclose(tr.states[car, :, 4], 10.0, atol=1e-6)
    assert AGENT_TYPES[tr.types[car]] == "vehicle"
    # the pedestrian seen once has no velocity: masked out
    assert "ped" not in tr.track_ids and scene.meta["single_observation_tracks"] == ["ped"]
    # the cone is a static obstacle at its fixed city position, not a track
    assert "cone" not in tr.track_ids
    (cone,) = scene.map.static_obstacles
    assert cone.id == "cone" and cone.valid is not None and cone.valid.all()
    np.testing.assert_allclose(cone.polygon.mean(axis=0), [3.0, 12.0], atol=1e-9)
    sides = np.linalg.norm(np.diff(np.vstack([cone.polygon, cone.polygon[:1]]), axis=0), axis=1)
    np.testing.assert_allclose(sides, 0.4, atol=1e-9)
    # the lane centerline is the midpoint of its boundaries
    (lane,) = scene.map.lanes
    np.testing.assert_allclose(lane.centerline[:, 0], 0.0, atol=1e-9)
    assert lane.centerline[0, 1] == pytest.approx(-10.0)
    assert lane.centerline[-1, 1] == pytest.approx(50.0)


# ---------------------------------------------------------------------------------------------
# AV2 sensor: real log
# ---------------------------------------------------------------------------------------------
def test_sensor_log_frames_ego_and_map(sensor_scene: Scene) -> None:
    scene, tr = sensor_scene, sensor_scene.tracks
    assert scene.source == "av2-sensor"
    assert scene.num_frames >= 100
    assert np.abs(np.diff(scene.timestamps) - 0.1).max() < 0.01  # 10 Hz lidar, ms jitter
    e = tr.ego_index
    assert tr.ego_id == "ego" and tr.valid[e].all()
    assert AGENT_TYPES[tr.types[e]] == "vehicle"
    np.testing.assert_allclose(tr.sizes[e], [4.87, 1.85])
    speed = np.hypot(tr.states[e, :, 3], tr.states[e, :, 4])
    assert speed.max() < 30.0 and speed.max() > 1.0
    step = np.diff(tr.states[e, :, :2], axis=0)
    moving = np.linalg.norm(step, axis=1) > 0.2  # > 2 m/s
    assert moving.sum() >= 50
    travel = np.arctan2(step[moving, 1], step[moving, 0])
    assert _angle_diff(travel, tr.states[e, :-1][moving, 2]).max() < 0.1
    assert len(scene.map.lanes) > 100 and len(scene.map.crosswalks) > 0
    assert scene.meta["city"] == "PIT"
    assert scene.map.traffic_lights == []
    types = {AGENT_TYPES[t].value for t in tr.types}
    assert {"vehicle", "pedestrian", "cyclist"} <= types


def test_sensor_log_parked_cars_stay_put_in_the_city_frame(
    sensor_scene: Scene, av2_sensor_dir: Path
) -> None:
    """The ego drives ~60 m past parked cars: they sweep tens of metres through the ego frame
    but must stay put in the city frame (a wrong transform or heading smears them)."""
    table = feather.read_table(av2_sensor_dir / ANN, columns=["track_uuid", "tx_m", "ty_m"])
    uuid = table.column("track_uuid").to_numpy(zero_copy_only=False)
    ego_xy = np.c_[table.column("tx_m").to_numpy(), table.column("ty_m").to_numpy()]
    tr = sensor_scene.tracks
    still = 0
    for n, tid in enumerate(tr.track_ids):
        if n == tr.ego_index or sensor_scene.meta["av2_categories"][tid] != "REGULAR_VEHICLE":
            continue
        sweep = np.linalg.norm(np.ptp(ego_xy[uuid == tid], axis=0))
        city = np.linalg.norm(np.ptp(tr.states[n, tr.valid[n], :2], axis=0))
        if sweep > 20.0 and city < 1.0:
            still += 1
    assert still >= 15


def test_sensor_log_bollards_and_cones_are_obstacle_polygons(sensor_scene: Scene) -> None:
    scene = sensor_scene
    cats = scene.meta["av2_categories"]
    obstacles = scene.map.static_obstacles
    assert {cats[o.id] for o in obstacles} >= {"BOLLARD", "CONSTRUCTION_CONE"}
    assert not {o.id for o in obstacles} & set(scene.tracks.track_ids)
    assert not {cats.get(t) for t in scene.tracks.track_ids} & {"BOLLARD", "CONSTRUCTION_CONE"}
    small = [o for o in obstacles if cats[o.id] in ("BOLLARD", "CONSTRUCTION_CONE")]
    for o in small:
        assert o.polygon.shape == (4, 2) and o.valid is not None and o.valid.any()
        assert np.ptp(o.polygon, axis=0).max() < 1.5  # a footprint of under a metre or so
    per_frame = np.sum([o.valid for o in small], axis=0)
    assert (per_frame > 0).sum() >= 100
    # and they reach the requests
    small_ids = {o.id for o in small}
    with_obstacles = 0
    for k in frames_with_history(scene, horizon=None):
        ids = {s["id"] for s in extract_request(scene, k)["map"]["static_obstacles"]}
        with_obstacles += bool(ids & small_ids)
    assert with_obstacles >= 100


def test_sensor_log_ego_never_overlaps_an_obstacle(sensor_scene: Scene) -> None:
    tr = sensor_scene.tracks
    e = tr.ego_index
    ego = np.c_[tr.states[e, :, :3], np.broadcast_to(tr.sizes[e], (sensor_scene.num_frames, 2))]
    for o in sensor_scene.map.static_obstacles:
        edge_a, edge_b = o.polygon[1] - o.polygon[0], o.polygon[2] - o.polygon[1]
        box = [
            *o.polygon.mean(axis=0),
            np.arctan2(edge_a[1], edge_a[0]),
            np.linalg.norm(edge_a),
            np.linalg.norm(edge_b),
        ]
        assert o.valid is not None
        assert not boxes_overlap(ego[o.valid], np.array(box)).any(), o.id


# ---------------------------------------------------------------------------------------------
# Lyft
# ---------------------------------------------------------------------------------------------
def test_lyft_frames_ego_and_agents(lyft_scene: Scene) -> None:
    scene, tr = lyft_scene, lyft_scene.tracks
    assert scene.source == "lyft" and scene.scene_id == "single_scene/0"
    assert scene.num_frames >= 100
    np.testing.assert_allclose(np.diff(scene.timestamps), 0.1, atol=2e-3)
    e = tr.ego_index
    assert tr.ego_id == "ego" and tr.valid[e].all()
    np.testing.assert_allclose(tr.sizes[e], [4.87, 1.85])
    others = np.delete(tr.valid, e, axis=0)
    assert (others.sum(axis=0) > 0).mean() >= 0.9
    assert others.sum(axis=0).mean() >= 20
    speed = np.hypot(tr.states[e, :, 3], tr.states[e, :, 4])
    assert 1.0 < speed.max() < 30.0
    step = np.diff(tr.states[e, :, :2], axis=0)
    moving = np.linalg.norm(step, axis=1) > 0.2
    travel = np.arctan2(step[moving, 1], step[moving, 0])
    assert moving.sum() >= 100
    assert _angle_diff(travel, tr.states[e, :-1][moving, 2]).max() < 0.1
    # cars: heading along their own motion, logged velocity matching it
    cars = np.flatnonzero(tr.types == AGENT_TYPES.index("vehicle"))
    cars = cars[cars != e]
    n, k = np.nonzero(tr.valid[cars, :-1] & tr.valid[cars, 1:])
    d = tr.states[cars[n], k + 1, :2] - tr.states[cars[n], k, :2]
    fast = np.linalg.norm(d, axis=1) > 0.5
    assert fast.sum() > 100
    err = _angle_diff(np.arctan2(d[fast, 1], d[fast, 0]), tr.states[cars[n], k, 2][fast])
    assert np.median(err) < 0.1
    types = {AGENT_TYPES[t].value for t in tr.types}
    assert {"vehicle", "pedestrian", "cyclist", "unknown"} <= types
    m = scene.map
    assert not (m.lanes or m.crosswalks or m.traffic_lights or m.static_obstacles)


def test_lyft_empty_map_falls_back_to_the_ego_heading(lyft_scene: Scene) -> None:
    k = frames_with_history(lyft_scene)[0]
    doc = extract_request(lyft_scene, k)
    (route,) = doc["map"]["route"]
    assert route["id"] == "ego-heading"
    line = np.array(route["centerline"])
    heading = np.arctan2(*(line[-1] - line[0])[::-1])
    assert _angle_diff(heading, lyft_scene.tracks.states[-1, k, 2]) < 1e-9


def _write_synthetic_zarr(path: Path, scene_frames: tuple[int, int] = (0, 3)) -> None:
    """3 frames: ego at (10 k, 0) heading +45 deg; agent 7 (a car) on frames 0-2, agent 9 (a
    pedestrian) on frame 1 only."""
    root = zarr.open_group(str(path), mode="w")
    scenes = np.zeros(
        1,
        dtype=[
            ("frame_index_interval", "<i8", (2,)),
            ("host", "<U16"),
            ("start_time", "<i8"),
            ("end_time", "<i8"),
        ],
    )
    scenes["frame_index_interval"] = [scene_frames]
    scenes["host"] = "host-x"
    frames = np.zeros(
        3,
        dtype=[
            ("timestamp", "<i8"),
            ("agent_index_interval", "<i8", (2,)),
            ("traffic_light_faces_index_interval", "<i8", (2,)),
            ("ego_translation", "<f8", (3,)),
            ("ego_rotation", "<f8", (3, 3)),
        ],
    )
    frames["timestamp"] = 5_000_000_000 + np.arange(3) * 100_000_000
    frames["agent_index_interval"] = [[0, 1], [1, 3], [3, 4]]
    frames["ego_translation"] = np.c_[10.0 * np.arange(3), np.zeros(3), np.zeros(3)]
    c = s = np.sqrt(0.5)
    frames["ego_rotation"] = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])
    agents = np.zeros(
        4,
        dtype=[
            ("centroid", "<f8", (2,)),
            ("extent", "<f4", (3,)),
            ("yaw", "<f4"),
            ("velocity", "<f4", (2,)),
            ("track_id", "<u8"),
            ("label_probabilities", "<f4", (17,)),
        ],
    )
    agents["track_id"] = [7, 7, 9, 7]
    agents["centroid"] = [[0, 10], [2, 10], [5, 5], [4, 10]]
    agents["extent"] = [[4, 2, 1.5], [4.2, 2, 1.5], [0.5, 0.5, 1.7], [4.4, 2, 1.5]]
    agents["yaw"] = [0.0, 0.0, 1.0, 0.0]
    agents["velocity"] = [[0, 0], [20, 0], [0, 0], [20, 0]]
    agents["label_probabilities"][[0, 1, 3], 3] = 1.0  # CAR
    agents["label_probabilities"][2, 14] = 1.0  # PEDESTRIAN
    lights = np.zeros(
        0,
        dtype=[
            ("face_id", "<U16"),
            ("traffic_light_id", "<U16"),
            ("traffic_light_face_status", "<f4", (3,)),
        ],
    )
    for name, data in (("scenes", scenes), ("frames", frames), ("agents", agents)):
        root.create_dataset(name, data=data, chunks=(2,))
    root.create_dataset("traffic_light_faces", data=lights, chunks=(10,))


def test_synthetic_lyft_store(tmp_path: Path) -> None:
    _write_synthetic_zarr(tmp_path / "s.zarr")
    scene = read_lyft_zarr(tmp_path / "s.zarr")
    tr = scene.tracks
    assert scene.num_frames == 3 and tr.track_ids == ["7", "9", "ego"]
    np.testing.assert_allclose(scene.timestamps, [0.0, 0.1, 0.2])
    e = tr.ego_index
    np.testing.assert_allclose(tr.states[e, :, 2], np.pi / 4)
    np.testing.assert_allclose(tr.states[e, :, 3:], [[100, 0]] * 3, atol=1e-9)
    car = tr.states[0]
    np.testing.assert_allclose(car[:, :2], [[0, 10], [2, 10], [4, 10]])
    # logged (0, 0) on the first row is replaced by the finite difference; the others are logged
    np.testing.assert_allclose(car[:, 3:], [[20, 0], [20, 0], [20, 0]], atol=1e-5)
    np.testing.assert_allclose(tr.sizes[0], [4.2, 2.0], rtol=1e-6)
    np.testing.assert_array_equal(tr.valid[1], [False, True, False])
    assert [AGENT_TYPES[t].value for t in tr.types] == ["vehicle", "pedestrian", "vehicle"]
    assert scene.meta["host"] == "host-x" and scene.meta["active_light_faces"] == [0, 0, 0]


# ---------------------------------------------------------------------------------------------
# Every source through the one extraction path
# ---------------------------------------------------------------------------------------------
def test_logged_ego_future_never_collides(any_scene: Scene) -> None:
    """Replaying the logged ego future against the logged agents must give no collision: an
    overlap here means a frame, heading or size bug (no residual on the three samples)."""
    scene, tr = any_scene, any_scene.tracks
    ks = frames_with_history(scene)
    assert len(ks) >= 50
    truths = [extract_truth(scene, k) for k in ks]
    M = max(len(t.agent_ids) for t in truths)
    B, H = len(ks), truths[0].t.size
    agents = np.zeros((B, M, H, 5))
    agents[..., 3:] = 1.0
    mask = np.zeros((B, M, H), dtype=bool)
    for b, t in enumerate(truths):
        assert t.ego_valid.all()
        agents[b, : len(t.agent_ids)] = t.agent_boxes
        mask[b, : len(t.agent_ids)] = t.agent_valid
    ego = np.stack([t.ego for t in truths])  # (B, H, 5)
    flags = collision_rates(
        ego[..., :2],
        ego[..., 2],
        np.broadcast_to(tr.sizes[tr.ego_index], (B, 2)),
        agents[..., :2],
        agents[..., 2],
        agents[..., 3:].max(axis=2),  # (B, M, 2): sizes are per agent, zero where invalid
        mask,
        horizons_s=(1.0, 2.0, 3.0),
        dt=scene.dt,
    )
    hits = [ks[b] for b in np.flatnonzero(flags[3.0])]
    assert hits == [], f"{scene.source}: logged ego future collides at frames {hits}"
    assert mask.any()  # there were agents to collide with


def test_every_request_validates(any_scene: Scene) -> None:
    ks = frames_with_history(any_scene, horizon=None)
    assert len(ks) >= 50
    for k in ks:
        doc = extract_request(any_scene, k)
        json.dumps(doc, allow_nan=False)
        req = parse_request(doc)
        assert req.ego.states[-1][0] == 0.0 and len(req.ego.states) == 16
        assert req.map.route


def test_draw_frame_writes_a_png(any_scene: Scene, tmp_path: Path) -> None:
    pytest.importorskip("matplotlib")
    from riskmap.draw import draw_frame

    k = frames_with_history(any_scene)[10]
    out = draw_frame(any_scene, k, tmp_path / "frames" / f"{any_scene.source}.png")
    assert out == tmp_path / "frames" / f"{any_scene.source}.png"
    data = out.read_bytes()
    assert data[:8] == PNG_MAGIC and len(data) > 20_000


def test_draw_frame_synthetic_and_bad_frame(tmp_path: Path) -> None:
    pytest.importorskip("matplotlib")
    from riskmap.draw import draw_frame

    _write_synthetic_log(tmp_path / "log")
    scene = read_av2_sensor_log(tmp_path / "log")
    states = np.array([0, 0, 0, 1, 1, 2, 2, 2, 3, 3])  # red, yellow, green, unknown
    scene.map.traffic_lights.append(TrafficLight("tl", [[-2.0, 15.0], [2.0, 15.0]], states))
    request = extract_request(scene, 3, history=4)
    out = draw_frame(scene, 3, tmp_path / "f.png", radius=20.0, request=request)
    assert out.read_bytes()[:8] == PNG_MAGIC
    with pytest.raises(SceneError, match="frame 10 outside"):
        draw_frame(scene, 10, tmp_path / "g.png")


# ---------------------------------------------------------------------------------------------
# Errors: AV2 sensor
# ---------------------------------------------------------------------------------------------
@pytest.fixture
def sensor_copy(av2_sensor_dir: Path, tmp_path: Path) -> Path:
    return _writable_copy(av2_sensor_dir, tmp_path / "log")


@pytest.mark.parametrize("name", [ANN, POSES])
def test_sensor_truncated_feather_names_the_file(sensor_copy: Path, name: str) -> None:
    _truncate(sensor_copy / name)
    with pytest.raises(SceneError, match=rf"{name}: cannot read feather"):
        read_av2_sensor_log(sensor_copy)


@pytest.mark.parametrize(("name", "column"), [(ANN, "tx_m"), (ANN, "category"), (POSES, "qz")])
def test_sensor_missing_column_names_file_and_column(
    sensor_copy: Path, name: str, column: str
) -> None:
    path = sensor_copy / name
    feather.write_feather(feather.read_table(path).drop([column]), path)
    with pytest.raises(SceneError, match=rf"{name}: missing column\(s\) {column}"):
        read_av2_sensor_log(sensor_copy)


def test_sensor_empty_tables_and_no_ego(sensor_copy: Path) -> None:
    ann, poses = sensor_copy / ANN, sensor_copy / POSES
    full = feather.read_table(ann)
    feather.write_feather(full.slice(0, 0), ann)
    with pytest.raises(SceneError, match=rf"{ANN}: the table has no rows"):
        read_av2_sensor_log(sensor_copy)
    feather.write_feather(full, ann)
    # ego poses that stop after 0.5 s cannot place the later annotations: no ego there
    feather.write_feather(feather.read_table(poses).slice(0, 100), poses)
    with pytest.raises(SceneError, match=rf"{POSES}: ego poses .* do not cover"):
        read_av2_sensor_log(sensor_copy)
    poses.unlink()
    with pytest.raises(SceneError, match=rf"{POSES}: file not found"):
        read_av2_sensor_log(sensor_copy)


def test_sensor_nulls_and_bad_map(sensor_copy: Path) -> None:
    ann = sensor_copy / ANN
    table = feather.read_table(ann)
    tx = table.column("tx_m").to_pylist()
    tx[3] = None
    idx = table.column_names.index("tx_m")
    feather.write_feather(table.set_column(idx, "tx_m", pa.array(tx, pa.float64())), ann)
    with pytest.raises(SceneError, match=rf"{ANN}: column tx_m has 1 null"):
        read_av2_sensor_log(sensor_copy)
    feather.write_feather(table, ann)
    (map_json,) = (sensor_copy / "map").glob("log_map_archive_*.json")
    _truncate(map_json, 0.3)
    with pytest.raises(SceneError, match=rf"{map_json.name}: not valid JSON"):
        read_av2_sensor_log(sensor_copy)
    map_json.unlink()
    with pytest.raises(SceneError, match=r"log_map_archive_\*\.json"):
        read_av2_sensor_log(sensor_copy)
    with pytest.raises(SceneError, match="not a sensor log folder"):
        read_av2_sensor_log(sensor_copy / "nowhere")


# ---------------------------------------------------------------------------------------------
# Errors: Lyft
# ---------------------------------------------------------------------------------------------
@pytest.fixture
def lyft_copy(lyft_zarr: Path, tmp_path: Path) -> Path:
    return _writable_copy(lyft_zarr, tmp_path / "scene.zarr")


@pytest.mark.parametrize("chunk", ["agents/0", "agents/1", "frames/0", "scenes/0"])
def test_lyft_truncated_chunk_names_the_array(lyft_copy: Path, chunk: str) -> None:
    _truncate(lyft_copy / chunk)
    array = chunk.split("/")[0]
    with pytest.raises(SceneError, match=rf"scene\.zarr/{array}: cannot decode"):
        read_lyft_zarr(lyft_copy)


def test_lyft_deleted_chunk_is_not_read_as_zeros(lyft_copy: Path) -> None:
    (lyft_copy / "agents" / "1").unlink()
    with pytest.raises(SceneError, match=r"scene\.zarr/agents: chunk file\(s\) 1 missing"):
        read_lyft_zarr(lyft_copy)


def test_lyft_missing_zarray(lyft_copy: Path) -> None:
    (lyft_copy / "frames" / ".zarray").unlink()
    with pytest.raises(SceneError, match=r"scene\.zarr/frames: array missing"):
        read_lyft_zarr(lyft_copy)


def test_lyft_corrupt_zarray_names_the_array(lyft_copy: Path) -> None:
    _truncate(lyft_copy / "agents" / ".zarray")
    with pytest.raises(SceneError, match=r"scene\.zarr/agents: unreadable array metadata"):
        read_lyft_zarr(lyft_copy)


def test_lyft_missing_field(lyft_copy: Path) -> None:
    root = zarr.open_group(str(lyft_copy), mode="a")
    agents = root["agents"][:]
    keep = [n for n in agents.dtype.names if n != "yaw"]
    slim = np.empty(agents.shape, dtype=[(n, agents.dtype[n]) for n in keep])
    for n in keep:
        slim[n] = agents[n]
    del root["agents"]
    root.create_dataset("agents", data=slim, chunks=(20000,))
    with pytest.raises(SceneError, match=r"scene\.zarr/agents: missing field\(s\) yaw"):
        read_lyft_zarr(lyft_copy)


def test_lyft_empty_array_and_scene_without_ego(lyft_copy: Path) -> None:
    with pytest.raises(SceneError, match=r"scene\.zarr/scenes: scene 3 outside 0\.\.0"):
        read_lyft_zarr(lyft_copy, scene_index=3)
    root = zarr.open_group(str(lyft_copy), mode="a")
    scenes = root["scenes"][:]
    scenes["frame_index_interval"][0] = [5, 5]
    root["scenes"][:] = scenes
    with pytest.raises(SceneError, match=r"scene\.zarr/scenes: scene 0 has no frames \(no ego\)"):
        read_lyft_zarr(lyft_copy)
    frames = root["frames"][:]
    frames["ego_rotation"][7] = 0.0
    root["frames"][:] = frames
    scenes["frame_index_interval"][0] = [0, 248]
    root["scenes"][:] = scenes
    with pytest.raises(SceneError, match=r"scene\.zarr/frames: zero ego_rotation"):
        read_lyft_zarr(lyft_copy)
    del root["agents"]
    root.create_dataset("agents", data=root["scenes"][:0], chunks=(10,))
    with pytest.raises(SceneError, match=r"scene\.zarr/agents: missing field"):
        read_lyft_zarr(lyft_copy)
    del root["frames"]
    root.create_dataset("frames", data=frames[:0], chunks=(10,))
    with pytest.raises(SceneError, match=r"scene\.zarr/frames: empty"):
        read_lyft_zarr(lyft_copy)


def test_lyft_not_a_store(tmp_path: Path) -> None:
    with pytest.raises(SceneError, match="not a zarr store folder"):
        read_lyft_zarr(tmp_path / "missing.zarr")
    (tmp_path / "empty.zarr").mkdir()
    with pytest.raises(SceneError, match=r"empty\.zarr: not a readable zarr v2 group"):
        read_lyft_zarr(tmp_path / "empty.zarr")


def test_synthetic_lyft_scene_interval_out_of_range(tmp_path: Path) -> None:
    _write_synthetic_zarr(tmp_path / "s.zarr", scene_frames=(0, 9))
    with pytest.raises(SceneError, match=r"s\.zarr/scenes: frame_index_interval \[0, 9\)"):
        read_lyft_zarr(tmp_path / "s.zarr")


def test_route_length_does_not_depend_on_the_logged_future(sensor_scene: Scene) -> None:
    """The route lines reach max(speed, 10 m/s) x 3 s + 30 m from the current speed alone: with
    the ego's logged future replaced by a stop where it is, route[0] is as long (its length had
    tracked the logged 3 s travel, correlation 0.9999: a leak into every learner)."""
    import copy

    from riskmap.extract import ROUTE_BEHIND_M

    k = frames_with_history(sensor_scene)[0]
    stopped = copy.deepcopy(sensor_scene)
    e = stopped.tracks.ego_index
    stopped.tracks.states[e, k + 1 :, :2] = stopped.tracks.states[e, k, :2]

    def length(scene: Scene) -> float:
        line = np.asarray(extract_request(scene, k)["map"]["route"][0]["centerline"])
        return float(np.linalg.norm(np.diff(line, axis=0), axis=1).sum())

    speed = float(np.hypot(*sensor_scene.tracks.states[e, k, 3:5]))
    want = max(speed, 10.0) * 3.0 + 30.0 + ROUTE_BEHIND_M
    assert length(stopped) == pytest.approx(length(sensor_scene), abs=1.0)
    assert want - ROUTE_BEHIND_M - 1.0 <= length(sensor_scene) <= want + 1.0
