"""The on-disk dataset (``riskmap.dataset``) and ``riskmap-data`` (``riskmap.data_cli``).

A synthetic three-lane scene (a red light, a parked car, one lane change) pins the window cut,
the targets, the flags and the determinism without any data; the shared AV2 sample (skipped where
``../shared/data`` is absent) checks a real log end to end through the command line; a tiny SUMO
generation (skipped without libsumo / ``riskmap.sim``) checks that simulation output is
reproducible byte for byte.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from riskmap.context import DrivingContext
from riskmap.data_cli import main as cli_main
from riskmap.data_cli import quick_seeds
from riskmap.dataset import (
    ARRAY_DTYPES,
    FEATURE_DTYPES,
    SPLITS,
    DatasetError,
    DatasetReader,
    DatasetWriter,
    MapIndex,
    SourceScene,
    WindowConfig,
    array_shapes,
    crop_scene,
    hash_arrays,
    set_ego,
    store_features,
    sumo_split,
    vehicle_tracks,
    write_scenes,
)
from riskmap.extract import extract_request, extract_truth, frames_with_history, window_frames
from riskmap.features import featurize
from riskmap.scene import Lane, Scene, SceneMap, StaticObstacle, Tracks, TrafficLight

K = 120
DT = 0.1
LANE_W = 3.5


# ---------------------------------------------------------------------------------------------
# A synthetic scene
# ---------------------------------------------------------------------------------------------
def _lanes() -> list[Lane]:
    """Three parallel lanes along +x (y = 0, 3.5, 7), 50 m segments from x = -60 to 340."""
    out = []
    xs = np.arange(-60.0, 341.0, 50.0)
    for lane in range(3):
        y = lane * LANE_W
        for i in range(len(xs) - 1):
            out.append(
                Lane(
                    id=f"L{lane}_{i}",
                    centerline=np.linspace([xs[i], y], [xs[i + 1], y], 11),
                    successors=[f"L{lane}_{i + 1}"] if i + 2 < len(xs) else [],
                    left_id=f"L{lane + 1}_{i}" if lane < 2 else None,
                    right_id=f"L{lane - 1}_{i}" if lane > 0 else None,
                    speed_limit=13.9,
                )
            )
    return out


def _straight(x0: float, y: float, v: float) -> np.ndarray:
    t = DT * np.arange(K)
    return np.stack([x0 + v * t, np.full(K, y), np.zeros(K), np.full(K, v), np.zeros(K)], -1)


def _lane_change(x0: float, v: float, t0: float, dur: float) -> np.ndarray:
    """Lane 0 -> lane 1 between t0 and t0 + dur (smoothstep), constant speed along x."""
    t = DT * np.arange(K)
    u = np.clip((t - t0) / dur, 0.0, 1.0)
    y = LANE_W * (3 * u**2 - 2 * u**3)
    vy = np.where((t > t0) & (t < t0 + dur), LANE_W * 6 * u * (1 - u) / dur, 0.0)
    x = x0 + v * t
    return np.stack([x, y, np.arctan2(vy, v), np.full(K, v), vy], -1)


def synthetic_scene(scene_id: str = "synthetic", shift: float = 0.0) -> Scene:
    """Five vehicles (ego 0 in lane 0 at 10 m/s from x = 0; vehicle 3 changes lane at 5-8 s;
    vehicle 4 appears at frame 30), a pedestrian, a stop line across lane 0 at x = 100 (red for
    the first 8 s, then green) and a parked car at (60, -3.5). ``shift`` moves every vehicle
    start by that many metres (another 'network')."""
    states = [
        _straight(0.0 + shift, 0.0, 10.0),
        _straight(20.0 + shift, LANE_W, 8.0),
        _straight(-10.0 + shift, 2 * LANE_W, 12.0),
        _lane_change(-30.0 + shift, 11.0, 5.0, 3.0),
        _straight(-40.0 + shift, LANE_W, 9.0),
        np.stack(
            [
                5 + 1.4 * DT * np.arange(K),
                np.full(K, -6.0),
                np.zeros(K),
                np.full(K, 1.4),
                np.zeros(K),
            ],
            -1,
        ),
    ]
    valid = np.ones((6, K), dtype=bool)
    valid[4, :30] = False
    tracks = Tracks(
        track_ids=["ego", "v1", "v2", "v3", "v4", "ped"],
        states=np.stack(states),
        valid=valid,
        sizes=np.array([[4.5, 2.0]] * 5 + [[0.6, 0.6]]),
        types=np.array([0, 0, 0, 0, 0, 1]),
        ego_index=0,
    )
    light = TrafficLight(
        "tl0", np.array([[100.0, -1.75], [100.0, 1.75]]), np.r_[np.zeros(80), np.full(40, 2)]
    )
    parked = StaticObstacle(
        "parked", np.array([[57.75, -4.5], [62.25, -4.5], [62.25, -2.5], [57.75, -2.5]])
    )
    scene_map = SceneMap(lanes=_lanes(), traffic_lights=[light], static_obstacles=[parked])
    return Scene(scene_id, "sumo", DT * np.arange(K), tracks, scene_map)


def _write(root: Path, scenes: list[tuple[str, Scene]], processes: int = 1, **kw: object) -> dict:
    """A dataset of (split, scene) pairs, every vehicle as ego, stride 5."""
    writer = DatasetWriter(root, WindowConfig(stride=5), overwrite=True, **kw)  # type: ignore[arg-type]
    items = []
    for split, scene in scenes:
        sid = writer.add_source(scene.scene_id, kind="synthetic", split=split)
        items.append(SourceScene(sid, scene, vehicle_tracks(scene)))
    write_scenes(writer, items, processes=processes)
    return writer.close(split_rule="test")


@pytest.fixture(scope="module")
def synth(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict]:
    root = tmp_path_factory.mktemp("synth") / "ds"
    scenes = [
        ("train", synthetic_scene("net-a")),
        ("train", synthetic_scene("net-b", shift=7.0)),
        ("val", synthetic_scene("net-c", shift=3.0)),
        ("test", synthetic_scene("net-d", shift=-5.0)),
    ]
    return root, _write(root, scenes, request_every={"train": 3})


# ---------------------------------------------------------------------------------------------
# Synthetic
# ---------------------------------------------------------------------------------------------
def test_window_frames_follow_frames_with_history() -> None:
    scene = synthetic_scene()
    for e in vehicle_tracks(scene):
        expect = [k for k in frames_with_history(set_ego(scene, e)) if k % 5 == 0]
        assert window_frames(scene.tracks.valid[e], 16, 30, 5) == expect
    assert window_frames(scene.tracks.valid[4], 16, 30, 5)[0] == 45  # appears at frame 30


def test_cropping_the_map_leaves_every_request_unchanged() -> None:
    scene = synthetic_scene()
    index = MapIndex.of(scene)
    cropped = 0
    for e in vehicle_tracks(scene):
        ego = set_ego(scene, e)
        for k in window_frames(scene.tracks.valid[e], 16, 30, 5):
            small = crop_scene(ego, k, 80.0, index)
            cropped += len(small.map.lanes) < len(scene.map.lanes)
            assert extract_request(small, k) == extract_request(ego, k), (e, k)
    assert cropped > 30  # the 400 m road is longer than the 150 m lane crop


def test_same_scenes_give_identical_bytes_with_any_process_count(
    synth: tuple[Path, dict], tmp_path: Path
) -> None:
    root, _ = synth
    scenes = [
        ("train", synthetic_scene("net-a")),
        ("train", synthetic_scene("net-b", shift=7.0)),
        ("val", synthetic_scene("net-c", shift=3.0)),
        ("test", synthetic_scene("net-d", shift=-5.0)),
    ]
    _write(tmp_path / "again", scenes, processes=2, request_every={"train": 3})
    assert hash_arrays(tmp_path / "again") == hash_arrays(root)
    # a different input changes the fingerprint
    scenes[0] = ("train", synthetic_scene("net-a", shift=0.5))
    _write(tmp_path / "other", scenes, request_every={"train": 3})
    assert hash_arrays(tmp_path / "other") != hash_arrays(root)


def test_manifest_counts_equal_shard_lengths(synth: tuple[Path, dict]) -> None:
    root, manifest = synth
    on_disk = json.loads((root / "manifest.json").read_text())
    assert on_disk["counts"] == manifest["counts"]
    reader = DatasetReader(root)
    shapes = array_shapes(WindowConfig())
    total = 0
    for split in SPLITS:
        n = 0
        for i, sh in enumerate(reader.shards(split)):
            arrays = reader.shard_arrays(split, i)
            for key, a in arrays.items():
                assert isinstance(a, np.memmap), key
                assert a.shape == (sh["windows"], *shapes[key]) and a.dtype == ARRAY_DTYPES[key]
            n += sh["windows"]
            assert (np.asarray(arrays["source_id"]) == sh["source_id"]).all()
        assert n == manifest["counts"][split] == reader.num_windows(split)
        total += n
    per_source = {s["name"]: s["windows"] for s in manifest["sources"]}
    assert sum(per_source.values()) == total == manifest["statistics"]["all"]["windows"]
    # every vehicle with a full window at frames 15, 20, ..., 85 (vehicle 4 from frame 45)
    assert per_source["net-a"] == 4 * 15 + 9
    # stored requests: every 3rd train window, every val/test window
    assert manifest["splits"]["val"]["requests"] == manifest["counts"]["val"]
    assert manifest["splits"]["train"]["requests"] == 2 * len(range(0, 69, 3))


def test_stored_requests_rebuild_the_stored_features(synth: tuple[Path, dict]) -> None:
    root, _ = synth
    reader = DatasetReader(root)
    checked = 0
    for split in SPLITS:
        for i, stored in reader.iter_requests(split):
            row = reader.window(split, i)
            assert stored.frame == row["frame"] and stored.ego_track == row["ego_track"]
            feats = store_features(featurize(DrivingContext.from_request(stored.request)))
            for key in FEATURE_DTYPES:
                np.testing.assert_array_equal(feats[key], row[key], err_msg=key)
            # the float16 copy is close to the float32 features
            exact = featurize(stored.context())
            np.testing.assert_allclose(row["agents"], exact["agents"], atol=0.06, rtol=2e-3)
            # the stored truth is the logged future
            scene = set_ego(
                synthetic_scene(stored.scene_id, _SHIFTS[stored.scene_id]), stored.ego_track
            )
            truth = extract_truth(scene, stored.frame)
            np.testing.assert_array_equal(stored.truth.ego, truth.ego)
            assert set(stored.truth.agent_ids) <= set(truth.agent_ids)
            checked += 1
    assert checked == sum(DatasetReader(root).manifest["splits"][s]["requests"] for s in SPLITS)
    with pytest.raises(KeyError):
        reader.request(
            "train", int(np.setdiff1d(np.arange(10), reader.request_indices("train"))[0])
        )


_SHIFTS = {"net-a": 0.0, "net-b": 7.0, "net-c": 3.0, "net-d": -5.0}


def test_splits_never_share_a_source(synth: tuple[Path, dict]) -> None:
    root, manifest = synth
    reader = DatasetReader(root)
    ids = {s: set(np.unique(reader.column(s, "source_id")).tolist()) for s in SPLITS}
    assert ids["train"] and ids["val"] and ids["test"]
    assert not ids["train"] & ids["val"] and not ids["train"] & ids["test"]
    assert not ids["val"] & ids["test"]
    for s in SPLITS:
        assert {manifest["sources"][i]["split"] for i in ids[s]} == {s}


def test_targets_line_up_with_the_features(synth: tuple[Path, dict]) -> None:
    reader = DatasetReader(DatasetReader(synth[0]).root)
    w = reader.read("train", 0, reader.num_windows("train"))
    # agents: the first future point is one step from the last history point
    a_last = w["agents"][:, :, -1, :2].astype(np.float32)
    v_last = w["agents"][:, :, -1, 4:6].astype(np.float32)
    ok = w["agents_mask"][:, :, -1] & w["agent_future_mask"][:, :, 0]
    assert ok.sum() > 100
    gap = np.linalg.norm(w["agent_future"][:, :, 0] - a_last, axis=-1)[ok]
    step = np.linalg.norm(v_last, axis=-1)[ok] * DT
    assert np.abs(gap - step).max() < 0.2
    # padding rows have no future
    assert not w["agent_future_mask"][w["agent_index"] < 0].any()
    # the ego: origin at t = 0, then along +x at its speed
    np.testing.assert_allclose(w["ego"][:, -1, :2], 0.0, atol=1e-3)
    assert w["ego_future_mask"].all()
    np.testing.assert_allclose(
        np.linalg.norm(w["ego_future"][:, 0, :2], axis=-1), w["ego_speed"] * DT, atol=0.05
    )
    np.testing.assert_allclose(
        np.linalg.norm(w["ego_future"][:, 0, 3:5], axis=-1), w["ego_speed"], atol=0.5
    )


def test_flags_red_light_obstacle_and_lane_change(synth: tuple[Path, dict]) -> None:
    reader = DatasetReader(synth[0])
    net_a = next(s["id"] for s in reader.manifest["sources"] if s["name"] == "net-a")
    w = reader.read("train", 0, reader.num_windows("train"))
    sel = w["source_id"] == net_a

    def frames(flag: str, ego: int) -> set[int]:
        m = sel & (w["ego_track"] == ego) & w[flag]
        return set(w["frame"][m].tolist())

    assert {65, 70, 75} <= frames("red_light_ahead", 0) <= {60, 65, 70, 75}
    assert all(not frames("red_light_ahead", e) for e in (1, 2, 4))
    assert frames("obstacle_near", 0) == set(range(30, 90, 5))
    assert {40, 45, 50, 55, 60} <= frames("lane_change", 3) <= set(range(35, 65, 5))
    assert all(not frames("lane_change", e) for e in (0, 1, 2, 4))
    st = reader.manifest["statistics"]["train"]
    assert 0 < st["share_lane_change"] < 0.2 and 0 < st["share_red_light_ahead_40m"] < 0.2
    assert st["agents_per_window"]["max"] == 5  # 4 other vehicles + the pedestrian
    assert st["ego_speed_mps"]["p50"] == pytest.approx(10.0, abs=1.01)


def test_writer_and_reader_errors(tmp_path: Path, synth: tuple[Path, dict]) -> None:
    with pytest.raises(DatasetError, match="not empty"):
        DatasetWriter(synth[0])
    with pytest.raises(DatasetError, match="no manifest"):
        DatasetReader(tmp_path)
    (tmp_path / "notes.txt").write_text("keep me")
    with pytest.raises(DatasetError, match="refusing"):
        DatasetWriter(tmp_path, overwrite=True)
    assert (tmp_path / "notes.txt").exists()
    w = DatasetWriter(tmp_path / "x")
    with pytest.raises(DatasetError, match="split"):
        w.add_source("a", "sumo", "training")
    assert [sumo_split(s) for s in range(10)] == ["train"] * 8 + ["val", "test"]
    assert quick_seeds(3) == [3, 8, 9] and quick_seeds(9) == [10, 18, 9]


def test_stats_command(synth: tuple[Path, dict], capsys: pytest.CaptureFixture[str]) -> None:
    assert cli_main(["stats", str(synth[0])]) == 0
    out = capsys.readouterr().out
    assert "train:      138 windows" in out and "share red/yellow light" in out
    assert cli_main(["stats", str(synth[0] / "nowhere")]) == 2


# ---------------------------------------------------------------------------------------------
# Real data: the AV2 sample through the command line
# ---------------------------------------------------------------------------------------------
def test_av2_convert_is_reproducible_and_rebuilds(av2_scenario_dir: Path, tmp_path: Path) -> None:
    args = ["convert", "--source", "av2-motion", str(av2_scenario_dir), "--stride", "2"]
    assert cli_main([*args, "--out", str(tmp_path / "a")]) == 0
    assert cli_main([*args, "--out", str(tmp_path / "b"), "--processes", "2"]) == 0
    assert hash_arrays(tmp_path / "a") == hash_arrays(tmp_path / "b")
    reader = DatasetReader(tmp_path / "a")
    assert reader.splits == ["test"] and reader.num_windows("test") == 32  # frames 16, 18 ... 78
    src = reader.manifest["sources"][0]
    assert src["kind"] == "av2-motion" and src["split"] == "test"
    idx = reader.request_indices("test")
    assert len(idx) == 32
    for i in idx[::8]:
        stored = reader.request("test", int(i))
        row = reader.window("test", int(i))
        feats = store_features(featurize(stored.context()))
        for key in FEATURE_DTYPES:
            np.testing.assert_array_equal(feats[key], row[key], err_msg=key)
    w = reader.read("test", 0, 32)
    ok = w["agents_mask"][:, :, -1] & w["agent_future_mask"][:, :, 0]
    gap = np.linalg.norm(w["agent_future"][:, :, 0] - w["agents"][:, :, -1, :2], axis=-1)
    assert ok.sum() > 200 and np.percentile(gap[ok], 99) < 3.0


REAL = {
    "av2-sensor": ("av2", "sensor_logs", "adcf7d18-0510-35b0-a2fa-b4cea13a6d76"),
    "lyft": ("lyft", "single_scene.zarr"),
}


@pytest.mark.parametrize("source", sorted(REAL))
def test_other_real_sources_convert(shared_data: Path, tmp_path: Path, source: str) -> None:
    path = shared_data.joinpath(*REAL[source])
    if not path.exists():
        pytest.skip(f"{path} is absent")
    args = ["convert", "--source", source, str(path), "--out", str(tmp_path / "d")]
    assert cli_main([*args, "--stride", "10", "--split", "val"]) == 0
    reader = DatasetReader(tmp_path / "d")
    assert reader.splits == ["val"] and reader.num_windows("val") > 5
    i = int(reader.request_indices("val")[-1])
    stored, row = reader.request("val", i), reader.window("val", i)
    feats = store_features(featurize(stored.context()))
    for key in FEATURE_DTYPES:
        np.testing.assert_array_equal(feats[key], row[key], err_msg=key)
    assert cli_main(args) == 2  # the directory exists: refused without --overwrite


def test_draw_command(av2_scenario_dir: Path, tmp_path: Path) -> None:
    pytest.importorskip("matplotlib", reason="drawing needs matplotlib")
    png = tmp_path / "f.png"
    args = ["draw", "--source", "av2-motion", str(av2_scenario_dir), "--out", str(png)]
    assert cli_main([*args, "--frame", "40"]) == 0
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert cli_main([*args, "--frame", "999"]) == 2  # outside the scene


def test_convert_errors_exit_2(
    av2_scenario_dir: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = ["--out", str(tmp_path / "o")]
    assert cli_main(["convert", "--source", "av2-motion", str(tmp_path / "none"), *out]) == 2
    assert "no such file" in capsys.readouterr().err
    bad = tmp_path / "bad"
    shutil.copytree(av2_scenario_dir, bad)
    table = next(bad.glob("scenario_*.parquet"))
    table.write_bytes(table.read_bytes()[:1000])
    assert cli_main(["convert", "--source", "av2-motion", str(bad), *out]) == 2
    assert table.name in capsys.readouterr().err


# ---------------------------------------------------------------------------------------------
# SUMO: a tiny generation, twice
# ---------------------------------------------------------------------------------------------
def _sim_or_skip():
    pytest.importorskip("libsumo", reason="libsumo is not installed (the 'sim' extra)")
    try:
        import riskmap.sim as sim
    except Exception as exc:  # absent or broken
        pytest.skip(f"riskmap.sim is not importable: {exc}")
    return sim


def test_tiny_sumo_generation_is_reproducible(tmp_path: Path) -> None:
    sim = _sim_or_skip()
    config = sim.SimConfig(warmup_s=20.0, duration_s=8.0)
    hashes = []
    for run in ("a", "b"):
        scenes = list(
            sim.generate_scenes(
                [8], tmp_path / f"work-{run}", processes=1, progress=False, config=config
            )
        )
        writer = DatasetWriter(tmp_path / run, WindowConfig(stride=10))
        sid = writer.add_source("sumo-00008", kind="sumo", split=sumo_split(8), seed=8)
        items = [SourceScene(sid, s, vehicle_tracks(s)[:12]) for _, s in scenes]
        write_scenes(writer, items, processes=1, retarget=sim.with_ego)
        manifest = writer.close()
        assert manifest["counts"]["val"] > 0
        hashes.append(hash_arrays(tmp_path / run))
    assert hashes[0] == hashes[1]
    # cropping the map around the ego changes nothing in the request
    scene = scenes[0][1]
    index = MapIndex.of(scene)
    for e in vehicle_tracks(scene)[:12]:
        ego = sim.with_ego(scene, e)
        for k in window_frames(scene.tracks.valid[e], 16, 30, 10):
            assert extract_request(crop_scene(ego, k, 80.0, index), k) == extract_request(ego, k)
    reader = DatasetReader(tmp_path / "a")
    i = int(reader.request_indices("val")[0])
    stored, row = reader.request("val", i), reader.window("val", i)
    feats = store_features(featurize(stored.context()))
    for key in FEATURE_DTYPES:
        np.testing.assert_array_equal(feats[key], row[key], err_msg=key)
