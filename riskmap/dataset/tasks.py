"""Tasks: groups of windows of one source, featurised in a worker process."""

from __future__ import annotations

import lzma
import pickle
import time
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import orjson

from riskmap.dataset.schema import (
    ARRAY_DTYPES,
    RetargetFn,
    WindowConfig,
)
from riskmap.dataset.windows import (
    MapIndex,
    make_window,
    set_ego,
)
from riskmap.errors import RequestError
from riskmap.scene import Scene, SceneError


# ---------------------------------------------------------------------------------------------
# Tasks: groups of windows of one source, featurised in a worker process
# ---------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Task:
    """Windows ``(ego track, frame)`` of one source; ``first_window`` numbers them in the source.

    ``scene`` is the Scene itself (in-process) or the path of its pickle (worker processes).
    """

    source_id: int
    scene: Scene | str
    windows: tuple[tuple[int, int], ...]
    first_window: int
    request_every: int
    cfg: WindowConfig
    retarget: RetargetFn | None = None


@dataclass
class TaskResult:
    """Stacked arrays of a task's windows, its xz block of request lines, and skipped windows."""

    source_id: int
    arrays: dict[str, np.ndarray]
    block: bytes | None
    block_windows: list[int]
    skipped: list[str]
    seconds: float

    @property
    def num_windows(self) -> int:
        return int(self.arrays["frame"].shape[0]) if self.arrays else 0


_SCENE_CACHE: dict[str, Scene] = {}


def _load_scene(ref: Scene | str) -> Scene:
    if isinstance(ref, Scene):
        return ref
    scene = _SCENE_CACHE.get(ref)
    if scene is None:
        with open(ref, "rb") as fh:
            scene = pickle.load(fh)
        while len(_SCENE_CACHE) >= 2:
            _SCENE_CACHE.pop(next(iter(_SCENE_CACHE)))
        _SCENE_CACHE[ref] = scene
    return scene


def run_task(task: Task) -> TaskResult:
    """Featurise the windows of one task (runs in a worker process or inline)."""
    t0 = time.perf_counter()
    base = _load_scene(task.scene)
    retarget = task.retarget or set_ego
    items: list[dict[str, np.ndarray | np.generic]] = []
    lines: list[bytes] = []
    block_windows: list[int] = []
    skipped: list[str] = []
    scene, current = base, base.tracks.ego_index
    index = MapIndex.of(base)
    for j, (ego, k) in enumerate(task.windows):
        if ego != current:
            scene, current = retarget(base, ego), ego
        w = task.first_window + j
        keep = task.request_every > 0 and w % task.request_every == 0
        try:
            win = make_window(scene, k, task.cfg, task.source_id, w, index, record=keep)
        except (SceneError, RequestError) as exc:  # the service would reject it too
            skipped.append(f"{base.scene_id} ego {ego} frame {k}: {exc}")
            continue
        items.append(win.arrays)
        if keep:
            lines.append(orjson.dumps(win.record, option=orjson.OPT_SERIALIZE_NUMPY))
            block_windows.append(w)
    arrays = {k: np.stack([it[k] for it in items]) for k in ARRAY_DTYPES} if items else {}
    block = lzma.compress(b"\n".join(lines), preset=1) if lines else None
    return TaskResult(
        task.source_id, arrays, block, block_windows, skipped, time.perf_counter() - t0
    )


def make_tasks(
    source_id: int,
    scene: Scene | str,
    egos_frames: Sequence[tuple[int, Sequence[int]]],
    cfg: WindowConfig,
    request_every: int,
    retarget: RetargetFn | None,
    task_size: int = 128,
) -> list[Task]:
    """Cut a source's windows (ego-major, frames ascending) into tasks of ~``task_size``."""
    flat = [(int(e), int(k)) for e, ks in egos_frames for k in ks]
    return [
        Task(
            source_id=source_id,
            scene=scene,
            windows=tuple(flat[i : i + task_size]),
            first_window=i,
            request_every=request_every,
            cfg=cfg,
            retarget=retarget,
        )
        for i in range(0, len(flat), task_size)
    ]
