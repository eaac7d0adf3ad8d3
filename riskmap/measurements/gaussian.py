"""Gaussian mass of convex polygons: a signed sum of wedge masses read from one table of
Owen's T function.
"""

from __future__ import annotations

import functools
from typing import cast

import numpy as np

from riskmap.types import NDArrayF32, NDArrayF64

WEDGE_H_MAX = 6.0  # whitened distance beyond which a wedge's mass is its angle / 2 pi (< 1e-9 off)
WEDGE_SEG_Z = 5.0  # an edge this far from the mean (whitened) is skipped: < 2e-6 of mass
WEDGE_NH, WEDGE_NW = 241, 257  # table nodes in h (0 ... WEDGE_H_MAX) and in w (0 ... 1)
_WEDGE_PHI_NODES = 4096  # nodes of the cumulative integral behind the table


@functools.cache
def wedge_table() -> NDArrayF32:
    """Owen's T function, tabulated: (WEDGE_NH, WEDGE_NW) float32.

    Entry (i, j) is T(h_i, u_j) = (1 / 2 pi) * integral from 0 to psi of
    exp(-h^2 / (2 cos^2 phi)) d phi with psi = arctan(u): the standard-normal mass of the wedge
    between the rays at angles 0 and psi from the normal of a line at distance h from the
    origin, *beyond* that line. The angle is mapped to w = u / (1 + u) (w = t / (h + t) for the
    point at signed distance t along the line from the foot of the normal), so no trigonometry
    is needed per edge. h_i = i * WEDGE_H_MAX / (WEDGE_NH - 1), w_j = j / (WEDGE_NW - 1); T is
    odd in w and below 5e-10 beyond ``WEDGE_H_MAX``. Built once (~50 ms) by a trapezoid rule on
    a grid dense towards psi = pi / 2, where the integrand of a small h changes fastest;
    bilinear reads are within ~1e-4 of the exact value.
    """
    h = np.linspace(0.0, WEDGE_H_MAX, WEDGE_NH)
    x = np.linspace(0.0, 1.0, _WEDGE_PHI_NODES + 1)
    phi = 0.5 * np.pi * (1.0 - (1.0 - x) ** 2)  # denser towards pi / 2
    cos = np.maximum(np.cos(phi), 1e-300)
    f = np.exp(-0.5 * (h[:, None] / cos[None]) ** 2)  # (NH, nodes)
    f[0] = 1.0  # h = 0: the whole wedge lies beyond the line
    steps = 0.5 * (f[:, 1:] + f[:, :-1]) * np.diff(phi)[None]
    cum = np.concatenate((np.zeros((WEDGE_NH, 1)), np.cumsum(steps, axis=1)), axis=1)
    w = np.linspace(0.0, 1.0, WEDGE_NW)
    psi = np.arctan2(w, 1.0 - w)
    rows = [np.interp(psi, phi, row) for row in cum]  # WEDGE_NH rows of WEDGE_NW
    return cast(NDArrayF32, (np.asarray(rows) / (2.0 * np.pi)).astype(np.float32))


def gaussian_mass_in_polygons(
    mean: NDArrayF64, cov: NDArrayF64, vertices: NDArrayF64
) -> NDArrayF64:
    """Probability mass of bivariate Gaussians inside convex polygons.

    The polygon is whitened with the Gaussian's Cholesky factor. In polar coordinates around
    the mean, the standard-normal mass of the triangle (origin, edge start, edge end) is the
    edge's angle / 2 pi minus the mass of the same wedge beyond the edge's line (Owen's T, read
    from :func:`wedge_table`); the signed angles of a convex polygon's edges add up to 2 pi when
    it contains the origin and to 0 otherwise, so the polygon's mass is 1 or 0 minus the signed
    sum of the wedges beyond its edges, and only edges that pass within ``WEDGE_SEG_Z`` of the
    origin are read. Within ~1e-4 of Monte-Carlo on random boxes and
    covariances (see tests); whitened coordinates are float32.

    Args:
        mean: (K, 2) means; cov: (K, 2, 2) covariances; vertices: (K, V, 2) convex polygons,
            counter-clockwise (repeated vertices allowed), same frame as ``mean``.

    Returns:
        (K,) probabilities in [0, 1].
    """
    mean = np.asarray(mean, dtype=np.float64)
    cov = np.asarray(cov, dtype=np.float64)
    vertices = np.asarray(vertices, dtype=np.float64)
    return polygon_mass(
        vertices[..., 0] - mean[:, None, 0],
        vertices[..., 1] - mean[:, None, 1],
        cov[:, 0, 0],
        cov[:, 1, 0],
        cov[:, 1, 1],
    )


