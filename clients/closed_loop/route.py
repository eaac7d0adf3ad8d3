"""Geometry of the ego's route: lane chains, route lanes, stop-line crossings (SUMO's frame, m)."""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from riskmap.geometry.polyline import (
    join_polylines,
    project_points,
    segment_distance,
    slice_polyline,
)
from riskmap.scene import Lane
from riskmap.types import NDArrayBool, NDArrayF64


# ---------------------------------------------------------------------------------------------
# Geometry helpers (vectorised; SUMO's network frame, metres)
# ---------------------------------------------------------------------------------------------
def yaw_to_compass(yaw: float) -> float:
    """Yaw (rad, CCW from +x) -> SUMO compass degrees (0 north, clockwise) in [0, 360)."""
    return float((90.0 - math.degrees(yaw)) % 360.0)


def segment_crossings(
    p: NDArrayF64, q: NDArrayF64, a: NDArrayF64, b: NDArrayF64
) -> tuple[NDArrayBool, NDArrayF64]:
    """Where the moving point's step p -> q (2,) crosses segments a -> b (G, 2).

    Returns (G,) bool, True where the step reaches or passes the segment (0 < t <= 1 along the
    step, 0 <= u <= 1 along the segment), and (G,) the dot product of the step with each
    segment's forward normal ``rot90(a - b)`` (positive: crossing forwards, for stop lines given
    as [left end, right end] seen in the driving direction).
    """
    r = q - p  # (2,)
    s = b - a  # (G, 2)
    denom = r[0] * s[:, 1] - r[1] * s[:, 0]
    ap = a - p
    ok = np.abs(denom) > 1e-12
    safe = np.where(ok, denom, 1.0)
    t = (ap[:, 0] * s[:, 1] - ap[:, 1] * s[:, 0]) / safe
    u = (ap[:, 0] * r[1] - ap[:, 1] * r[0]) / safe
    hit = ok & (t > 0.0) & (t <= 1.0) & (u >= 0.0) & (u <= 1.0)
    forward = np.stack([-s[:, 1], s[:, 0]], axis=1)  # rot90 of (right - left)
    return hit, forward @ r


def edge_of(lane_id: str) -> str:
    return lane_id.rsplit("_", 1)[0]


def _lanes_by_edge(lanes: dict[str, Lane]) -> dict[str, list[str]]:
    """Normal vehicle lane ids (not bus or bike lanes: the ego is a car) per edge id, rightmost
    (index 0) first."""
    on_edge: dict[str, list[str]] = {}
    for lid, ln in lanes.items():
        if not lid.startswith(":") and ln.lane_type == "vehicle":
            on_edge.setdefault(edge_of(lid), []).append(lid)
    for ids in on_edge.values():
        ids.sort(key=lambda lid: int(lid.rsplit("_", 1)[1]))
    return on_edge


def lane_links(lanes: dict[str, Lane], lid: str, target: str | None) -> list[list[str]]:
    """Paths ``[internal lane ..., lane on target]`` from lane ``lid`` into edge ``target`` (into
    any normal lane where ``target`` is None), through up to 4 junction-internal ``:``-lanes."""
    out: list[list[str]] = []
    stack: list[tuple[str, list[str]]] = [(lid, [])]
    while stack:
        cur, path = stack.pop()
        for nxt in lanes[cur].successors:
            if nxt not in lanes or nxt in path:
                continue
            if nxt.startswith(":"):
                if len(path) < 4:
                    stack.append((nxt, [*path, nxt]))
            elif target is None or edge_of(nxt) == target:
                out.append([*path, nxt])
    return out


def lane_chain(
    lanes: dict[str, Lane], route_edges: Sequence[str], start_lane: str, max_edges: int = 12
) -> list[str]:
    """The lane ids to follow along ``route_edges`` (the first one holds ``start_lane``).

    Successor chains run through junction-internal lanes (``:``-ids, up to 4 in a row). On each
    edge the chain takes the lane from which the route can be followed furthest without a lane
    change (dynamic programming backwards over at most ``max_edges`` edges); where its current
    lane cannot go on, it switches to the best lane of that edge (the chain then jumps sideways
    by a lane width). ``start_lane`` is kept where it is as good as any.
    """
    edges = list(route_edges[:max_edges])
    on_edge = _lanes_by_edge(lanes)
    n = len(edges)
    reach: list[dict[str, int]] = [{} for _ in range(n)]
    for i in range(n - 1, -1, -1):
        for lid in on_edge.get(edges[i], []):
            if i == n - 1:
                reach[i][lid] = 0
                continue
            nxt = [p[-1] for p in lane_links(lanes, lid, edges[i + 1])]
            reach[i][lid] = 1 + max((reach[i + 1].get(x, 0) for x in nxt), default=-1)

    def best_on(i: int, near: str | None) -> str | None:
        cands = reach[i]
        if not cands:
            return None
        top = max(cands.values())
        good = [lid for lid, r in cands.items() if r == top]
        if near in good:
            return near
        idx = int(near.rsplit("_", 1)[1]) if near and not near.startswith(":") else 0
        return min(good, key=lambda lid: abs(int(lid.rsplit("_", 1)[1]) - idx))

    chain: list[str] = []
    cur = best_on(0, start_lane if start_lane in reach[0] else None) if n else None
    if cur is None:
        return [start_lane] if start_lane in lanes else []
    chain.append(cur)
    for i in range(n - 1):
        paths = lane_links(lanes, cur, edges[i + 1])
        if not paths:  # a lane change is needed: switch to the best lane of this edge
            alt = best_on(i, cur)
            paths = lane_links(lanes, alt, edges[i + 1]) if alt is not None else []
            if alt is None or not paths:
                break
            chain[-1] = alt
        path = max(paths, key=lambda p: reach[i + 1].get(p[-1], -1))
        chain.extend(path)
        cur = path[-1]
    return chain


