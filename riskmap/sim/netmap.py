"""A SUMO ``.net.xml`` as the static part of a :class:`~riskmap.scene.SceneMap`.

Read once with ElementTree (no simulation needed), in SUMO's network frame (metres, x east,
y north):

* **Lanes**: every lane that admits a vehicle class we care about, normal and internal (junction)
  lanes alike, so that successor chains run through junctions. ``lane_type`` is ``"vehicle"``
  where passenger cars may drive, ``"bus"`` for bus-only lanes, ``"bike"`` for bicycle-only lanes;
  sidewalks, walking areas and crossings (pedestrian-only) are not lanes. ``centerline`` is the
  lane shape (driving direction); ``successors`` follow the ``<connection>`` elements (the
  internal ``via`` lane where there is one, else the target lane, so a chain is
  lane -> internal lane(s) -> lane); ``left_id`` / ``right_id`` are the lanes of index +1 / -1 on
  the same edge (SUMO numbers lanes from the right, 0 = rightmost, a sidewalk where present) when
  those are lanes too; ``speed_limit`` is the lane's ``speed`` (m/s).
* **Crosswalks**: each crossing's centreline widened by its width (a polygon, not closed).
* **Signals**: for every controlled incoming drivable lane, its traffic light id, the link indices
  of its connections into the light's state string, and each link's direction
  (``s``traight, ``l``/``L`` left, ``r``/``R`` right, ``t`` turnaround); the stop line is a
  2-point segment across the lane at its end (lane width, perpendicular to the last segment).
* **Parking candidates**: normal vehicle lanes on edges with at least two vehicle lanes.
* **Road graph** (for drawing routes): every normal edge with a lane we keep (its end nodes,
  length, lanes and the classes they admit), every turn from one normal edge into another (the
  SUMO ``dir`` of its connections and the traffic light controlling it, if any) and the number
  of arms of every node (distinct neighbouring nodes over those edges).

A ``.net.xml.gz`` is read as well (the networks SUMO ships are partly gzipped).
"""

from __future__ import annotations

import gzip
import xml.etree.ElementTree as ET
from dataclasses import dataclass, field
from pathlib import Path
from typing import cast

import numpy as np

from riskmap.scene import Crosswalk, Lane
from riskmap.sim._tools import SimError
from riskmap.types import NDArrayF64

DEFAULT_LANE_WIDTH = 3.2  # m, SUMO's default when a lane has no width attribute
DEFAULT_CROSSING_WIDTH = 4.0  # m
# SUMO vehicle classes; "all" expands to these for the purpose of lane typing
_CLASSES = ("passenger", "bus", "bicycle", "pedestrian")
ARM_GAP_DEG = 30.0  # edge directions at a node closer than this are one arm
ARM_PROBE_M = 10.0  # m along an edge from its node: the point that gives its direction


@dataclass
class SignalGroup:
    """The links of one controlled incoming lane at one traffic light."""

    tls_id: str
    lane_id: str
    link_indices: list[int]
    directions: list[str]
    stop_line: NDArrayF64  # (2, 2) m, left end then right end seen in the driving direction


@dataclass
class EdgeInfo:
    """One normal edge of the road graph (metres, SUMO's network frame)."""

    id: str
    from_node: str
    to_node: str
    length: float  # m, the longest of its lanes
    lanes: list[str]  # the ids of the lanes kept (see the module docstring), by index
    allows: set[str]  # the classes of _CLASSES any of its lanes admits (sidewalks included)
    midpoint: NDArrayF64  # (2,) m, the middle point of its lanes' shapes


@dataclass
class Turn:
    """A movement from one normal edge into another through node ``node``.

    ``direction`` is SUMO's ``dir`` of its first connection (``s`` straight, ``l`` / ``L`` left /
    partly left, ``r`` / ``R`` right / partly right, ``t`` turnaround); ``tls_id`` the traffic
    light controlling it (None: unsignalised); ``length`` m the longest internal lane it uses.
    """

    from_edge: str
    to_edge: str
    node: str
    direction: str
    tls_id: str | None
    length: float


