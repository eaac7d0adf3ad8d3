"""The reader: memory-mapped shards, stored requests, the manifest."""

from __future__ import annotations

import json
import lzma
from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import orjson

from riskmap.context import DrivingContext
from riskmap.dataset.schema import (
    ARRAY_DTYPES,
    SCHEMA,
    SCHEMA_VERSION,
    SPLITS,
    DatasetError,
)
from riskmap.dataset.windows import (
    truth_from_json,
)
from riskmap.extract import (
    FrameTruth,
)


# ---------------------------------------------------------------------------------------------
# Reader
# ---------------------------------------------------------------------------------------------
@dataclass
class StoredRequest:
    """A stored plan-v1 request with its truth (map frame) and where it came from."""

    request: dict[str, Any]
    truth: FrameTruth
    source_id: int
    window: int
    frame: int
    ego_track: int
    ego_track_id: str
    scene_id: str

    def context(self) -> DrivingContext:
        """The DrivingContext the service builds from this request."""
        return DrivingContext.from_request(self.request)


class DatasetReader:
    """Read-only access to a dataset directory: memory-mapped arrays and stored requests.

    Window ``i`` of a split is row ``i - start`` of the shard whose range holds it, shards in
    manifest order (sorted by name).
    """

    def __init__(self, root: Path, *, manifest: dict[str, Any] | None = None) -> None:
        self.root = Path(root)
        if manifest is None:
            path = self.root / "manifest.json"
            if not path.is_file():
                raise DatasetError(f"{self.root}: no manifest.json (not a dataset, or incomplete)")
            try:
                manifest = json.loads(path.read_text())
            except json.JSONDecodeError as exc:
                raise DatasetError(f"{path}: not valid JSON ({exc})") from None
        if manifest.get("schema") != SCHEMA or manifest.get("schema_version") != SCHEMA_VERSION:
            raise DatasetError(
                f"{self.root}: schema {manifest.get('schema')!r} v{manifest.get('schema_version')}"
                f", this code reads {SCHEMA!r} v{SCHEMA_VERSION}"
            )
        self.manifest = manifest
        self.horizon = int(manifest["window"]["horizon"])
        self._starts = {
            s: np.concatenate(
                [[0], np.cumsum([sh["windows"] for sh in manifest["splits"][s]["shards"]])]
            ).astype(np.int64)
            for s in SPLITS
        }
        self._maps: dict[tuple[str, int], dict[str, np.ndarray]] = {}
        self._req_index: dict[tuple[str, int], tuple[np.ndarray, np.ndarray]] = {}
        self._block_cache: tuple[tuple[str, int, int], list[bytes]] | None = None

    @property
    def splits(self) -> list[str]:
        """The splits that have windows."""
        return [s for s in SPLITS if self.num_windows(s)]

    def _check_split(self, split: str) -> None:
        if split not in SPLITS:
            raise DatasetError(f"split {split!r} not in {SPLITS}")

    def num_windows(self, split: str) -> int:
        self._check_split(split)
        return int(self._starts[split][-1])

    def shards(self, split: str) -> list[dict[str, Any]]:
        """Manifest entries of the split's shards (name, windows, source_id, requests)."""
        self._check_split(split)
        return list(self.manifest["splits"][split]["shards"])

    def shard_starts(self, split: str) -> np.ndarray:
        """(S + 1,) int64: first global index of each shard, then the split's length."""
        self._check_split(split)
        return self._starts[split]

    def shard_arrays(self, split: str, shard: int) -> dict[str, np.ndarray]:
        """Every array of one shard, memory-mapped read-only (leading axis = windows)."""
        key = (split, shard)
        if key not in self._maps:
            folder = self.root / split / self.shards(split)[shard]["name"]
            out = {}
            for name in ARRAY_DTYPES:
                path = folder / f"{name}.npy"
                try:
                    out[name] = np.load(path, mmap_mode="r", allow_pickle=False)
                except (OSError, ValueError) as exc:
                    raise DatasetError(f"{path}: cannot read ({exc})") from None
            self._maps[key] = out
        return self._maps[key]

    def locate(self, split: str, index: int) -> tuple[int, int]:
        """(shard, row) of global window ``index`` of a split."""
        n = self.num_windows(split)
        if not 0 <= index < n:
            raise IndexError(f"window {index} outside 0..{n - 1} of split {split!r}")
        shard = int(np.searchsorted(self._starts[split], index, side="right")) - 1
        return shard, int(index - self._starts[split][shard])

    def window(self, split: str, index: int) -> dict[str, np.ndarray]:
        """All arrays of one window (copies, storage dtypes)."""
        shard, row = self.locate(split, index)
        return {k: np.array(v[row]) for k, v in self.shard_arrays(split, shard).items()}

    def read(
        self, split: str, start: int, stop: int, keys: Iterable[str] | None = None
    ) -> dict[str, np.ndarray]:
        """Windows ``start:stop`` of a split as arrays (contiguous reads; may span shards)."""
        keys = list(keys or ARRAY_DTYPES)
        n = self.num_windows(split)
        start, stop = max(0, start), min(stop, n)
        parts: dict[str, list[np.ndarray]] = {k: [] for k in keys}
        st = self._starts[split]
        i = start
        while i < stop:
            shard = int(np.searchsorted(st, i, side="right")) - 1
            end = min(stop, int(st[shard + 1]))
            arrs = self.shard_arrays(split, shard)
            for k in keys:
                parts[k].append(arrs[k][i - st[shard] : end - st[shard]])
            i = end
        return {
            k: (np.concatenate(v) if len(v) != 1 else np.asarray(v[0]))
            if v
            else np.zeros((0, *self.manifest["arrays"][k]["shape"]), ARRAY_DTYPES[k])
            for k, v in parts.items()
        }

    def column(self, split: str, key: str) -> np.ndarray:
        """One array over the whole split (read into memory), e.g. ``source_id``."""
        return self.read(split, 0, self.num_windows(split), [key])[key]

    # --- stored requests
    def _requests(self, split: str, shard: int) -> tuple[np.ndarray, np.ndarray]:
        key = (split, shard)
        if key not in self._req_index:
            folder = self.root / split / self.shards(split)[shard]["name"]
            index = np.load(folder / "requests_index.npy")
            blocks = np.load(folder / "requests_blocks.npy")
            self._req_index[key] = (index, blocks)
        return self._req_index[key]

    def request_indices(self, split: str) -> np.ndarray:
        """Global window indices (sorted) of the split's windows with a stored request."""
        out = []
        for shard in range(len(self.shards(split))):
            index, _ = self._requests(split, shard)
            if not len(index):
                continue
            window = self.shard_arrays(split, shard)["window"]
            rows = np.flatnonzero(np.isin(np.asarray(window), index[:, 0]))
            out.append(rows + self._starts[split][shard])
        return np.sort(np.concatenate(out)) if out else np.zeros(0, np.int64)

    def request(self, split: str, index: int) -> StoredRequest:
        """The stored request of global window ``index`` (KeyError if it has none)."""
        shard, row = self.locate(split, index)
        w = int(self.shard_arrays(split, shard)["window"][row])
        req_index, blocks = self._requests(split, shard)
        hit = np.flatnonzero(req_index[:, 0] == w)
        if not hit.size:
            raise KeyError(f"window {index} of split {split!r} has no stored request")
        _, b, line = (int(v) for v in req_index[hit[0]])
        cache_key = (split, shard, b)
        if self._block_cache is None or self._block_cache[0] != cache_key:
            path = self.root / split / self.shards(split)[shard]["name"] / "requests.xz.bin"
            with open(path, "rb") as fh:
                fh.seek(int(blocks[b]))
                raw = fh.read(int(blocks[b + 1] - blocks[b]))
            try:
                lines = lzma.decompress(raw).split(b"\n")
            except lzma.LZMAError as exc:
                raise DatasetError(f"{path}: block {b} is corrupt ({exc})") from None
            self._block_cache = (cache_key, lines)
        rec = orjson.loads(self._block_cache[1][line])
        return StoredRequest(
            request=rec["request"],
            truth=truth_from_json(rec["truth"], self.horizon),
            source_id=int(rec["source_id"]),
            window=int(rec["window"]),
            frame=int(rec["frame"]),
            ego_track=int(rec["ego_track"]),
            ego_track_id=str(rec["ego_track_id"]),
            scene_id=str(rec["scene_id"]),
        )

    def iter_requests(self, split: str) -> Iterator[tuple[int, StoredRequest]]:
        """(global index, stored request) of every stored request of a split."""
        for i in self.request_indices(split):
            yield int(i), self.request(split, int(i))


def hash_arrays(root: Path) -> str:
    """SHA-256 over every shard file except the manifest (the reproducibility fingerprint)."""
    import hashlib

    h = hashlib.sha256()
    root = Path(root)
    for p in sorted(root.rglob("*")):
        if p.is_file() and p.name != "manifest.json":
            h.update(str(p.relative_to(root)).encode())
            h.update(p.read_bytes())
    return h.hexdigest()