@dataclass
class RouteLanes:
    """Which lanes may carry the ego's reference lines along its route.

    Attributes:
        following: lanes that follow the route: normal lanes of a route edge with a connection
            into the next route edge (every lane of the last edge), and the junction-internal
            lanes of those connections.
        diverging: lane id -> edge id of the normal lanes of route edges that do not connect
            into the next route edge (a turn lane the route does not take): usable to pass
            something while the edge's end is still far ahead.
        seg_a, seg_b: (N, 2) m, the centreline segments of all those lanes (map frame), for
            :meth:`distance`.
    """

    following: set[str]
    diverging: dict[str, str]
    seg_a: NDArrayF64 = field(default_factory=lambda: np.zeros((0, 2)))
    seg_b: NDArrayF64 = field(default_factory=lambda: np.zeros((0, 2)))

    def distance(self, xy: NDArrayF64) -> float:
        """Distance (m) from point ``xy`` (2,) (map frame) to the nearest centreline of a lane of
        the route's edges (inf without any)."""
        if len(self.seg_a) == 0:
            return math.inf
        return float(segment_distance(np.asarray(xy)[None], self.seg_a, self.seg_b)[0].min())

    @classmethod
    def build(cls, lanes: dict[str, Lane], route_edges: Sequence[str]) -> RouteLanes:
        on_edge = _lanes_by_edge(lanes)
        following: set[str] = set()
        diverging: dict[str, str] = {}
        edges = list(route_edges)
        for i, e in enumerate(edges):
            for lid in on_edge.get(e, []):
                if i == len(edges) - 1:
                    following.add(lid)
                    continue
                paths = lane_links(lanes, lid, edges[i + 1])
                if paths:
                    following.add(lid)
                    following.update(x for p in paths for x in p[:-1])
                else:
                    diverging[lid] = e
        lines = [lanes[lid].centerline for lid in sorted(following | set(diverging))]
        lines = [ln for ln in lines if len(ln) >= 2]
        seg_a = np.concatenate([ln[:-1] for ln in lines]) if lines else np.zeros((0, 2))
        seg_b = np.concatenate([ln[1:] for ln in lines]) if lines else np.zeros((0, 2))
        return cls(following, diverging, seg_a, seg_b)


@dataclass
class RouteChain:
    """The ego's route as one polyline: ``line`` (P, 2) m, ``stations`` (P,) m of arc length.

    ``lane_ids`` and ``lane_end`` (L,) m: each chain lane and the station where it ends.
    """

    lane_ids: list[str]
    line: NDArrayF64
    stations: NDArrayF64
    lane_end: NDArrayF64

    @classmethod
    def build(cls, lanes: dict[str, Lane], ids: list[str]) -> RouteChain:
        lines = [lanes[i].centerline for i in ids]
        lengths = np.array([np.linalg.norm(np.diff(ln, axis=0), axis=1).sum() for ln in lines])
        line = join_polylines(lines)
        st = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(line, axis=0), axis=1))])
        # chain joins may add a short lateral jump; scale lane ends onto the joined length
        ends = np.cumsum(lengths) * (st[-1] / max(float(lengths.sum()), 1e-9))
        return cls(ids, line, st, ends)

    @property
    def length(self) -> float:
        return float(self.stations[-1])

    def locate(self, xy: NDArrayF64, near: float, behind: float = 5.0, ahead: float = 40.0):
        """(station m, distance m) of point ``xy`` (2,) on the chain within [near - behind,
        near + ahead] (a window, so that a route passing itself cannot jump)."""
        s0 = max(near - behind, 0.0)
        part = slice_polyline(self.line, s0, min(near + ahead, self.length))
        if part.shape[0] < 2 or np.linalg.norm(part[-1] - part[0]) < 1e-6:
            d = float(np.linalg.norm(self.line[-1] - xy))
            return self.length, d
        dist, station, _ = project_points(xy[None], part)
        return s0 + float(station[0]), float(dist[0])

    def points_at(self, s: NDArrayF64) -> NDArrayF64:
        """Points (M, 2) at stations ``s`` (M,) m (clipped to the chain)."""
        s = np.clip(s, 0.0, self.length)
        return np.stack(
            [
                np.interp(s, self.stations, self.line[:, 0]),
                np.interp(s, self.stations, self.line[:, 1]),
            ],
            axis=1,
        )


def polygon_box(poly: NDArrayF64) -> NDArrayF64:
    """[x, y, yaw, length, width] of a rectangle given as 4 corners (4, 2) in order."""
    centre = poly.mean(axis=0)
    e1, e2 = poly[1] - poly[0], poly[2] - poly[1]
    length, width = float(np.linalg.norm(e1)), float(np.linalg.norm(e2))
    yaw = math.atan2(e1[1], e1[0])
    if width > length:
        length, width, yaw = width, length, math.atan2(e2[1], e2[0])
    return np.array([centre[0], centre[1], yaw, length, width])