@dataclass
class NetMap:
    """The static map of a network (see the module docstring)."""

    lanes: list[Lane] = field(default_factory=list)
    crosswalks: list[Crosswalk] = field(default_factory=list)
    signals: list[SignalGroup] = field(default_factory=list)
    parking_lanes: list[tuple[str, str, int, float]] = field(default_factory=list)
    """(lane id, edge id, lane index, lane length m) of lanes where a parked car may block."""
    tls_ids: list[str] = field(default_factory=list)
    junction_ids: list[str] = field(default_factory=list)
    boundary: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 0.0)
    """(xmin, ymin, xmax, ymax) m of the network."""
    edges: dict[str, EdgeInfo] = field(default_factory=dict)
    turns: dict[tuple[str, str], Turn] = field(default_factory=dict)
    """(from edge, to edge) -> the turn between them (normal edges only)."""
    node_arms: dict[str, int] = field(default_factory=dict)
    """Node id -> its arms: the directions in which edges leave or enter it, those within
    ``ARM_GAP_DEG`` of each other counted once (3+: a junction)."""


def _shape(text: str | None, what: str) -> NDArrayF64:
    if not text:
        raise SimError(f"{what} has no shape")
    pts = np.array([[float(v) for v in p.split(",")[:2]] for p in text.split()], dtype=np.float64)
    if pts.shape[0] < 2:
        raise SimError(f"{what} shape has fewer than 2 points")
    return pts


def _allowed(lane: ET.Element) -> set[str]:
    """The classes of :data:`_CLASSES` a lane admits (from its allow / disallow lists)."""
    allow = lane.get("allow")
    if allow is not None:
        names = set(allow.split())
        return set(_CLASSES) if "all" in names else names & set(_CLASSES)
    disallow = set((lane.get("disallow") or "").split())
    return set() if "all" in disallow else set(_CLASSES) - disallow


def _lane_type(allowed: set[str]) -> str | None:
    if "passenger" in allowed:
        return "vehicle"
    if "bus" in allowed:
        return "bus"
    if "bicycle" in allowed:
        return "bike"
    return None


def offset_polyline(line: NDArrayF64, offset: float) -> NDArrayF64:
    """A polyline (P, 2) shifted ``offset`` m to its left (negative: right), mitred at joints."""
    d = np.diff(line, axis=0)
    d = d / np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-9)
    seg_n = np.stack([-d[:, 1], d[:, 0]], axis=1)  # (P-1, 2) left normals
    n = np.concatenate([seg_n[:1], seg_n[:-1] + seg_n[1:], seg_n[-1:]])
    n = n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-9)
    # mitre: keep the offset distance to each segment (capped for sharp joints)
    ref = np.concatenate([seg_n[:1], seg_n])
    cos = np.clip(np.einsum("pd,pd->p", n, ref), 0.5, 1.0)
    return cast(NDArrayF64, line + n * (offset / cos)[:, None])


def crossing_polygon(centerline: NDArrayF64, width: float) -> NDArrayF64:
    """The crossing centreline (P, 2) widened by ``width`` m: a (2P, 2) polygon, not closed."""
    left = offset_polyline(centerline, 0.5 * width)
    right = offset_polyline(centerline, -0.5 * width)
    return np.concatenate([left, right[::-1]])


def stop_line(centerline: NDArrayF64, width: float) -> NDArrayF64:
    """(2, 2) segment across a lane at its end: [left end, right end], ``width`` m long."""
    d = centerline[-1] - centerline[-2]
    d = d / max(float(np.linalg.norm(d)), 1e-9)
    n = np.array([-d[1], d[0]])
    return np.stack([centerline[-1] + 0.5 * width * n, centerline[-1] - 0.5 * width * n])


