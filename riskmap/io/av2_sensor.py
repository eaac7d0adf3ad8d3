"""Argoverse 2 Sensor logs (``annotations.feather`` + ``city_SE3_egovehicle.feather`` + map JSON).

A log folder holds the 3D cuboid annotations (10 Hz lidar sweeps), the ego pose stream (about
170 Hz, irregular) and ``map/log_map_archive_*.json`` (the motion-forecasting map layout, parsed
with :mod:`riskmap.io.av2`'s helpers). Both tables are Arrow IPC (feather v2) files, read with
pyarrow; only the columns used are required.

Frames and conventions:

* One frame per distinct annotation ``timestamp_ns`` (K frames); ``timestamps`` are seconds since
  the first one, ``dt`` is the nominal 0.1 s (the real spacing jitters by a few ms).
* Cuboids are in the *ego frame of their own timestamp* (x forward, y left, origin at the centre
  of the rear axle). The ego pose is resampled onto the frame timestamps: position linearly,
  yaw along the short arc, yaw = heading of the rotated +x axis from the quaternion. Only the
  planar part is used: ``p_city = R(yaw_ego) @ (tx, ty) + (x_ego, y_ego)``,
  ``yaw_city = yaw_ego + yaw_cuboid`` (the roll/pitch of the ego and of the cuboids, below a
  few degrees on roads, are dropped).
* The ego is a track of its own (:data:`EGO_TRACK_ID`), sized :data:`EGO_SIZE` (the AV2 fleet's
  Ford Fusion Hybrid, 4.87 x 1.85 m). Its pose is the rear axle; the box centre is
  :data:`EGO_CENTER_OFFSET_M` ahead along its heading (half the 2.85 m wheelbase), since every
  :class:`~riskmap.scene.Scene` position is a box centre.
* Velocities (every track, the ego included) are finite differences of the track's city-frame
  box centres at its own observations: central where it has a neighbour on both sides, one-sided
  at its ends, over the real timestamps (gaps included). A track seen once has no velocity: it
  is masked (left out of the tracks and listed in ``meta["single_observation_tracks"]``).
* Categories map to agent types by :data:`TYPE_MAP` (unlisted categories, e.g. ``DOG``, become
  ``unknown``); sizes are the per-track median ``length_m`` / ``width_m``.
* Categories in :data:`STATIC_CATEGORIES` (bollards, cones, barrels, signs, ...) are not tracks:
  each becomes a :class:`~riskmap.scene.StaticObstacle`, the footprint rectangle of its cuboid in
  the city frame (median centre and size over its observations, axial mean yaw), valid on the
  frames it was annotated.
* The log map has the forecasting layout but its lane segments carry only left/right
  boundaries, no ``centerline``: the centerline is their midpoint line (as the av2 API computes
  it), then the map goes through :func:`riskmap.io.av2.parse_map`.
* No traffic-light states: ``SceneMap.traffic_lights`` is empty; lanes carry no speed limits.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any, cast

import numpy as np
import pyarrow as pa
import pyarrow.feather as feather

from riskmap.contract import AGENT_TYPES, DT
from riskmap.geometry.polygon import box_corners
from riskmap.geometry.polyline import resample_polyline
from riskmap.io.av2 import _one_file, _wrap, parse_map
from riskmap.scene import Scene, SceneError, SceneMap, StaticObstacle, Tracks
from riskmap.types import NDArrayBool, NDArrayF64, NDArrayInt

ANNOTATIONS_FILE = "annotations.feather"
POSES_FILE = "city_SE3_egovehicle.feather"
EGO_TRACK_ID = "ego"
EGO_SIZE = (4.87, 1.85)  # m [length, width]: Ford Fusion Hybrid of the AV2 fleet
EGO_CENTER_OFFSET_M = 1.425  # m: rear axle (pose origin) -> box centre, half the wheelbase
ANNOTATION_COLUMNS: tuple[str, ...] = (
    "timestamp_ns",
    "track_uuid",
    "category",
    "length_m",
    "width_m",
    "qw",
    "qx",
    "qy",
    "qz",
    "tx_m",
    "ty_m",
)
POSE_COLUMNS: tuple[str, ...] = ("timestamp_ns", "qw", "qx", "qy", "qz", "tx_m", "ty_m")

# AV2 sensor annotation category -> our agent type (others: "unknown")
TYPE_MAP: dict[str, str] = {
    **dict.fromkeys(
        (
            "REGULAR_VEHICLE",
            "LARGE_VEHICLE",
            "BUS",
            "SCHOOL_BUS",
            "ARTICULATED_BUS",
            "BOX_TRUCK",
            "TRUCK",
            "TRUCK_CAB",
            "VEHICULAR_TRAILER",
            "RAILED_VEHICLE",
        ),
        "vehicle",
    ),
    **dict.fromkeys(("PEDESTRIAN", "OFFICIAL_SIGNALER", "STROLLER", "WHEELCHAIR"), "pedestrian"),
    **dict.fromkeys(
        ("BICYCLE", "BICYCLIST", "MOTORCYCLE", "MOTORCYCLIST", "WHEELED_RIDER", "WHEELED_DEVICE"),
        "cyclist",
    ),
}
STATIC_CATEGORIES = frozenset(
    {
        "BOLLARD",
        "CONSTRUCTION_CONE",
        "CONSTRUCTION_BARREL",
        "SIGN",
        "STOP_SIGN",
        "MOBILE_PEDESTRIAN_CROSSING_SIGN",
        "MESSAGE_BOARD_TRAILER",
        "TRAFFIC_LIGHT_TRAILER",
    }
)


# ---------------------------------------------------------------------------------------------
# Geometry helpers (vectorised; shared with riskmap.io.lyft)
# ---------------------------------------------------------------------------------------------
def quaternion_yaw(qw: NDArrayF64, qx: NDArrayF64, qy: NDArrayF64, qz: NDArrayF64) -> NDArrayF64:
    """Yaw (rad, CCW from +x, wrapped to (-pi, pi]) of unit quaternions, any common shape.

    The heading of the rotated +x axis projected on the x-y plane (z-y-x Euler yaw).
    """
    return _wrap(np.arctan2(2.0 * (qw * qz + qx * qy), 1.0 - 2.0 * (qy * qy + qz * qz)))


def interpolate_poses(
    t_src: NDArrayF64, xy_src: NDArrayF64, yaw_src: NDArrayF64, t: NDArrayF64
) -> tuple[NDArrayF64, NDArrayF64]:
    """Resample planar poses at times ``t``.

    Args:
        t_src: (M,) strictly increasing sample times (any unit), M >= 1.
        xy_src: (M, 2) positions; yaw_src: (M,) rad.
        t: (K,) query times inside ``[t_src[0], t_src[-1]]`` (same unit).

    Returns:
        (K, 2) positions, linearly interpolated, and (K,) yaw (rad, wrapped), interpolated along
        the short arc between the two bracketing samples.
    """
    if t_src.size == 1:
        return np.repeat(xy_src, t.size, axis=0), np.repeat(_wrap(yaw_src), t.size)
    i = np.clip(np.searchsorted(t_src, t, side="right") - 1, 0, t_src.size - 2)
    w = (t - t_src[i]) / (t_src[i + 1] - t_src[i])
    xy = xy_src[i] + w[:, None] * (xy_src[i + 1] - xy_src[i])
    yaw = _wrap(yaw_src[i] + w * _wrap(yaw_src[i + 1] - yaw_src[i]))
    return xy, yaw


def finite_difference_velocities(
    row: NDArrayInt, t: NDArrayF64, xy: NDArrayF64
) -> tuple[NDArrayF64, NDArrayBool]:
    """Per-observation velocities of tracks by finite differences of their positions.

    Args:
        row: (M,) track index of each observation; t: (M,) seconds; xy: (M, 2) m, one fixed
            frame. Observations of one track need distinct times; any order.

    Returns:
        (M, 2) m/s, central differences ``(x[i+1] - x[i-1]) / (t[i+1] - t[i-1])`` over the
        track's time-ordered observations, one-sided at its first and last; and (M,) bool, False
        for a track's only observation (its velocity is 0 there and unknown).
    """
    order = np.lexsort((t, row))
    r, ts, p = row[order], t[order], xy[order]
    idx = np.arange(r.size)
    prev = np.where(np.r_[False, r[1:] == r[:-1]], idx - 1, idx)
    nxt = np.where(np.r_[r[:-1] == r[1:], False], idx + 1, idx)
    span = ts[nxt] - ts[prev]
    known = span > 0
    v_sorted = np.zeros_like(p)
    v_sorted[known] = (p[nxt[known]] - p[prev[known]]) / span[known, None]
    v = np.empty_like(v_sorted)
    v[order] = v_sorted
    ok = np.empty_like(known)
    ok[order] = known
    return v, ok


def _group_rows(keys: np.ndarray) -> tuple[list[str], NDArrayInt]:
    """Unique keys in order of first appearance (N,) and the (M,) row of each element."""
    uniq, first, inverse = np.unique(keys, return_index=True, return_inverse=True)
    order = np.argsort(first)
    rank = np.empty_like(order)
    rank[order] = np.arange(order.size)
    return [str(u) for u in uniq[order]], rank[inverse.reshape(-1)]


# ---------------------------------------------------------------------------------------------
# Reading
# ---------------------------------------------------------------------------------------------
def _read_feather(path: Path, columns: tuple[str, ...]) -> dict[str, np.ndarray]:
    """The named columns of an Arrow IPC (feather v2) file as numpy arrays.

    Raises SceneError naming the file for a missing or unreadable (truncated) file, a missing
    column, no rows, nulls, or non-finite numbers.
    """
    if not path.is_file():
        raise SceneError(f"{path}: file not found")
    try:
        table = feather.read_table(path, memory_map=False)
    except (OSError, pa.ArrowException) as exc:
        raise SceneError(f"{path}: cannot read feather, truncated or corrupt? ({exc})") from None
    missing = [c for c in columns if c not in table.column_names]
    if missing:
        raise SceneError(f"{path}: missing column(s) {', '.join(missing)}")
    if table.num_rows == 0:
        raise SceneError(f"{path}: the table has no rows")
    out: dict[str, np.ndarray] = {}
    for name in columns:
        col = table.column(name)
        if col.null_count:
            raise SceneError(f"{path}: column {name} has {col.null_count} null value(s)")
        arr = col.to_numpy(zero_copy_only=False)
        if arr.dtype.kind == "f" and not np.isfinite(arr).all():
            raise SceneError(f"{path}: column {name} has non-finite values")
        out[name] = arr
    return out


def _read_poses(path: Path) -> tuple[NDArrayInt, NDArrayF64, NDArrayF64]:
    """Ego poses: (M,) int64 ns strictly increasing, (M, 2) city xy m, (M,) yaw rad."""
    cols = _read_feather(path, POSE_COLUMNS)
    t = cols["timestamp_ns"].astype(np.int64)
    order = np.argsort(t, kind="stable")
    t = t[order]
    keep = np.r_[True, np.diff(t) > 0]  # exact duplicate stamps: keep the first
    sel = order[keep]
    xy = np.column_stack([cols["tx_m"], cols["ty_m"]]).astype(np.float64)[sel]
    yaw = quaternion_yaw(*(cols[q].astype(np.float64)[sel] for q in ("qw", "qx", "qy", "qz")))
    return t[keep], xy, yaw


def _midpoint_line(left: NDArrayF64, right: NDArrayF64) -> NDArrayF64:
    """Centerline (P, 2) between lane boundaries left (L, 2) and right (R, 2), both in the
    driving direction: both resampled to P = max(L, R, 2) points by arc length, averaged."""
    n = max(len(left), len(right), 2)
    return 0.5 * (resample_polyline(left, n) + resample_polyline(right, n))


def _read_log_map(path: Path) -> SceneMap:
    """The log map (city frame, z dropped) through :func:`riskmap.io.av2.parse_map`.

    Sensor-log maps store lane boundaries but no ``centerline``; the missing centerlines are
    computed as the midpoint line of the two boundaries (as the av2 API does) before parsing.
    """
    try:
        doc = json.loads(path.read_text())
        for seg in doc["lane_segments"].values():
            if "centerline" not in seg:
                left, right = (
                    np.array([(p["x"], p["y"]) for p in seg[side]], dtype=np.float64).reshape(-1, 2)
                    for side in ("left_lane_boundary", "right_lane_boundary")
                )
                if len(left) < 1 or len(right) < 1:
                    raise SceneError(f"lane {seg.get('id')!r} has an empty boundary")
                mid = _midpoint_line(left, right)
                seg["centerline"] = [{"x": float(x), "y": float(y)} for x, y in mid]
    except OSError as exc:
        raise SceneError(f"{path}: cannot read ({exc})") from None
    except json.JSONDecodeError as exc:
        raise SceneError(f"{path}: not valid JSON, truncated? ({exc})") from None
    except (KeyError, TypeError, AttributeError, IndexError, ValueError) as exc:
        raise SceneError(f"{path}: malformed map, missing or bad field {exc}") from None
    except SceneError as exc:
        raise SceneError(f"{path}: {exc}") from None
    return parse_map(doc, str(path))


def read_av2_sensor_log(folder: Path) -> Scene:
    """Read one AV2 Sensor log folder into a :class:`Scene` (see the module docstring).

    Args:
        folder: holds ``annotations.feather``, ``city_SE3_egovehicle.feather`` and
            ``map/log_map_archive_*.json`` (the map may also sit in the folder itself).

    Returns:
        A Scene with source ``"av2-sensor"``, one frame per annotation timestamp (K = 156 for the
        shared sample), ``states`` (N, K, 5) ``[x, y, yaw, vx, vy]`` box centres in the city frame
        (m, rad, m/s), the ego as track :data:`EGO_TRACK_ID` valid on every frame, static
        categories as ``map.static_obstacles``. ``meta`` carries ``city`` (from the map file
        name), ``start_time_ns``, ``av2_categories`` (track id -> category),
        ``single_observation_tracks`` and the ego size / centre offset used.

    Raises:
        SceneError: a missing, truncated or corrupt file, a missing column, null or non-finite
            values, no annotations, annotation times outside the pose stream, or duplicate
            (track, timestamp) rows; the message names the file.
    """
    folder = Path(folder)
    if not folder.is_dir():
        raise SceneError(f"{folder}: not a sensor log folder")
    ann_path, pose_path = folder / ANNOTATIONS_FILE, folder / POSES_FILE
    map_dir = folder / "map" if (folder / "map").is_dir() else folder
    map_path = _one_file(map_dir, "log_map_archive_*.json")
    cols = _read_feather(ann_path, ANNOTATION_COLUMNS)
    t_pose, xy_pose, yaw_pose = _read_poses(pose_path)
    scene_map = _read_log_map(map_path)

    # frames: the distinct annotation times; ego pose resampled onto them
    stamp = cols["timestamp_ns"].astype(np.int64)
    frame_ns, frame = np.unique(stamp, return_inverse=True)
    frame = frame.reshape(-1)
    K = frame_ns.size
    if frame_ns[0] < t_pose[0] or frame_ns[-1] > t_pose[-1]:
        raise SceneError(
            f"{pose_path}: ego poses ({t_pose[0]}..{t_pose[-1]} ns) do not cover the "
            f"annotations ({frame_ns[0]}..{frame_ns[-1]} ns)"
        )
    t0 = frame_ns[0]
    ts = (frame_ns - t0).astype(np.float64) * 1e-9  # (K,) s
    ego_xy, ego_yaw = interpolate_poses(
        (t_pose - t0).astype(np.float64) * 1e-9, xy_pose, yaw_pose, ts
    )
    ego_heading = np.column_stack([np.cos(ego_yaw), np.sin(ego_yaw)])  # (K, 2)
    ego_center = ego_xy + EGO_CENTER_OFFSET_M * ego_heading

    # cuboids: ego frame of their timestamp -> city frame (planar)
    c, s = ego_heading[frame, 0], ego_heading[frame, 1]
    tx, ty = cols["tx_m"].astype(np.float64), cols["ty_m"].astype(np.float64)
    xy = ego_xy[frame] + np.column_stack([c * tx - s * ty, s * tx + c * ty])  # (M, 2)
    yaw = _wrap(
        ego_yaw[frame]
        + quaternion_yaw(*(cols[q].astype(np.float64) for q in ("qw", "qx", "qy", "qz")))
    )
    size = np.column_stack([cols["length_m"], cols["width_m"]]).astype(np.float64)  # (M, 2)
    if (size <= 0).any():
        raise SceneError(f"{ann_path}: {int((size <= 0).any(axis=1).sum())} non-positive size(s)")
    category = cols["category"].astype(str)
    ids, row = _group_rows(cols["track_uuid"].astype(str))
    N = len(ids)
    if EGO_TRACK_ID in ids:
        raise SceneError(f"{ann_path}: a track is named {EGO_TRACK_ID!r}, the ego's id")
    if np.unique(row * K + frame).size != row.size:
        raise SceneError(f"{ann_path}: duplicate (track_uuid, timestamp_ns) rows")
    track_cat = np.empty(N, dtype=object)
    track_cat[row] = category  # the last row's category; AV2 keeps one category per track

    # static categories -> obstacles (median footprint over the track's observations)
    is_static = np.isin(track_cat, list(STATIC_CATEGORIES))
    st = is_static[row]  # (M,) the observation belongs to a static track
    obstacles = _static_obstacles(ids, row[st], frame[st], xy[st], yaw[st], size[st], K)
    scene_map.static_obstacles.extend(obstacles)

    # moving categories -> tracks; velocities by finite differences at each track's frames
    m = ~st
    dyn_ids = [ids[n] for n in np.flatnonzero(~is_static)]
    dyn_rank = np.cumsum(~is_static) - 1  # old track index -> index among moving tracks
    r, f = dyn_rank[row[m]], frame[m]
    vel, vel_ok = finite_difference_velocities(r, ts[f], xy[m])
    D = len(dyn_ids)
    states = np.zeros((D + 1, K, 5))
    valid = np.zeros((D + 1, K), dtype=bool)
    states[r, f] = np.column_stack([xy[m], yaw[m], vel])
    valid[r, f] = vel_ok
    ego_vel, _ = finite_difference_velocities(np.zeros(K, dtype=np.int64), ts, ego_center)
    states[D] = np.column_stack([ego_center, ego_yaw, ego_vel])
    valid[D] = True
    sizes = np.ones((D + 1, 2))
    sizes[:D] = _group_median(r, size[m], D)
    sizes[D] = EGO_SIZE
    dyn_cat = track_cat[~is_static]
    types = np.array(
        [AGENT_TYPES.index(TYPE_MAP.get(cat, "unknown")) for cat in dyn_cat]
        + [AGENT_TYPES.index("vehicle")],
        dtype=np.int64,
    )
    keep = cast(NDArrayBool, valid.any(axis=1))
    all_ids = [*dyn_ids, EGO_TRACK_ID]
    tracks = Tracks.kept(all_ids, states, valid, sizes, types, keep, EGO_TRACK_ID)
    city = map_path.stem.split("____")[-1].split("_city_")[0] if "____" in map_path.stem else None
    meta: dict[str, Any] = {
        "start_time_ns": int(t0),
        "av2_categories": dict(zip(ids, track_cat.tolist(), strict=True)),
        "single_observation_tracks": [all_ids[n] for n in np.flatnonzero(~keep)],
        "ego_size_m": EGO_SIZE,
        "ego_center_offset_m": EGO_CENTER_OFFSET_M,
    }
    if city:
        meta["city"] = city
    try:
        return Scene(
            scene_id=folder.name,
            source="av2-sensor",
            timestamps=ts,
            tracks=tracks,
            map=scene_map,
            dt=DT,
            meta=meta,
        )
    except SceneError as exc:
        raise SceneError(f"{ann_path}: {exc}") from None


def _group_median(row: NDArrayInt, values: NDArrayF64, n: int) -> NDArrayF64:
    """Per-group median (n, C) of values (M, C) grouped by row (M,) in 0..n-1 (every group
    non-empty)."""
    if n == 0:
        return np.zeros((0, values.shape[1]))
    order = np.argsort(row, kind="stable")
    bounds = np.searchsorted(row[order], np.arange(1, n))
    parts = np.split(values[order], bounds)
    return np.array([np.median(p, axis=0) for p in parts]).reshape(n, values.shape[1])


def _static_obstacles(
    ids: list[str],
    row: NDArrayInt,
    frame: NDArrayInt,
    xy: NDArrayF64,
    yaw: NDArrayF64,
    size: NDArrayF64,
    K: int,
) -> list[StaticObstacle]:
    """One footprint polygon per static track, in order of first appearance.

    Args:
        ids: all N track ids; row: (S,) index into ``ids`` of each static observation;
        frame: (S,) its frame index in 0..K-1; xy: (S, 2) city-frame centre, m; yaw: (S,) rad;
        size: (S, 2) ``[length, width]`` m.

    Returns:
        StaticObstacles with ``polygon`` (4, 2) city frame, m: the rectangle at the median
        centre and median size, yaw the axial mean (a rectangle is the same under yaw + pi, so
        doubled angles are averaged); ``valid`` (K,) the frames the track was annotated.
    """
    if row.size == 0:
        return []
    tracks, g = np.unique(row, return_inverse=True)  # g: (S,) 0..T-1
    g = g.reshape(-1)
    T = tracks.size
    center = _group_median(g, xy, T)
    dims = _group_median(g, size, T)
    s2 = np.bincount(g, np.sin(2.0 * yaw), T)
    c2 = np.bincount(g, np.cos(2.0 * yaw), T)
    axial = 0.5 * np.arctan2(s2, c2)
    corners = box_corners(center, axial, dims[:, 0], dims[:, 1])  # (T, 4, 2)
    valid = np.zeros((T, K), dtype=bool)
    valid[g, frame] = True
    order = np.argsort(tracks)  # tracks are already sorted: first-appearance order of ids
    return [StaticObstacle(id=ids[tracks[i]], polygon=corners[i], valid=valid[i]) for i in order]
