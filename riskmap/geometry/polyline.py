"""Polylines: arc-length resampling and reference lines with a Frenet frame.

All coordinates are metres in whatever frame the caller uses (the planner uses the ego frame).
"""

from __future__ import annotations

import functools
from dataclasses import dataclass
from typing import cast

import numpy as np

from riskmap.types import NDArrayF64

DEDUPE_EPS = 1e-6  # m: consecutive points closer than this are duplicates


def dedupe_points(points: NDArrayF64, eps: float = DEDUPE_EPS) -> NDArrayF64:
    """Drop consecutive duplicate points of a polyline.

    Args:
        points: (P, 2) polyline, m, any frame.
        eps: points closer than this to the previous one are dropped, m.

    Returns:
        (P', 2) the polyline without its repeated points (P' <= P), same frame.
    """
    points = np.asarray(points, dtype=np.float64)
    if len(points) < 2:
        return points
    keep = np.ones(len(points), dtype=bool)
    keep[1:] = np.linalg.norm(np.diff(points, axis=0), axis=1) > eps
    return points[keep]


def segment_distance(
    points: NDArrayF64, a: NDArrayF64, b: NDArrayF64
) -> tuple[NDArrayF64, NDArrayF64]:
    """Distances of points to segments, metres, any one frame.

    Args:
        points: (M, 2) points.
        a, b: (S, 2) segment starts and ends.

    Returns:
        (M, S) distances and (M, S) fractions along each segment of the closest point.
    """
    ab = b - a
    ab2 = np.maximum(np.einsum("sd,sd->s", ab, ab), 1e-12)
    ap = points[:, None, :] - a[None]
    u = np.clip(np.einsum("msd,sd->ms", ap, ab) / ab2, 0.0, 1.0)
    closest = a[None] + u[..., None] * ab[None]
    return np.linalg.norm(points[:, None, :] - closest, axis=-1), u


def project_points(
    points: NDArrayF64, line: NDArrayF64
) -> tuple[NDArrayF64, NDArrayF64, NDArrayF64]:
    """Project points on a polyline.

    Args:
        points: (M, 2) points, m.
        line: (P, 2) polyline, m, the same frame.

    Returns:
        distance (M,) m to the line, station (M,) m along it from its first point, and the
        heading (M,) rad of the closest segment, in the points' frame.
    """
    d, u = segment_distance(points, line[:-1], line[1:])
    seg = np.argmin(d, axis=1)
    rows = np.arange(points.shape[0])
    delta = np.diff(line, axis=0)
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(delta, axis=1))])
    station = s[seg] + u[rows, seg] * (s[seg + 1] - s[seg])
    return d[rows, seg], station, np.arctan2(delta[seg, 1], delta[seg, 0])


def slice_polyline(line: NDArrayF64, s0: float, s1: float) -> NDArrayF64:
    """The part of a polyline between two stations.

    Args:
        line: (P, 2) polyline, m.
        s0, s1: stations along it, m, s0 < s1 (clipped to the line).

    Returns:
        (Q, 2) the points of the line between s0 and s1, its ends interpolated, same frame.
    """
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(line, axis=0), axis=1))])
    s0, s1 = max(s0, 0.0), min(s1, s[-1])
    inner = line[(s > s0) & (s < s1)]
    ends = np.stack([np.interp([s0, s1], s, line[:, 0]), np.interp([s0, s1], s, line[:, 1])], 1)
    return np.concatenate([ends[:1], inner, ends[1:]])


def join_polylines(lines: list[NDArrayF64]) -> NDArrayF64:
    """Join polylines end to start into one.

    Args:
        lines: polylines (P_i, 2), m, one frame, each starting where the previous ends.

    Returns:
        (P, 2) the joined line, repeated joint points (< 1 cm apart) dropped.
    """
    out = np.concatenate(lines)
    keep = np.concatenate([[True], np.linalg.norm(np.diff(out, axis=0), axis=1) > 0.01])
    return cast(NDArrayF64, out[keep])


def nearest_on_polylines(xy: NDArrayF64, lines: list[NDArrayF64]) -> tuple[NDArrayF64, NDArrayF64]:
    """The nearest point of each of several polylines to one point (one vectorised pass
    over all segments).

    Args:
        xy: (2,) the point, m.
        lines: L polylines (P_i, 2), m, the same frame.

    Returns:
        distance (L,) m from ``xy`` to each line, and the heading (L,) rad of each line's
        closest segment.
    """
    a = np.concatenate([ln[:-1] for ln in lines])
    b = np.concatenate([ln[1:] for ln in lines])
    counts = np.array([len(ln) - 1 for ln in lines])
    owner = np.repeat(np.arange(len(lines)), counts)
    d = segment_distance(xy[None], a, b)[0][0]
    first = np.concatenate([[0], np.cumsum(counts)[:-1]])
    best = np.lexsort((d, owner))[first]  # per line, its segment nearest to xy
    delta = b[best] - a[best]
    return d[best], np.arctan2(delta[:, 1], delta[:, 0])


