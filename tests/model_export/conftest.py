"""Shared fixtures of the model_export tests: a tiny on-disk dataset of synthetic scenes."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from riskmap.dataset import DatasetWriter, SourceScene, WindowConfig, write_scenes
from riskmap.scene import Lane, Scene, SceneMap, Tracks

K = 80


def _scene(scene_id: str, shift: float) -> Scene:
    """Two lanes along +x, four vehicles at constant speed (every one an ego)."""
    lanes = [
        Lane(f"L{j}", np.linspace([-100.0, 3.5 * j], [300.0, 3.5 * j], 41), speed_limit=13.9)
        for j in range(2)
    ]
    t = 0.1 * np.arange(K)
    rows = []
    for i, (x0, y, v) in enumerate([(0, 0, 10), (15, 3.5, 8), (-20, 0, 12), (30, 3.5, 9)]):
        x = x0 + shift * (i + 1) + v * t
        rows.append(np.stack([x, np.full(K, y), np.zeros(K), np.full(K, v), np.zeros(K)], -1))
    tracks = Tracks(
        track_ids=[f"v{i}" for i in range(4)],
        states=np.stack(rows),
        valid=np.ones((4, K), dtype=bool),
        sizes=np.full((4, 2), [4.5, 2.0]),
        types=np.zeros(4, dtype=np.int64),
        ego_index=0,
    )
    return Scene(scene_id, "sumo", t, tracks, SceneMap(lanes=lanes))


@pytest.fixture(scope="session")
def root(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("tinydata") / "ds"
    writer = DatasetWriter(out, WindowConfig(stride=2), shard_size=40)
    items = []
    for name, shift in (("a", 0.0), ("b", 1.0), ("c", 2.0)):
        sid = writer.add_source(name, kind="synthetic", split="train")
        items.append(SourceScene(sid, _scene(name, shift), range(4)))
    sid = writer.add_source("d", kind="synthetic", split="val")
    items.append(SourceScene(sid, _scene("d", 3.0), range(4)))
    write_scenes(writer, items, processes=1, task_size=16)
    writer.close()
    return out


@pytest.fixture(scope="session")
def av2_contexts(av2_scenario_dir: Path) -> list:
    """Driving contexts of every third frame (with 16 history steps) of the real AV2 scenario."""
    from riskmap.context import DrivingContext
    from riskmap.extract import extract_request, frames_with_history
    from riskmap.io.av2 import read_av2_scenario

    scene = read_av2_scenario(av2_scenario_dir)
    frames = frames_with_history(scene, history=16, horizon=None)[::3]
    return [DrivingContext.from_request(extract_request(scene, k)) for k in frames]
