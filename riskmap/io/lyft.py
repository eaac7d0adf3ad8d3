"""Lyft Level 5 (l5kit) zarr datasets: ``scenes``, ``frames``, ``agents``, ``traffic_light_faces``.

A zarr v2 group of four 1-D structured arrays (blosc-lz4 chunks), read with ``zarr`` 2.x (the
format l5kit writes; zarr 3 reads v2 stores only through a different API). A scene's
``frame_index_interval`` [start, stop) selects its frames; each frame's ``agent_index_interval``
selects its agent rows. Everything is in l5kit's world frame (metres), 10 Hz.

What this reader does with each part:

* Ego: ``ego_translation[:2]`` is the box centre (as l5kit draws it), yaw =
  ``atan2(R[1, 0], R[0, 0])`` of ``ego_rotation``; its velocity is the finite difference of its
  positions (central, one-sided at the ends, over the real timestamps). The ego is track
  :data:`EGO_TRACK_ID` of size :data:`EGO_SIZE` (l5kit's ego extent, 4.87 x 1.85 m).
* Agents: one track per ``track_id`` (ids are per scene), ``centroid``, ``yaw``, the logged
  ``velocity`` (world frame, m/s) and ``extent`` (length, width, height m; the per-track
  median length/width is the size). l5kit writes velocity (0, 0) on a track's first row and on
  some rows of moving agents; where the finite difference of the track's centroids exceeds
  :data:`FILL_SPEED_MPS`, it replaces such a zero (``meta["velocity_filled_rows"]`` counts
  them). The type is the argmax of the track's mean ``label_probabilities`` (order
  :data:`LYFT_LABELS`) mapped by :data:`TYPE_MAP`; l5kit's perception ``UNKNOWN`` class (most
  rows: small blobs, some odd large ones) becomes ``unknown``.
* Timestamps: seconds since the scene's first frame (the real spacing jitters by < 1 ms around
  0.1 s); ``meta["start_time_ns"]`` is that frame's absolute ``timestamp`` (the scene's own
  ``start_time`` may lie earlier).
* No map: the Lyft semantic map is not part of the zarr (the sample ships without one), so the
  Scene's map is empty (no lanes, crosswalks, lights or obstacles) and
  :func:`riskmap.extract.extract_request` falls back to a straight ego-heading route line.
* Traffic lights: ``traffic_light_faces`` only names faces and their active/inactive/unknown
  status; their positions, colours and the lanes they control live in the semantic map, so
  without it there are no stop lines and no :class:`~riskmap.scene.TrafficLight`. The number of
  active faces per frame goes to ``meta["active_light_faces"]`` for reference.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, cast

import numpy as np
import zarr

from riskmap.contract import AGENT_TYPES, DT
from riskmap.io.av2 import _wrap
from riskmap.io.av2_sensor import _group_median, _group_rows, finite_difference_velocities
from riskmap.scene import Scene, SceneError, Tracks
from riskmap.types import NDArrayInt

EGO_TRACK_ID = "ego"
EGO_SIZE = (4.87, 1.85)  # m [length, width]: l5kit's EGO_EXTENT_LENGTH / _WIDTH (4.869, 1.852)
FILL_SPEED_MPS = 1.0  # m/s: a logged zero velocity is replaced where centroids move faster
LYFT_LABELS: tuple[str, ...] = (
    "PERCEPTION_LABEL_NOT_SET",
    "PERCEPTION_LABEL_UNKNOWN",
    "PERCEPTION_LABEL_DONTCARE",
    "PERCEPTION_LABEL_CAR",
    "PERCEPTION_LABEL_VAN",
    "PERCEPTION_LABEL_TRAM",
    "PERCEPTION_LABEL_BUS",
    "PERCEPTION_LABEL_TRUCK",
    "PERCEPTION_LABEL_EMERGENCY_VEHICLE",
    "PERCEPTION_LABEL_OTHER_VEHICLE",
    "PERCEPTION_LABEL_BICYCLE",
    "PERCEPTION_LABEL_MOTORCYCLE",
    "PERCEPTION_LABEL_CYCLIST",
    "PERCEPTION_LABEL_MOTORCYCLIST",
    "PERCEPTION_LABEL_PEDESTRIAN",
    "PERCEPTION_LABEL_ANIMAL",
    "AVRESEARCH_LABEL_DONTCARE",
)
# Lyft label (without its prefix) -> our agent type (others: "unknown")
TYPE_MAP: dict[str, str] = {
    **dict.fromkeys(
        ("CAR", "VAN", "TRAM", "BUS", "TRUCK", "EMERGENCY_VEHICLE", "OTHER_VEHICLE"), "vehicle"
    ),
    **dict.fromkeys(("BICYCLE", "MOTORCYCLE", "CYCLIST", "MOTORCYCLIST"), "cyclist"),
    "PEDESTRIAN": "pedestrian",
}
REQUIRED_FIELDS: dict[str, tuple[str, ...]] = {
    "scenes": ("frame_index_interval",),
    "frames": ("timestamp", "agent_index_interval", "ego_translation", "ego_rotation"),
    "agents": ("centroid", "extent", "yaw", "velocity", "track_id", "label_probabilities"),
}
_TYPE_CODES = np.array(
    [AGENT_TYPES.index(TYPE_MAP.get(lab.split("_LABEL_")[-1], "unknown")) for lab in LYFT_LABELS]
)


def _array(root: zarr.Group, path: Path, name: str, allow_empty: bool = False) -> zarr.Array:
    """The group's 1-D structured array ``name``, checked for its :data:`REQUIRED_FIELDS`."""
    where = path / name
    try:
        arr = root[name]
    except KeyError:
        raise SceneError(f"{where}: array missing (no {name}/.zarray)") from None
    except Exception as exc:  # zarr raises many kinds on a corrupt .zarray
        raise SceneError(
            f"{where}: unreadable array metadata ({type(exc).__name__}: {exc})"
        ) from None
    if not isinstance(arr, zarr.Array):
        raise SceneError(f"{where}: not an array")
    names = arr.dtype.names or ()
    missing = [f for f in REQUIRED_FIELDS.get(name, ()) if f not in names]
    if missing:
        raise SceneError(f"{where}: missing field(s) {', '.join(missing)}")
    if arr.ndim != 1 or (arr.shape[0] == 0 and not allow_empty):
        raise SceneError(f"{where}: empty or not 1-D (shape {arr.shape})")
    return arr