def polygon_mass(
    rx: NDArrayF64, ry: NDArrayF64, cxx: NDArrayF64, cxy: NDArrayF64, cyy: NDArrayF64
) -> NDArrayF64:
    """Mass (K,) of centred Gaussians (covariance entries (K,), m^2) in convex polygons given
    by their vertices relative to the mean, rx, ry (K, V) counter-clockwise, m."""
    K, V = rx.shape
    l11 = np.sqrt(cxx)
    l21 = cxy / l11
    l22 = np.sqrt(np.maximum(cyy - l21**2, 1e-12))
    inv11 = (1.0 / l11).astype(np.float32)[:, None]
    inv22 = (1.0 / l22).astype(np.float32)[:, None]
    z1 = rx.astype(np.float32) * inv11
    z2 = (ry.astype(np.float32) - l21.astype(np.float32)[:, None] * z1) * inv22
    b1, b2 = np.roll(z1, -1, axis=1), np.roll(z2, -1, axis=1)
    cross = z1 * b2 - z2 * b1  # > 0: the origin lies left of the edge (inside its half plane)
    inside = np.all(cross >= 0.0, axis=1)
    e1, e2 = b1 - z1, b2 - z2
    length = np.sqrt(e1 * e1 + e2 * e2)
    real = length > 1e-6  # repeated vertices make empty edges, which add nothing
    length = np.maximum(length, np.float32(1e-6))
    h = np.abs(cross) / length
    t_a = (z1 * e1 + z2 * e2) / length  # the edge's start along its line, from the foot
    t_b = t_a + length
    # the wedge beyond an edge lies beyond the edge itself: at least the segment's distance
    # from the origin, so one farther than WEDGE_SEG_Z holds < exp(-WEDGE_SEG_Z^2 / 2) / 2
    seg2 = np.where(
        (t_a <= 0.0) & (t_b >= 0.0), h * h, np.minimum(z1 * z1 + z2 * z2, b1 * b1 + b2 * b2)
    )
    near = np.flatnonzero(real & (seg2 < np.float32(WEDGE_SEG_Z**2)) & (h < WEDGE_H_MAX))
    h, cross = h.ravel()[near], cross.ravel()[near]
    t_a, t_b = t_a.ravel()[near], t_b.ravel()[near]
    # an edge through the origin counts as seen from inside, as in ``inside`` (cross >= 0)
    sign = np.where(cross >= 0.0, np.float32(1.0), np.float32(-1.0))
    beyond = sign * _owen_t(h, np.stack((t_b, t_a)))
    total = inside - np.bincount(near // V, weights=beyond, minlength=K)
    return cast(NDArrayF64, np.clip(total, 0.0, 1.0))


@functools.cache
def _owen_t_cells() -> NDArrayF32:
    """Bilinear coefficients of every cell of :func:`wedge_table`: (NH * NW, 4) float32 rows
    [v00, v01 - v00, v10 - v00, v11 - v10 - v01 + v00] (v_ij: the corner i in h, j in w), so
    that one row gather reads a cell (the last row and column are padding)."""
    v = wedge_table()
    v00 = v
    v01 = np.concatenate((v[:, 1:], v[:, -1:]), axis=1)
    v10 = np.concatenate((v[1:], v[-1:]), axis=0)
    v11 = np.concatenate((v10[:, 1:], v10[:, -1:]), axis=1)
    cells = np.stack((v00, v01 - v00, v10 - v00, v11 - v10 - v01 + v00), axis=-1)
    return np.ascontiguousarray(cells.reshape(-1, 4), dtype=np.float32)


def _owen_t(h: NDArrayF32, t: NDArrayF32) -> NDArrayF32:
    """T(h, t_end / h) - T(h, t_start / h) (E,) for edge lines at distances h (E,) < WEDGE_H_MAX
    and positions t (2, E) [end, start] along them (whitened units), from :func:`wedge_table`."""
    cells = _owen_t_cells()
    nh, nw = WEDGE_NH, WEDGE_NW
    hi = h * np.float32((nh - 1) / WEDGE_H_MAX)
    i0 = np.minimum(hi.astype(np.intp), nh - 2)
    fh = hi - i0
    w = t / (h + np.abs(t) + np.float32(1e-12))
    aw = np.abs(w) * np.float32(nw - 1)
    j0 = np.minimum(aw.astype(np.intp), nw - 2)
    fw = aw - j0
    c = np.take(cells, i0 * nw + j0, axis=0)  # (2, E, 4)
    val = c[..., 0] + fw * c[..., 1] + fh * (c[..., 2] + fw * c[..., 3])
    val = np.copysign(val, w)
    return cast(NDArrayF32, val[0] - val[1])