def _direction(line: NDArrayF64) -> float:
    """Angle (rad) from the first point of ``line`` (P, 2) to its point ARM_PROBE_M along it
    (its last point where it is shorter)."""
    seg = np.linalg.norm(np.diff(line, axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    probe = min(ARM_PROBE_M, float(s[-1]))
    x, y = np.interp(probe, s, line[:, 0]), np.interp(probe, s, line[:, 1])
    return float(np.arctan2(y - line[0, 1], x - line[0, 0]))


def count_arms(angles: NDArrayF64, gap_deg: float = ARM_GAP_DEG) -> int:
    """Distinct directions among ``angles`` (A,) rad: sorted around the circle, a new arm starts
    wherever the gap to the previous angle exceeds ``gap_deg``."""
    if angles.size == 0:
        return 0
    a = np.sort(np.remainder(angles, 2.0 * np.pi))
    gaps = np.diff(np.concatenate([a, a[:1] + 2.0 * np.pi]))
    arms = int((gaps > np.radians(gap_deg)).sum())
    return max(arms, 1)


def read_net_map(net_path: Path) -> NetMap:
    """Parse a ``.net.xml`` into a :class:`NetMap` (SUMO network frame, m)."""
    try:
        if str(net_path).endswith(".gz"):
            with gzip.open(net_path) as fh:
                root = ET.parse(fh).getroot()
        else:
            root = ET.parse(net_path).getroot()
    except (OSError, EOFError, ET.ParseError) as exc:
        raise SimError(f"cannot read network {net_path}: {exc}") from None

    out = NetMap()
    loc = root.find("location")
    if loc is not None and loc.get("convBoundary"):
        bb = [float(v) for v in loc.get("convBoundary", "0,0,0,0").split(",")]
        out.boundary = (bb[0], bb[1], bb[2], bb[3])

    types: dict[str, str] = {}
    shapes: dict[str, NDArrayF64] = {}
    widths: dict[str, float] = {}
    speeds: dict[str, float] = {}
    edge_lanes: dict[str, list[tuple[int, str]]] = {}
    lane_length: dict[str, float] = {}
    edge_allows: dict[str, set[str]] = {}
    edge_nodes: dict[str, tuple[str, str]] = {}
    for edge in root.iter("edge"):
        eid = edge.get("id", "")
        func = edge.get("function", "normal")
        if func == "normal":
            edge_nodes[eid] = (edge.get("from", ""), edge.get("to", ""))
            edge_allows[eid] = set()
        for lane in edge.iter("lane"):
            lid = lane.get("id", "")
            if func == "normal":
                edge_allows[eid] |= _allowed(lane)
            if func == "crossing":
                width = float(lane.get("width", DEFAULT_CROSSING_WIDTH))
                poly = crossing_polygon(_shape(lane.get("shape"), f"crossing {lid}"), width)
                out.crosswalks.append(Crosswalk(id=lid, polygon=poly))
                continue
            if func == "walkingarea":
                continue
            kind = _lane_type(_allowed(lane))
            if kind is None:
                continue
            types[lid] = kind
            lane_length[lid] = float(lane.get("length", 0.0))
            shapes[lid] = _shape(lane.get("shape"), f"lane {lid}")
            widths[lid] = float(lane.get("width", DEFAULT_LANE_WIDTH))
            speeds[lid] = float(lane.get("speed", 0.0))
            edge_lanes.setdefault(eid, []).append((int(lane.get("index", 0)), lid))
            if func == "normal" and kind == "vehicle":
                out.parking_lanes.append(
                    (lid, eid, int(lane.get("index", 0)), float(lane.get("length", 0.0)))
                )

    # Neighbours: same edge, index +-1, both lanes kept.
    left: dict[str, str] = {}
    right: dict[str, str] = {}
    for lanes in edge_lanes.values():
        by_index = dict(lanes)
        for idx, lid in lanes:
            if idx + 1 in by_index:
                left[lid] = by_index[idx + 1]
            if idx - 1 in by_index:
                right[lid] = by_index[idx - 1]
    vehicle_count = {
        eid: sum(types[lid] == "vehicle" for _, lid in lanes) for eid, lanes in edge_lanes.items()
    }
    out.parking_lanes = [p for p in out.parking_lanes if vehicle_count[p[1]] >= 2]

    # Successors and signal groups from the connections.
    successors: dict[str, list[str]] = {lid: [] for lid in types}
    groups: dict[tuple[str, str], SignalGroup] = {}
    turns: dict[tuple[str, str], Turn] = {}
    for con in root.iter("connection"):
        src = f"{con.get('from')}_{con.get('fromLane')}"
        if src not in types:
            continue
        dst = con.get("via") or f"{con.get('to')}_{con.get('toLane')}"
        if dst in types and dst not in successors[src]:
            successors[src].append(dst)
        tl = con.get("tl")
        e_from, e_to = con.get("from", ""), con.get("to", "")
        if e_from in edge_nodes and e_to in edge_nodes and dst in types:
            turn = turns.get((e_from, e_to))
            if turn is None:
                node = edge_nodes[e_from][1]
                turn = Turn(e_from, e_to, node, con.get("dir", "s"), tl, 0.0)
                turns[(e_from, e_to)] = turn
            if dst.startswith(":"):
                turn.length = max(turn.length, lane_length.get(dst, 0.0))
        if tl is not None and types[src] in ("vehicle", "bus") and not src.startswith(":"):
            group = groups.get((tl, src))
            if group is None:
                group = SignalGroup(tl, src, [], [], stop_line(shapes[src], widths[src]))
                groups[(tl, src)] = group
            group.link_indices.append(int(con.get("linkIndex", -1)))
            group.directions.append(con.get("dir", "s"))
    out.signals = list(groups.values())
    out.tls_ids = sorted({g.tls_id for g in out.signals})
    out.junction_ids = [
        j.get("id", "") for j in root.iter("junction") if j.get("type") != "internal"
    ]

    # zero-length lanes (junction-internal lanes whose shape is two identical points) cannot be
    # reference lines: drop them and let their predecessors connect to their successors
    degenerate = {
        lid
        for lid in types
        if np.linalg.norm(np.diff(np.asarray(shapes[lid]), axis=0), axis=1).sum() < 1e-3
    }

    def linked(lid: str, depth: int = 0) -> list[str]:
        out_ids: list[str] = []
        for nxt in successors[lid]:
            if nxt not in degenerate:
                out_ids.append(nxt)
            elif depth < 4:
                out_ids.extend(x for x in linked(nxt, depth + 1) if x not in out_ids)
        return out_ids

    # the road graph over the normal edges with a kept lane
    directions: dict[str, list[float]] = {}
    for eid, lanes in edge_lanes.items():
        if eid not in edge_nodes:
            continue
        a, b = edge_nodes[eid]
        ids = [lid for _, lid in sorted(lanes)]
        mid = np.concatenate([shapes[lid] for lid in ids]).mean(axis=0)
        length = max(lane_length[lid] for lid in ids)
        out.edges[eid] = EdgeInfo(eid, a, b, length, ids, edge_allows[eid], mid)
        line = shapes[ids[0]]
        directions.setdefault(a, []).append(_direction(line))
        directions.setdefault(b, []).append(_direction(line[::-1]))
    out.turns = {k: v for k, v in turns.items() if k[0] in out.edges and k[1] in out.edges}
    out.node_arms = {n: count_arms(np.array(d)) for n, d in directions.items()}

    out.lanes = [
        Lane(
            id=lid,
            centerline=shapes[lid],
            successors=linked(lid),
            left_id=left.get(lid),
            right_id=right.get(lid),
            speed_limit=speeds[lid] if speeds[lid] > 0.0 else None,
            lane_type=kind,
        )
        for lid, kind in types.items()
        if lid not in degenerate
    ]
    return out