def _read(arr: zarr.Array, path: Path, start: int, stop: int) -> np.ndarray:
    """Rows [start, stop) of a 1-D structured array.

    SceneError naming the array if a chunk file they need is missing (zarr 2 would silently
    return fill values) or cannot be decoded (truncated, corrupt).
    """
    chunk = int(arr.chunks[0])
    prefix = f"{arr.path}/" if arr.path else ""
    needed = range(start // chunk, (stop - 1) // chunk + 1) if stop > start else range(0)
    missing = [i for i in needed if f"{prefix}{i}" not in arr.store]
    if missing:
        raise SceneError(
            f"{path / arr.basename}: chunk file(s) {', '.join(map(str, missing))} missing "
            f"(rows {start}..{stop})"
        )
    if getattr(arr.compressor, "codec_id", None) == "blosc":
        # blosc may decode a truncated chunk without complaint (partial decompression): its
        # header records the compressed size, so a short file is caught here, deterministically
        for i in needed:
            raw = arr.store[f"{prefix}{i}"]
            size = int.from_bytes(bytes(raw[12:16]), "little") if len(raw) >= 16 else -1
            if size != len(raw):
                raise SceneError(
                    f"{path / arr.basename}: cannot decode rows {start}..{stop}, truncated or "
                    f"corrupt chunk {i} ({len(raw)} bytes, its header says {size})"
                )
    try:
        return np.asarray(arr[start:stop])
    except Exception as exc:  # blosc / numcodecs errors on truncated or corrupt chunks
        raise SceneError(
            f"{path / arr.basename}: cannot decode rows {start}..{stop}, truncated or corrupt "
            f"chunk? ({type(exc).__name__}: {exc})"
        ) from None


def _interval(value: np.ndarray, what: str, lo: int, hi: int) -> tuple[int, int]:
    a, b = (int(v) for v in value)
    if not lo <= a <= b <= hi:
        raise SceneError(f"{what} [{a}, {b}) outside [{lo}, {hi}]")
    return a, b


def read_lyft_zarr(path: Path, scene_index: int = 0) -> Scene:
    """Read one scene of an l5kit zarr dataset into a :class:`Scene` (see the module docstring).

    Args:
        path: the ``*.zarr`` store folder (zarr format 2).
        scene_index: row of ``scenes``.

    Returns:
        A Scene with source ``"lyft"``, K = the scene's frames, ``states`` (N, K, 5)
        ``[x, y, yaw, vx, vy]`` world frame (m, rad, m/s), the ego as track
        :data:`EGO_TRACK_ID` (valid on every frame), agents in order of first appearance with
        their Lyft ``track_id`` as id, and an **empty map** (no lanes, crosswalks, traffic
        lights or static obstacles: the semantic map is not in the zarr). ``meta`` carries
        ``host``, ``start_time_ns``, ``lyft_labels`` (track id -> label), ``active_light_faces``
        (K,) and the ego size used.

    Raises:
        SceneError: a missing or unreadable store, array, ``.zarray`` or chunk, a missing field,
            an empty scene, intervals out of range, non-finite values, duplicate (track, frame)
            rows, or ``scene_index`` out of range; the message names the store and array.
    """
    path = Path(path)
    if not path.is_dir():
        raise SceneError(f"{path}: not a zarr store folder")
    try:
        root = zarr.open_group(str(path), mode="r")
    except Exception as exc:
        raise SceneError(
            f"{path}: not a readable zarr v2 group ({type(exc).__name__}: {exc})"
        ) from None
    scenes = _array(root, path, "scenes")
    frames_arr = _array(root, path, "frames")
    agents_arr = _array(root, path, "agents")
    lights_arr = (
        _array(root, path, "traffic_light_faces", allow_empty=True)
        if "traffic_light_faces" in root
        else None
    )
    if not 0 <= scene_index < scenes.shape[0]:
        raise SceneError(f"{path / 'scenes'}: scene {scene_index} outside 0..{scenes.shape[0] - 1}")
    scene = _read(scenes, path, scene_index, scene_index + 1)[0]
    f0, f1 = _interval(
        scene["frame_index_interval"],
        f"{path / 'scenes'}: frame_index_interval",
        0,
        frames_arr.shape[0],
    )
    if f1 == f0:
        raise SceneError(f"{path / 'scenes'}: scene {scene_index} has no frames (no ego)")
    frames = _read(frames_arr, path, f0, f1)
    K = f1 - f0
    where = path / "frames"

    stamp = frames["timestamp"].astype(np.int64)
    if (np.diff(stamp) <= 0).any():
        raise SceneError(f"{where}: timestamps of scene {scene_index} not strictly increasing")
    ts = (stamp - stamp[0]).astype(np.float64) * 1e-9
    ego_xy = np.asarray(frames["ego_translation"], dtype=np.float64)[:, :2]
    rot = np.asarray(frames["ego_rotation"], dtype=np.float64)
    if not (np.isfinite(ego_xy).all() and np.isfinite(rot).all()):
        raise SceneError(f"{where}: non-finite ego_translation / ego_rotation")
    if (np.abs(rot[:, :2, :2]).sum(axis=(1, 2)) == 0).any():
        raise SceneError(f"{where}: zero ego_rotation (no ego pose) on some frame")
    ego_yaw = np.arctan2(rot[:, 1, 0], rot[:, 0, 0])
    ego_vel, _ = finite_difference_velocities(np.zeros(K, dtype=np.int64), ts, ego_xy)

    # agents: the rows of every frame's interval, tagged with their frame
    aint = np.asarray(frames["agent_index_interval"], dtype=np.int64)
    if (aint[:, 1] < aint[:, 0]).any() or (aint[1:, 0] != aint[:-1, 1]).any():
        raise SceneError(f"{where}: agent_index_interval not contiguous")
    a0, a1 = _interval(
        np.array([aint[0, 0], aint[-1, 1]]),
        f"{where}: agent_index_interval",
        0,
        agents_arr.shape[0],
    )
    agents = _read(agents_arr, path, a0, a1)
    frame: NDArrayInt = np.repeat(np.arange(K), aint[:, 1] - aint[:, 0])
    xy = np.asarray(agents["centroid"], dtype=np.float64)
    yaw = _wrap(np.asarray(agents["yaw"], dtype=np.float64))
    vel = np.asarray(agents["velocity"], dtype=np.float64)  # (M, 2) m/s world frame
    ext = np.asarray(agents["extent"], dtype=np.float64)[:, :2]
    probs = np.asarray(agents["label_probabilities"], dtype=np.float64)
    if probs.ndim != 2 or probs.shape[1] != len(LYFT_LABELS):
        raise SceneError(
            f"{path / 'agents'}: label_probabilities must have {len(LYFT_LABELS)} labels"
        )
    finite = np.isfinite(np.column_stack([xy, yaw, vel, ext])).all(axis=1)
    if not finite.all():
        raise SceneError(f"{path / 'agents'}: {int((~finite).sum())} row(s) with non-finite values")
    ids, row = _group_rows(agents["track_id"].astype(np.uint64).astype(str))
    N = len(ids)
    if EGO_TRACK_ID in ids:
        raise SceneError(f"{path / 'agents'}: a track_id is named {EGO_TRACK_ID!r}, the ego's id")
    if np.unique(row * K + frame).size != row.size:
        raise SceneError(f"{path / 'agents'}: duplicate (track_id, frame) rows")

    # l5kit logs velocity (0, 0) at a track's first row and on some later rows of moving agents:
    # there, the finite difference of the centroids (when it shows motion) replaces it
    fd, fd_ok = finite_difference_velocities(row, ts[frame], xy)
    fill = fd_ok & (vel == 0.0).all(axis=1) & (np.linalg.norm(fd, axis=1) > FILL_SPEED_MPS)
    vel = np.where(fill[:, None], fd, vel)

    states = np.zeros((N + 1, K, 5))
    valid = np.zeros((N + 1, K), dtype=bool)
    states[row, frame] = np.column_stack([xy, yaw, vel])
    valid[row, frame] = True
    states[N] = np.column_stack([ego_xy, ego_yaw, ego_vel])
    valid[N] = True
    sizes = np.empty((N + 1, 2))
    sizes[:N] = _group_median(row, ext, N)
    sizes[N] = EGO_SIZE
    prob_sum = np.zeros((N, len(LYFT_LABELS)))
    np.add.at(prob_sum, row, probs)
    label = prob_sum.argmax(axis=1)  # argmax of the sum = of the mean
    types = np.concatenate([_TYPE_CODES[label], [AGENT_TYPES.index("vehicle")]])
    tracks = Tracks(
        track_ids=[*ids, EGO_TRACK_ID],
        states=states,
        valid=valid,
        sizes=sizes,
        types=types,
        ego_index=N,
    )

    meta: dict[str, Any] = {
        "start_time_ns": int(stamp[0]),
        "lyft_labels": {i: LYFT_LABELS[lab] for i, lab in zip(ids, label.tolist(), strict=True)},
        "ego_size_m": EGO_SIZE,
        "velocity_filled_rows": int(fill.sum()),
    }
    names = scenes.dtype.names or ()
    if "host" in names:
        meta["host"] = str(scene["host"])
    if lights_arr is not None and "traffic_light_faces_index_interval" in (
        frames.dtype.names or ()
    ):
        meta["active_light_faces"] = _active_faces(lights_arr, path, frames, K)
    try:
        return Scene(
            scene_id=f"{path.stem}/{scene_index}",
            source="lyft",
            timestamps=ts,
            tracks=tracks,
            dt=DT,
            meta=meta,
        )
    except SceneError as exc:
        raise SceneError(f"{path}: {exc}") from None


def _active_faces(arr: zarr.Array, path: Path, frames: np.ndarray, K: int) -> list[int]:
    """(K,) number of traffic-light faces with status ``ACTIVE`` (status[0] > 0.5) per frame."""
    lint = np.asarray(frames["traffic_light_faces_index_interval"], dtype=np.int64)
    if "traffic_light_face_status" not in (arr.dtype.names or ()) or lint.size == 0:
        return [0] * K
    l0, l1 = _interval(
        np.array([lint[:, 0].min(), lint[:, 1].max()]),
        f"{path / 'frames'}: traffic_light_faces_index_interval",
        0,
        arr.shape[0],
    )
    status = np.asarray(_read(arr, path, l0, l1)["traffic_light_face_status"], dtype=np.float64)
    active = np.concatenate([[0], np.cumsum(status[:, 0] > 0.5)])
    return cast(list[int], (active[lint[:, 1] - l0] - active[lint[:, 0] - l0]).tolist())