def arc_length(points: NDArrayF64) -> NDArrayF64:
    """Cumulative arc length of a polyline.

    Args:
        points: (P, 2) polyline, m.

    Returns:
        (P,) arc length at each point, m, starting at 0.
    """
    seg = np.linalg.norm(np.diff(points, axis=0), axis=1)
    return np.concatenate(([0.0], np.cumsum(seg)))


def resample_polyline(points: NDArrayF64, num: int) -> NDArrayF64:
    """Resample a polyline to points equally spaced in arc length.

    Args:
        points: (P, 2) polyline, m (a single point, or a zero-length line, is repeated).
        num: the number of points wanted.

    Returns:
        (num, 2) the resampled line, same frame.
    """
    points = np.asarray(points, dtype=np.float64)
    s = arc_length(points) if len(points) > 1 else np.zeros(1)
    if s[-1] <= 0.0:
        return np.repeat(points[:1], num, axis=0)
    q = np.linspace(0.0, s[-1], num)
    return np.stack((np.interp(q, s, points[:, 0]), np.interp(q, s, points[:, 1])), axis=-1)


def resample_polylines(polylines: list[NDArrayF64], num: int) -> NDArrayF64:
    """:func:`resample_polyline` for L polylines at once.

    The polylines are padded with their last point (zero-length segments, which no query falls
    into) and every query point finds its segment by counting arc lengths, so the result equals
    resampling each one on its own.

    Args:
        polylines: L polylines (P_i, 2), m, one frame.
        num: points per resampled line.

    Returns:
        (L, num, 2) the resampled lines, same frame.
    """
    n = len(polylines)
    if n == 0:
        return np.zeros((0, num, 2))
    counts = np.array([len(p) for p in polylines])
    pts = np.empty((n, int(counts.max()), 2))
    for i, p in enumerate(polylines):
        pts[i, : len(p)] = p
        pts[i, len(p) :] = p[-1]
    seg = np.linalg.norm(np.diff(pts, axis=1), axis=2)  # (L, P - 1)
    s = np.concatenate((np.zeros((n, 1)), np.cumsum(seg, axis=1)), axis=1)  # (L, P)
    if s.shape[1] < 2:  # single points everywhere
        return np.repeat(pts[:, :1], num, axis=1)
    q = np.linspace(0.0, 1.0, num)[None, :] * s[:, -1:]  # (L, num)
    # the last vertex at or before each query (np.interp's segment), clipped to a segment start
    i = np.sum(s[:, None, :] <= q[:, :, None], axis=2) - 1
    i = np.clip(i, 0, s.shape[1] - 2)
    s0 = np.take_along_axis(s, i, axis=1)
    span = np.take_along_axis(s, i + 1, axis=1) - s0
    f = np.where(span > 0.0, (q - s0) / np.where(span > 0.0, span, 1.0), 0.0)[..., None]
    a = np.take_along_axis(pts, i[..., None], axis=1)
    b = np.take_along_axis(pts, (i + 1)[..., None], axis=1)
    return a + f * (b - a)


FILLET_RADIUS = 10.0  # m, corners of a raw centreline are rounded to this radius where room allows
FILLET_POINTS = 9  # points per rounded corner


