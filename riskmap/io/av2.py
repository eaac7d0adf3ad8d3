"""Argoverse 2 Motion Forecasting scenarios (``scenario_*.parquet`` + ``log_map_archive_*.json``).

A scenario folder holds one long-format parquet table, one row per (track, timestep), and the
local HD map. Positions, headings and velocities are already in the city frame (metres, radians
CCW from +x, m/s), box centres, 10 Hz.

What the format lacks, and what this reader does about it:

* No box sizes: per-type defaults (:data:`DEFAULT_SIZES`, length x width in metres).
* No traffic-light states (nor signal positions): ``SceneMap.traffic_lights`` is empty.
* No speed limits: every lane's ``speed_limit`` is None.
* ``observed`` marks the challenge's 5 s history (not a validity flag): every row present is a
  measurement, so ``valid`` is "a row exists"; the number of observed steps goes to ``meta``.
* Static categories (``static``, ``background``, ``construction``, ``riderless_bicycle``): a track
  whose positions span at most :data:`STATIC_SPAN_M` over its life becomes a
  :class:`~riskmap.scene.StaticObstacle` (a default-sized box at its median pose, valid on the
  frames it was seen) and is left out of the tracks; one that moves stays an ``unknown`` agent.
* Drivable areas are not read (``SceneMap`` has no field for them).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any, cast

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from riskmap.contract import AGENT_TYPES, DT
from riskmap.scene import Crosswalk, Lane, Scene, SceneError, SceneMap, StaticObstacle, Tracks
from riskmap.types import NDArrayF64

EGO_TRACK_ID = "AV"
STATIC_SPAN_M = 1.5  # m: a static-category track moving less than this is a static obstacle
REQUIRED_COLUMNS: tuple[str, ...] = (
    "track_id",
    "object_type",
    "timestep",
    "position_x",
    "position_y",
    "heading",
    "velocity_x",
    "velocity_y",
    "observed",
)
OPTIONAL_COLUMNS: tuple[str, ...] = (
    "scenario_id",
    "focal_track_id",
    "city",
    "num_timestamps",
    "start_timestamp",
)

# AV2 object_type -> our agent type
TYPE_MAP: dict[str, str] = {
    "vehicle": "vehicle",
    "bus": "vehicle",
    "pedestrian": "pedestrian",
    "cyclist": "cyclist",
    "motorcyclist": "cyclist",
}
STATIC_TYPES = frozenset({"static", "background", "construction", "riderless_bicycle"})
# [length, width] m per AV2 object_type; anything else gets DEFAULT_SIZE
DEFAULT_SIZES: dict[str, tuple[float, float]] = {
    "vehicle": (4.5, 2.0),
    "bus": (12.0, 2.6),
    "pedestrian": (0.6, 0.6),
    "cyclist": (1.8, 0.7),
    "motorcyclist": (1.8, 0.7),
    "riderless_bicycle": (1.8, 0.7),
}
DEFAULT_SIZE = (1.0, 1.0)
LANE_TYPES = {"VEHICLE": "vehicle", "BUS": "bus", "BIKE": "bike"}


def _one_file(folder: Path, pattern: str) -> Path:
    found = sorted(folder.glob(pattern))
    if len(found) != 1:
        what = "no file" if not found else f"{len(found)} files"
        raise SceneError(f"{folder}: expected one {pattern}, found {what}")
    return found[0]


def _wrap(yaw: NDArrayF64) -> NDArrayF64:
    """Angles (any shape, rad) wrapped to (-pi, pi]."""
    return np.pi - np.mod(np.pi - yaw, 2.0 * np.pi)


def _read_table(path: Path) -> dict[str, np.ndarray]:
    """The scenario table as numpy columns; SceneError naming the file on any defect."""
    try:
        schema = pq.read_schema(path)
        missing = [c for c in REQUIRED_COLUMNS if c not in schema.names]
        if missing:
            raise SceneError(f"{path}: missing column(s) {', '.join(missing)}")
        columns = [*REQUIRED_COLUMNS, *(c for c in OPTIONAL_COLUMNS if c in schema.names)]
        table = pq.read_table(path, columns=columns)
    except (OSError, pa.ArrowException) as exc:
        raise SceneError(f"{path}: cannot read parquet ({exc})") from None
    if table.num_rows == 0:
        raise SceneError(f"{path}: the table has no rows")
    out: dict[str, np.ndarray] = {}
    for name in columns:
        col = table.column(name)
        if name in REQUIRED_COLUMNS and col.null_count:
            raise SceneError(f"{path}: column {name} has {col.null_count} null value(s)")
        out[name] = col.to_numpy(zero_copy_only=False)
    return out


def _opt_id(value: Any) -> str | None:
    return None if value is None else str(value)


def _read_map(path: Path) -> SceneMap:
    """Lanes and pedestrian crossings of a ``log_map_archive_*.json`` (city frame, z dropped)."""
    try:
        doc = json.loads(path.read_text())
    except OSError as exc:
        raise SceneError(f"{path}: cannot read ({exc})") from None
    except json.JSONDecodeError as exc:
        raise SceneError(f"{path}: not valid JSON, truncated? ({exc})") from None
    return parse_map(doc, str(path))


def parse_map(doc: dict[str, Any], where: str) -> SceneMap:
    """Lanes and pedestrian crossings of a decoded AV2 map document (city frame, z dropped).

    Lane segments need a ``centerline``; ``where`` names the source in error messages.
    """
    try:
        lanes = [
            Lane(
                id=str(seg["id"]),
                centerline=np.array(
                    [(p["x"], p["y"]) for p in seg["centerline"]], dtype=np.float64
                ),
                successors=[str(s) for s in seg.get("successors") or []],
                left_id=None
                if seg.get("left_neighbor_id") is None
                else str(seg["left_neighbor_id"]),
                right_id=None
                if seg.get("right_neighbor_id") is None
                else str(seg["right_neighbor_id"]),
                lane_type=LANE_TYPES.get(str(seg.get("lane_type", "VEHICLE")).upper(), "vehicle"),
            )
            for seg in doc["lane_segments"].values()
        ]
        crosswalks = []
        for pc in doc.get("pedestrian_crossings", {}).values():
            e1 = np.array([(p["x"], p["y"]) for p in pc["edge1"]], dtype=np.float64)
            e2 = np.array([(p["x"], p["y"]) for p in pc["edge2"]], dtype=np.float64)
            # edges usually run the same way; if they run opposite ways, do not reverse e2
            same_way = np.linalg.norm(e1[0] - e2[0]) + np.linalg.norm(e1[-1] - e2[-1]) <= (
                np.linalg.norm(e1[0] - e2[-1]) + np.linalg.norm(e1[-1] - e2[0])
            )
            polygon = np.concatenate([e1, e2[::-1] if same_way else e2])
            crosswalks.append(Crosswalk(id=str(pc["id"]), polygon=polygon))
    except (KeyError, TypeError, AttributeError, IndexError) as exc:
        raise SceneError(f"{where}: malformed map, missing or bad field {exc}") from None
    except SceneError as exc:
        raise SceneError(f"{where}: {exc}") from None
    return SceneMap(lanes=lanes, crosswalks=crosswalks)


def _box(center: NDArrayF64, yaw: float, length: float, width: float) -> NDArrayF64:
    """(4, 2) corners of a box centred at ``center`` (2,) with heading ``yaw`` rad, CCW order."""
    c, s = np.cos(yaw), np.sin(yaw)
    local = 0.5 * np.array([[length, width], [-length, width], [-length, -width], [length, -width]])
    return cast(NDArrayF64, center + local @ np.array([[c, s], [-s, c]]))


def read_av2_scenario(folder: Path) -> Scene:
    """Read one AV2 motion-forecasting scenario folder into a :class:`Scene`.

    Args:
        folder: holds exactly one ``scenario_*.parquet`` and one ``log_map_archive_*.json``.

    Returns:
        A Scene with source ``"av2-motion"``, K = ``num_timestamps`` frames (110 for the standard
        11 s scenarios) at 0.1 s, the ``"AV"`` track as ego, tracks in order of first appearance,
        ``states`` (N, K, 5) ``[x, y, yaw, vx, vy]`` in the city frame. ``meta`` carries
        ``city``, ``focal_track_id``, ``start_time_ns`` and ``observed_steps`` where present.

    Raises:
        SceneError: a missing, unreadable or truncated file, a missing column, null values,
            duplicate (track, timestep) rows, or no ``"AV"`` track; the message names the file.
    """
    folder = Path(folder)
    if not folder.is_dir():
        raise SceneError(f"{folder}: not a scenario folder")
    table_path = _one_file(folder, "scenario_*.parquet")
    cols = _read_table(table_path)
    scene_map = _read_map(_one_file(folder, "log_map_archive_*.json"))

    step = cols["timestep"].astype(np.int64)
    K = int(cols["num_timestamps"][0]) if "num_timestamps" in cols else int(step.max()) + 1
    if step.min() < 0 or step.max() >= K:
        raise SceneError(f"{table_path}: timestep outside 0..{K - 1}")
    raw_ids = cols["track_id"].astype(str)
    uniq, first, inverse = np.unique(raw_ids, return_index=True, return_inverse=True)
    order = np.argsort(first)  # tracks in order of first appearance
    rank = np.empty_like(order)
    rank[order] = np.arange(order.size)
    row = rank[inverse]
    ids = [str(u) for u in uniq[order]]
    N = len(ids)
    if np.unique(row * K + step).size != step.size:
        raise SceneError(f"{table_path}: duplicate (track_id, timestep) rows")
    if EGO_TRACK_ID not in ids:
        raise SceneError(f"{table_path}: no ego track (track_id {EGO_TRACK_ID!r})")

    states = np.zeros((N, K, 5))
    valid = np.zeros((N, K), dtype=bool)
    fields = ("position_x", "position_y", "heading", "velocity_x", "velocity_y")
    states[row, step] = np.stack([cols[f].astype(np.float64) for f in fields], axis=-1)
    states[..., 2] = _wrap(states[..., 2])
    valid[row, step] = True
    bad = valid & ~np.isfinite(states).all(axis=-1)
    if bad.any():
        raise SceneError(f"{table_path}: {int(bad.sum())} row(s) with non-finite values")

    av2_type = np.empty(N, dtype=object)
    av2_type[row] = cols["object_type"].astype(str)
    sizes = np.array([DEFAULT_SIZES.get(t, DEFAULT_SIZE) for t in av2_type], dtype=np.float64)
    types = np.array([AGENT_TYPES.index(TYPE_MAP.get(t, "unknown")) for t in av2_type])

    # static-category tracks that never move -> static obstacles
    keep = np.ones(N, dtype=bool)
    for n in range(N):
        if av2_type[n] not in STATIC_TYPES or ids[n] == EGO_TRACK_ID:
            continue
        xy = states[n, valid[n], :2]
        if np.linalg.norm(np.ptp(xy, axis=0)) > STATIC_SPAN_M:
            continue
        yaw = states[n, valid[n], 2]
        mean_yaw = float(np.arctan2(np.sin(yaw).mean(), np.cos(yaw).mean()))
        scene_map.static_obstacles.append(
            StaticObstacle(
                id=ids[n], polygon=_box(np.median(xy, axis=0), mean_yaw, *sizes[n]), valid=valid[n]
            )
        )
        keep[n] = False

    tracks = Tracks.kept(ids, states, valid, sizes, types, keep, EGO_TRACK_ID)
    meta: dict[str, Any] = {"av2_object_types": dict(zip(ids, av2_type.tolist(), strict=True))}
    observed = cols["observed"].astype(bool)
    meta["observed_steps"] = int(step[observed].max()) + 1 if observed.any() else 0
    for key in ("city", "focal_track_id"):
        if key in cols:
            meta[key] = str(cols[key][0])
    if "start_timestamp" in cols:
        meta["start_time_ns"] = int(cols["start_timestamp"][0])
    scene_id = str(cols["scenario_id"][0]) if "scenario_id" in cols else folder.name
    try:
        return Scene(
            scene_id=scene_id,
            source="av2-motion",
            timestamps=cast(NDArrayF64, np.arange(K) * DT),
            tracks=tracks,
            map=scene_map,
            dt=DT,
            meta=meta,
        )
    except SceneError as exc:
        raise SceneError(f"{table_path}: {exc}") from None
