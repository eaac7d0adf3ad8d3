"""The writer (shards, stored requests, the manifest) and the parallel driver that fills it."""

from __future__ import annotations

import json
import pickle
import re
import shutil
import tempfile
import zlib
from collections import deque
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np

from riskmap.dataset.reader import (
    DatasetReader,
)
from riskmap.dataset.schema import (
    ARRAY_DTYPES,
    DEFAULT_REQUEST_EVERY,
    DEFAULT_SHARD_SIZE,
    SCHEMA,
    SCHEMA_VERSION,
    SPLITS,
    DatasetError,
    RetargetFn,
    WindowConfig,
    array_shapes,
)
from riskmap.dataset.stats import (
    compute_statistics,
)
from riskmap.dataset.tasks import (
    Task,
    TaskResult,
    make_tasks,
    run_task,
)
from riskmap.extract import (
    window_frames,
)
from riskmap.features import MAP_TYPES
from riskmap.machine import machine_info
from riskmap.scene import Scene

# ---------------------------------------------------------------------------------------------
# Writer
# ---------------------------------------------------------------------------------------------
_NAME_OK = re.compile(r"[^A-Za-z0-9_.-]+")


def _safe_name(name: str) -> str:
    return _NAME_OK.sub("_", name).strip("._")[:80] or "source"


@dataclass
class _SourceState:
    info: dict[str, Any]
    results: list[TaskResult] = field(default_factory=list)
    buffered: int = 0
    chunks: int = 0
    windows: int = 0
    requests: int = 0
    skipped: int = 0
    done: bool = False