def round_corners(
    points: NDArrayF64, radius: float = FILLET_RADIUS, num: int = FILLET_POINTS
) -> NDArrayF64:
    """Replace every interior vertex of a polyline by a circular arc (a fillet).

    A centreline from a map is often coarse where it turns (a junction's internal lane can be a
    few points with a 60 degree corner): followed literally its curvature is unbounded and no
    vehicle could track it. Each vertex with deflection theta becomes an arc tangent to both
    segments, of radius ``radius`` where the segments are long enough, else of the radius whose
    tangent points lie at half the shorter segment (tangent length ``min(radius * tan(theta /
    2), len_in / 2, len_out / 2)``). Straight stretches stay exactly where they are; densely
    sampled curves (small deflections) move by millimetres.

    Args:
        points: (P, 2) polyline without consecutive duplicates, metres.

    Returns:
        (P', 2) with the first and last points unchanged.
    """
    pts = np.asarray(points, dtype=np.float64)
    if len(pts) < 3:
        return pts
    seg = np.diff(pts, axis=0)
    length = np.linalg.norm(seg, axis=1)
    u = seg / np.maximum(length, 1e-12)[:, None]
    u_in, u_out = u[:-1], u[1:]  # (V, 2) at the V interior vertices
    cross = u_in[:, 0] * u_out[:, 1] - u_in[:, 1] * u_out[:, 0]
    dot = np.einsum("ij,ij->i", u_in, u_out)
    theta = np.arctan2(np.abs(cross), dot)  # deflection in [0, pi]
    theta = np.minimum(theta, np.pi - 1e-3)
    tan_half = np.tan(theta / 2.0)
    c = np.minimum.reduce((radius * tan_half, length[:-1] / 2.0, length[1:] / 2.0))
    r = c / np.maximum(tan_half, 1e-12)  # (V,) the arc's radius
    side = np.where(cross >= 0, 1.0, -1.0)  # left turn: the centre lies to the left
    vertex = pts[1:-1]
    p_in = vertex - c[:, None] * u_in
    normal_in = np.stack((-u_in[:, 1], u_in[:, 0]), axis=-1) * side[:, None]
    centre = p_in + r[:, None] * normal_in
    start = np.arctan2(p_in[:, 1] - centre[:, 1], p_in[:, 0] - centre[:, 0])
    frac = np.linspace(0.0, 1.0, num)
    ang = start[:, None] + side[:, None] * theta[:, None] * frac[None, :]  # (V, num)
    arc = centre[:, None, :] + r[:, None, None] * np.stack((np.cos(ang), np.sin(ang)), axis=-1)
    straight = (theta < 1e-6)[:, None, None]  # collinear: the arc degenerates to the vertex
    arc = np.where(straight, vertex[:, None, :], arc)
    return dedupe_points(np.concatenate((pts[:1], arc.reshape(-1, 2), pts[-1:])))


def _smooth(values: NDArrayF64, window: int) -> NDArrayF64:
    """Centred moving average (P,) with edge padding; ``window`` odd."""
    if window <= 1 or len(values) < 3:
        return values
    half = window // 2
    padded = np.pad(values, half, mode="edge")
    kernel = np.full(window, 1.0 / window)
    return np.convolve(padded, kernel, mode="valid")


