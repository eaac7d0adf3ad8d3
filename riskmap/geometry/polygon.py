"""Polygons: padded batches, signed distances, and oriented boxes.

Polygons are stored padded: vertices (O, V, 2) with a validity mask (O, V); the padding repeats
the last valid vertex, so every polygon is closed by the segment from its last valid vertex back
to vertex 0 and padded vertices form zero-length edges that change nothing.
"""

from __future__ import annotations

from typing import cast

import numpy as np

from riskmap.types import NDArrayBool, NDArrayF64


def pad_polygons(polygons: list[NDArrayF64]) -> tuple[NDArrayF64, NDArrayBool]:
    """Pad a list of polygons to one array.

    Padding repeats each polygon's last vertex (zero-length edges).

    Args:
        polygons: O polygons (V_i, 2), m, one frame (O may be 0).

    Returns:
        vertices (O, V, 2) m with V the most vertices of any polygon (3 when O is 0), and a
        mask (O, V) bool, True at each polygon's own vertices.
    """
    if not polygons:
        return np.zeros((0, 3, 2)), np.zeros((0, 3), dtype=bool)
    v = max(len(p) for p in polygons)
    out = np.empty((len(polygons), v, 2))
    mask = np.zeros((len(polygons), v), dtype=bool)
    for i, p in enumerate(polygons):
        out[i, : len(p)] = p
        out[i, len(p) :] = p[-1]
        mask[i, : len(p)] = True
    return out, mask


def enclosing_polygon(points: NDArrayF64, sides: int) -> NDArrayF64:
    """The ``sides``-gon of supporting lines around a point set.

    Side i lies on the supporting line of ``points`` with outward normal at angle
    2 pi i / sides, so the polygon contains the points' convex hull (a concave outline is filled
    in) and lies within ``w * (1 / cos(pi / sides) - 1)`` of it for a hull of width w (0.5 % at
    32 sides). Vertex i is where sides i and i + 1 meet.

    Args:
        points: (P, 2) the point set, m, any frame.
        sides: the polygon's number of sides.

    Returns:
        (sides, 2) vertices counter-clockwise, same frame and units as ``points``.
    """
    pts = np.asarray(points, dtype=np.float64)
    theta = 2.0 * np.pi * np.arange(sides) / sides
    u = np.stack((np.cos(theta), np.sin(theta)), axis=-1)  # (K, 2) outward normals
    h = np.max(pts @ u.T, axis=0)  # (K,) support values
    u1, h1 = np.roll(u, -1, axis=0), np.roll(h, -1)
    det = u[:, 0] * u1[:, 1] - u[:, 1] * u1[:, 0]  # sin(2 pi / K) > 0
    x = (h * u1[:, 1] - h1 * u[:, 1]) / det
    y = (u[:, 0] * h1 - u1[:, 0] * h) / det
    return np.stack((x, y), axis=-1)


def signed_distance(points: NDArrayF64, polygons: NDArrayF64) -> NDArrayF64:
    """Signed distance from points to padded polygons, negative inside.

    Args:
        points: (K, 2) metres.
        polygons: (K, V, 2) one (padded) polygon per point, same frame.

    Returns:
        (K,) distance to the polygon's boundary, negative where the point lies inside
        (even-odd rule, so any simple polygon works, convex or not).
    """
    ax, ay = polygons[..., 0], polygons[..., 1]  # (K, V)
    bx, by = np.roll(ax, -1, axis=1), np.roll(ay, -1, axis=1)
    abx, aby = bx - ax, by - ay
    px, py = points[:, 0:1], points[:, 1:2]  # (K, 1)
    apx, apy = px - ax, py - ay
    len2 = np.maximum(abx * abx + aby * aby, 1e-12)
    f = np.clip((apx * abx + apy * aby) / len2, 0.0, 1.0)
    dx, dy = apx - f * abx, apy - f * aby
    dist = np.sqrt(np.min(dx * dx + dy * dy, axis=1))
    # even-odd crossing test on a horizontal ray to +x
    straddle = (ay > py) != (by > py)
    with np.errstate(divide="ignore", invalid="ignore"):
        x_cross = ax + (py - ay) * abx / np.where(aby == 0, 1.0, aby)
    inside = np.sum(straddle & (x_cross > px), axis=1) % 2 == 1
    return cast(NDArrayF64, np.where(inside, -dist, dist))


def box_corners(
    xy: NDArrayF64, yaw: NDArrayF64, length: NDArrayF64, width: NDArrayF64
) -> NDArrayF64:
    """Corners of oriented boxes.

    Args:
        xy: (..., 2) box centres; yaw: (...,) rad; length, width: broadcastable to (...,), metres.

    Returns:
        (..., 4, 2) corners counter-clockwise, starting front-left... (front-right, front-left,
        rear-left, rear-right) in the same frame as ``xy``.
    """
    c, s = np.cos(yaw), np.sin(yaw)
    hl, hw = np.asarray(length) / 2.0, np.asarray(width) / 2.0
    local = np.array([[1.0, -1.0], [1.0, 1.0], [-1.0, 1.0], [-1.0, -1.0]])
    lx = local[:, 0] * hl[..., None]
    ly = local[:, 1] * hw[..., None]
    cx = xy[..., None, 0] + lx * c[..., None] - ly * s[..., None]
    cy = xy[..., None, 1] + lx * s[..., None] + ly * c[..., None]
    return np.stack((cx, cy), axis=-1)