class DatasetWriter:
    """Streams windows into a dataset directory (see the module docstring for the layout).

    Usage: register every source first (:meth:`add_source`, in a fixed order: its index is the
    ``source_id`` stored per window), then :meth:`add` task results of each source in its window
    order (any interleaving of sources), :meth:`end_source` when a source is complete, and
    :meth:`close` to write the manifest. A shard is flushed whenever a source has buffered
    ``shard_size`` windows (at a task boundary) and at :meth:`end_source`.
    """

    def __init__(
        self,
        root: Path,
        cfg: WindowConfig | None = None,
        *,
        shard_size: int = DEFAULT_SHARD_SIZE,
        request_every: dict[str, int] | None = None,
        shuffle: bool = True,
        overwrite: bool = False,
    ) -> None:
        self.root = Path(root)
        if self.root.exists() and any(self.root.iterdir()):
            if not overwrite:
                raise DatasetError(f"{self.root} exists and is not empty (use overwrite)")
            names = {p.name for p in self.root.iterdir()}
            if not names <= {*SPLITS, "manifest.json", "manifest.json.tmp"}:
                raise DatasetError(
                    f"{self.root} holds more than a dataset ({sorted(names)[:5]}): "
                    "refusing to delete it"
                )
            shutil.rmtree(self.root)
        self.root.mkdir(parents=True, exist_ok=True)
        self.cfg = cfg or WindowConfig()
        self.shard_size = int(shard_size)
        self.request_every = {**DEFAULT_REQUEST_EVERY, **(request_every or {})}
        self.shuffle = shuffle
        self.sources: list[_SourceState] = []
        self.shards: dict[str, list[dict[str, Any]]] = {s: [] for s in SPLITS}
        self.skipped_examples: list[str] = []
        self._names: set[str] = set()
        self._shapes = array_shapes(self.cfg)

    def add_source(self, name: str, kind: str, split: str, **info: Any) -> int:
        """Register a source (one scene / network / log); returns its ``source_id``."""
        if split not in SPLITS:
            raise DatasetError(f"split {split!r} not in {SPLITS}")
        safe = _safe_name(name)
        if safe in self._names:
            safe = f"{safe}_{len(self.sources)}"
        self._names.add(safe)
        sid = len(self.sources)
        self.sources.append(
            _SourceState({"id": sid, "name": safe, "kind": kind, "split": split, **info})
        )
        return sid

    def request_every_for(self, source_id: int) -> int:
        return int(self.request_every.get(self.sources[source_id].info["split"], 0))

    def set_info(self, source_id: int, **info: Any) -> None:
        """Add facts about a source (frames, tracks, egos, ...) to its manifest entry."""
        self.sources[source_id].info.update(info)

    def add(self, result: TaskResult) -> None:
        """Append one task's windows to its source (flushes a shard when ``shard_size`` is hit)."""
        st = self.sources[result.source_id]
        if st.done:
            raise DatasetError(f"source {st.info['name']!r} was already ended")
        st.skipped += len(result.skipped)
        room = 20 - len(self.skipped_examples)
        self.skipped_examples.extend(result.skipped[: max(room, 0)])
        if result.num_windows == 0:
            return
        st.results.append(result)
        st.buffered += result.num_windows
        if st.buffered >= self.shard_size:
            self._flush(st)

    def end_source(self, source_id: int) -> None:
        """The source is complete: flush what it has buffered."""
        st = self.sources[source_id]
        if st.results:
            self._flush(st)
        st.done = True

    def _flush(self, st: _SourceState) -> None:
        split = st.info["split"]
        name = f"{st.info['name']}-{st.chunks:03d}"
        st.chunks += 1
        folder = self.root / split / name
        folder.mkdir(parents=True)
        results, st.results, st.buffered = st.results, [], 0
        n = sum(r.num_windows for r in results)
        perm = (
            np.random.default_rng(zlib.crc32(name.encode())).permutation(n)
            if self.shuffle
            else np.arange(n)
        )
        for key, dtype in ARRAY_DTYPES.items():
            a = np.concatenate([r.arrays[key] for r in results])[perm]
            assert a.dtype == dtype and a.shape[1:] == self._shapes[key], (key, a.dtype, a.shape)
            np.save(folder / f"{key}.npy", np.ascontiguousarray(a), allow_pickle=False)
        offsets = [0]
        index: list[tuple[int, int, int]] = []
        with open(folder / "requests.xz.bin", "wb") as fh:
            for r in results:
                if r.block is None:
                    continue
                b = len(offsets) - 1
                index.extend((w, b, i) for i, w in enumerate(r.block_windows))
                fh.write(r.block)
                offsets.append(offsets[-1] + len(r.block))
        np.save(folder / "requests_index.npy", np.array(index, dtype=np.int64).reshape(-1, 3))
        np.save(folder / "requests_blocks.npy", np.array(offsets, dtype=np.int64))
        self.shards[split].append(
            {"name": name, "windows": n, "source_id": st.info["id"], "requests": len(index)}
        )
        st.windows += n
        st.requests += len(index)

    def close(
        self,
        *,
        wall_time_s: float | None = None,
        inputs: dict[str, Any] | None = None,
        split_rule: str = "",
        extra: dict[str, Any] | None = None,
    ) -> dict[str, Any]:
        """End every source, compute the statistics and write ``manifest.json``; returns it."""
        for sid, st in enumerate(self.sources):
            if not st.done:
                self.end_source(sid)
        splits: dict[str, Any] = {}
        for split in SPLITS:
            shards = sorted(self.shards[split], key=lambda s: s["name"])
            srcs = sorted({s["source_id"] for s in shards})
            splits[split] = {
                "windows": int(sum(s["windows"] for s in shards)),
                "requests": int(sum(s["requests"] for s in shards)),
                "sources": len(srcs),
                "shards": shards,
            }
        sources = []
        for st in self.sources:
            sources.append(
                {**st.info, "windows": st.windows, "requests": st.requests, "skipped": st.skipped}
            )
        manifest: dict[str, Any] = {
            "schema": SCHEMA,
            "schema_version": SCHEMA_VERSION,
            "created": datetime.now(UTC).strftime("%Y-%m-%dT%H:%M:%SZ"),
            "window": self.cfg.as_dict(),
            "arrays": {
                k: {"shape": list(self._shapes[k]), "dtype": ARRAY_DTYPES[k].name}
                for k in ARRAY_DTYPES
            },
            "map_types": list(MAP_TYPES),
            "request_every": self.request_every,
            "shuffled_in_shard": self.shuffle,
            "inputs": inputs or {},
            "split_rule": split_rule,
            "sources": sources,
            "counts": {s: splits[s]["windows"] for s in SPLITS},
            "counts_per_source": {st["name"]: st["windows"] for st in sources},
            "splits": splits,
            "skipped_windows": int(sum(st.skipped for st in self.sources)),
            "skipped_examples": self.skipped_examples,
            "generation": {
                "wall_time_s": None if wall_time_s is None else round(float(wall_time_s), 2),
                "machine": machine_info(),
            },
            **(extra or {}),
        }
        manifest["statistics"] = compute_statistics(DatasetReader(self.root, manifest=manifest))
        manifest["generation"]["size_bytes"] = directory_size(self.root)
        tmp = self.root / "manifest.json.tmp"
        tmp.write_text(json.dumps(manifest, indent=1) + "\n")
        tmp.replace(self.root / "manifest.json")
        return manifest