@dataclass(frozen=True)
class ReferenceLine:
    """A centreline resampled at uniform arc-length spacing, with heading and curvature.

    Built from a raw polyline by :func:`round_corners` (coarse corners become arcs of up to
    ``FILLET_RADIUS``), resampling and a ~2 m smoothing of the heading.

    Attributes:
        xy: (P, 2) points, metres.
        heading: (P,) tangent direction, radians CCW from +x (unwrapped, smoothed over ~2 m).
        curvature: (P,) signed curvature d heading / d s, 1/m.
        spacing: arc length between consecutive points, metres; point i is at s = i * spacing.

    Beyond either end the line is extended straight along the end heading with zero curvature,
    so Frenet coordinates exist everywhere near it.
    """

    xy: NDArrayF64
    heading: NDArrayF64
    curvature: NDArrayF64
    spacing: float

    @classmethod
    def from_points(cls, points: NDArrayF64, spacing: float = 0.5) -> ReferenceLine:
        """Build from a raw polyline (P, 2) of at least 2 distinct points."""
        pts = dedupe_points(points)
        if len(pts) < 2:
            raise ValueError("a reference line needs at least 2 distinct points")
        pts = round_corners(pts)
        s = arc_length(pts)
        n = max(int(np.ceil(s[-1] / spacing)) + 1, 2)
        q = np.linspace(0.0, s[-1], n)
        step = q[1] - q[0]
        xy = np.stack((np.interp(q, s, pts[:, 0]), np.interp(q, s, pts[:, 1])), axis=-1)
        d = np.gradient(xy, axis=0)
        heading = np.unwrap(np.arctan2(d[:, 1], d[:, 0]))
        window = max(1, round(2.0 / step) | 1)
        heading = _smooth(heading, window)
        curvature = _smooth(np.gradient(heading, step), window) if n > 2 else np.zeros(n)
        return cls(xy=xy, heading=heading, curvature=curvature, spacing=float(step))

    @functools.cached_property
    def origin_frenet(self) -> tuple[float, float]:
        """(s, d) of the point (0, 0) of the line's frame, metres: the ego at t = 0 in the
        planner, where every cycle needs it several times (computed once per line)."""
        s, d = self.project_brute(np.zeros((1, 2)))
        return float(s[0]), float(d[0])

    @functools.cached_property
    def origin_state(self) -> tuple[float, float, float, float]:
        """x, y (m), heading (rad) and curvature (1/m) of the line at the arc length of
        :attr:`origin_frenet` (:meth:`interpolate` there; read several times per cycle)."""
        x, y, h, k = self.interpolate(np.array([self.origin_frenet[0]]))
        return float(x[0]), float(y[0]), float(h[0]), float(k[0])

    @property
    def length(self) -> float:
        return float((len(self.xy) - 1) * self.spacing)

    def interpolate(self, s: NDArrayF64) -> tuple[NDArrayF64, NDArrayF64, NDArrayF64, NDArrayF64]:
        """Reference state at arc lengths ``s`` (any shape, metres).

        Returns:
            x, y (metres), heading (rad), curvature (1/m), each shaped like ``s``. Outside
            [0, length] the line continues straight from its end point.
        """
        s = np.asarray(s, dtype=np.float64)
        n = len(self.xy)
        u = s / self.spacing
        i0 = np.clip(np.floor(u).astype(np.int64), 0, n - 2)
        f = np.clip(u - i0, 0.0, 1.0)
        x0, y0 = self.xy[i0, 0], self.xy[i0, 1]
        x = x0 + f * (self.xy[i0 + 1, 0] - x0)
        y = y0 + f * (self.xy[i0 + 1, 1] - y0)
        h = self.heading[i0] + f * (self.heading[i0 + 1] - self.heading[i0])
        k = self.curvature[i0] + f * (self.curvature[i0 + 1] - self.curvature[i0])
        # straight extension beyond the ends
        before = s < 0.0
        after = s > self.length
        if np.any(before) or np.any(after):
            h = np.where(before, self.heading[0], np.where(after, self.heading[-1], h))
            k = np.where(before | after, 0.0, k)
            ext = np.where(before, s, np.where(after, s - self.length, 0.0))
            bx = np.where(before, self.xy[0, 0], self.xy[-1, 0])
            by = np.where(before, self.xy[0, 1], self.xy[-1, 1])
            x = np.where(before | after, bx + ext * np.cos(h), x)
            y = np.where(before | after, by + ext * np.sin(h), y)
        return x, y, h, k

    def project_brute(self, points: NDArrayF64) -> tuple[NDArrayF64, NDArrayF64]:
        """Exact Frenet coordinates of a few points (K, 2) by search over all segments.

        Returns:
            s (K,) arc length of the closest point (may be < 0 or > length on the straight
            extensions), d (K,) signed lateral offset (left of the heading positive), metres.
            Cost O(K * P): meant for a handful of points (the ego start state).
        """
        p = np.asarray(points, dtype=np.float64).reshape(-1, 2)
        a = self.xy[:-1]
        ab = self.xy[1:] - a
        seg_len2 = np.maximum(np.einsum("ij,ij->i", ab, ab), 1e-12)
        ap = p[:, None, :] - a[None, :, :]
        f = np.clip(np.einsum("kij,ij->ki", ap, ab) / seg_len2, 0.0, 1.0)
        foot = a[None] + f[..., None] * ab[None]
        dist2 = np.sum((p[:, None, :] - foot) ** 2, axis=-1)
        j = np.argmin(dist2, axis=1)
        s = (j + f[np.arange(len(p)), j]) * self.spacing
        # points beyond the ends project onto the straight extensions
        return self.refine(p, s, iterations=2)

    def refine(
        self, points: NDArrayF64, s_guess: NDArrayF64, iterations: int = 3
    ) -> tuple[NDArrayF64, NDArrayF64]:
        """Frenet coordinates of many points by Newton steps from a guess.

        Args:
            points: (..., 2) metres.
            s_guess: (...,) initial arc lengths (e.g. from the sample's own lattice).
            iterations: Newton iterations (each: s += (p - r(s)) . t(s) / (1 - kappa d)).

        Returns:
            s (...,), d (...,): arc length and signed lateral offset (left positive), metres.
        """
        p = np.asarray(points, dtype=np.float64)
        s = np.asarray(s_guess, dtype=np.float64).copy()
        for _ in range(iterations):
            x, y, h, k = self.interpolate(s)
            dx, dy = p[..., 0] - x, p[..., 1] - y
            c, sn = np.cos(h), np.sin(h)
            along = dx * c + dy * sn
            lat = -dx * sn + dy * c
            s = s + along / np.clip(1.0 - k * lat, 0.2, 5.0)
        x, y, h, _ = self.interpolate(s)
        d = -(p[..., 0] - x) * np.sin(h) + (p[..., 1] - y) * np.cos(h)
        return s, d