def directory_size(root: Path) -> int:
    """Total bytes of the files under ``root``."""
    return sum(p.stat().st_size for p in Path(root).rglob("*") if p.is_file())


# ---------------------------------------------------------------------------------------------
# Parallel driver
# ---------------------------------------------------------------------------------------------
@dataclass
class SourceScene:
    """A registered source's scene, the egos (track rows) to cut windows for, and optionally a
    stride of its own (default: the writer's ``WindowConfig.stride``)."""

    source_id: int
    scene: Scene
    egos: Sequence[int]
    stride: int | None = None


def write_scenes(
    writer: DatasetWriter,
    items: Iterable[SourceScene],
    *,
    processes: int = 2,
    retarget: RetargetFn | None = None,
    progress: Callable[[int, int], None] | None = None,
    task_size: int = 128,
) -> dict[str, float]:
    """Featurise every window of every scene into ``writer`` (scenes as they arrive).

    With ``processes > 1`` a pool of that many spawned workers featurises tasks while the next
    scene is produced (e.g. simulated): a scene is pickled once to a temporary file that each
    worker loads and caches. Results are added in each source's window order, so the output does
    not depend on ``processes`` or on timing. ``progress(windows_done, windows_queued)`` is
    called after each task. Returns timing totals (seconds).
    """
    cfg = writer.cfg
    stats = {"task_seconds": 0.0, "windows": 0.0, "sources": 0.0}
    queued = 0

    def plan(item: SourceScene, ref: Scene | str) -> list[Task]:
        tr = item.scene.tracks
        stride = item.stride or cfg.stride
        ef = [
            (e, window_frames(tr.valid[e], cfg.spec.history, cfg.horizon, stride))
            for e in item.egos
        ]
        writer.set_info(
            item.source_id,
            stride=stride,
            scene_id=item.scene.scene_id,
            frames=item.scene.num_frames,
            tracks=tr.num_tracks,
            egos=int(sum(1 for _, ks in ef if ks)),
        )
        return make_tasks(
            item.source_id,
            ref,
            ef,
            cfg,
            writer.request_every_for(item.source_id),
            retarget,
            task_size,
        )

    def consume(res: TaskResult) -> None:
        writer.add(res)
        stats["task_seconds"] += res.seconds
        stats["windows"] += res.num_windows
        if progress:
            progress(int(stats["windows"]), queued)

    if processes <= 1:
        for item in items:
            tasks = plan(item, item.scene)
            queued += sum(len(t.windows) for t in tasks)
            for t in tasks:
                consume(run_task(t))
            writer.end_source(item.source_id)
            stats["sources"] += 1
        return stats

    import multiprocessing as mp

    tmp = Path(tempfile.mkdtemp(prefix="riskmap-scenes-"))
    pending: deque[tuple[int, list[Any], Path]] = deque()
    try:
        with mp.get_context("spawn").Pool(processes) as pool:

            def drain() -> None:
                sid, asyncs, path = pending.popleft()
                for a in asyncs:
                    consume(a.get())
                writer.end_source(sid)
                path.unlink(missing_ok=True)
                stats["sources"] += 1

            for item in items:
                path = tmp / f"scene-{item.source_id}.pkl"
                with open(path, "wb") as fh:
                    pickle.dump(item.scene, fh, protocol=pickle.HIGHEST_PROTOCOL)
                tasks = plan(item, str(path))
                queued += sum(len(t.windows) for t in tasks)
                pending.append(
                    (item.source_id, [pool.apply_async(run_task, (t,)) for t in tasks], path)
                )
                while len(pending) > 1:
                    drain()
            while pending:
                drain()
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return stats
