"""Low-speed lattice samples: paths in the plane from the ego's pose into each reference line.

Below :data:`LOW_SPEED` the Frenet decoupling of the lattice breaks down (Werling et al. 2010
switch their lateral motion to a function of arc length at low speed for the same reason): a
lateral quintic in *time* moves a standing car sideways, and a car that stands across its
reference line (mid-turn, after a stop inside a junction: up to 90 degrees off) has no sample
whose motion starts along its heading. Here every sample is a path in the plane, a quintic
Hermite curve from the ego's pose (the ego-frame origin, heading 0, its current curvature) to a
pose on the reference line (lateral offset ``d_end``, the line's heading and curvature there),
travelled with the sample's longitudinal profile (the same end speeds, end times and stops as
the Frenet lattice, in arc length along the path). So motion starts along the current heading,
a sample that does not move keeps the current yaw, curvature is continuous, and past the path's
end the sample follows the line at its offset.

The path to a line at along-line distance ``D`` ahead of the ego's projection has Hermite
tangents of length ``eta * chord``, ``eta`` the one of ``TANGENT_SCALES`` with the least peak
curvature; ``D`` is the distance the profile travels in the horizon, at least ``MIN_REACH_M``
(a standing car's samples still point into the lane, gently enough to be steerable) and at
least ``MERGE_RATIO`` times the lateral distance the path moves across the line, times the
cosine of the ego's heading off the line (a quintic merge over ``D`` peaks at a heading of
``atan(1.875 dd / D)`` off the line: 25 degrees at the ratio 4; a car standing across its line
turns into it over the shortest reach). Without that bound a car standing two lanes from its
route line merged over 10 m at ~50 degrees, into a queue it then stood across (closed loop,
``random`` seed 8).
"""

from __future__ import annotations

from typing import cast

import numpy as np

from riskmap.geometry.polyline import ReferenceLine
from riskmap.types import NDArrayF64

LOW_SPEED = 3.0  # m/s: below this the lattice samples paths in the plane
MIN_REACH_M = 10.0  # m along the line: the shortest merge of a path into its line
MERGE_RATIO = 4.0  # a path's reach is at least this times the lateral distance it crosses
TANGENT_SCALES = (0.6, 0.8, 1.0, 1.3)  # Hermite tangent lengths / chord length tried per path
PATH_POINTS = 48  # points per path (curve parameter u in [0, 1])
# a path ends this many times the distance its profile travels along the line (at least
# MIN_REACH_M) ahead, whichever turns least sharply on the part driven: a car standing across a
# curving line needs room to turn into it, one in the lane a short merge
REACH_MULTIPLES = (1.0,)

# quintic Hermite basis, coefficients of u^0 .. u^5 for [P0, P0', P0'', P1'', P1', P1]
_BASIS = np.array(
    [
        [1, 0, 0, -10, 15, -6],
        [0, 1, 0, -6, 8, -3],
        [0, 0, 0.5, -1.5, 1.5, -0.5],
        [0, 0, 0, 0.5, -1, 0.5],
        [0, 0, 0, -4, 7, -3],
        [0, 0, 0, 10, -15, 6],
    ],
    dtype=np.float64,
)


def _basis_at(u: NDArrayF64) -> tuple[NDArrayF64, NDArrayF64, NDArrayF64]:
    """Values, first and second derivatives of the six basis functions at u (U,): (U, 6) each."""
    k = np.arange(6)
    up = u[:, None] ** k  # (U, 6)
    val = up @ _BASIS.T
    d1c = _BASIS[:, 1:] * k[1:]  # (6, 5)
    d1 = up[:, :5] @ d1c.T
    d2c = _BASIS[:, 2:] * (k[2:] * (k[2:] - 1))  # (6, 4)
    d2 = up[:, :4] @ d2c.T
    return val, d1, d2


_U = np.linspace(0.0, 1.0, PATH_POINTS)
_B0, _B1, _B2 = _basis_at(_U)


def hermite_paths(
    end_xy: NDArrayF64,
    end_heading: NDArrayF64,
    end_curvature: NDArrayF64,
    start_curvature: float,
    travel: NDArrayF64 | None = None,
) -> tuple[NDArrayF64, NDArrayF64, NDArrayF64, NDArrayF64]:
    """Quintic Hermite paths from the origin (heading 0) to K end poses, each with the tangent
    scale of ``TANGENT_SCALES`` whose peak |curvature| over the part travelled is least.

    Args:
        end_xy: (K, 2) end points, m; end_heading: (K,) rad; end_curvature: (K,) 1/m;
        start_curvature: 1/m at the origin; travel: (K,) m of each path that will be driven
            (the whole path when None).

    Returns:
        xy (K, U, 2) points, heading (K, U) rad, curvature (K, U) 1/m, arc length (K, U) m from
        the start, at the ``PATH_POINTS`` curve parameters (U).
    """
    best = None
    for scale in TANGENT_SCALES:
        path = _hermite(end_xy, end_heading, end_curvature, start_curvature, scale)
        peak = _driven_peak(path[2], path[3], travel)
        if best is None:
            best, best_peak = list(path), peak
            continue
        # ties within 1e-9 1/m keep the earlier scale: on a straight path every scale's peak
        # is rounding noise, and the noise picked the scale (whose arc-length sampling moves
        # the points by ~1 mm), so a plan moved with the map frame moved by 1 mm
        better = peak < best_peak - 1e-9
        for k in range(4):
            best[k] = np.where(better.reshape(-1, *([1] * (path[k].ndim - 1))), path[k], best[k])
        best_peak = np.minimum(best_peak, peak)
    assert best is not None
    return best[0], best[1], best[2], best[3]


def _driven_peak(curvature: NDArrayF64, arc: NDArrayF64, travel: NDArrayF64 | None) -> NDArrayF64:
    """Peak |curvature| (K,) of paths (K, U) over the points up to the first one at or past
    ``travel`` (K,) m of arc (the whole path when None)."""
    driven = np.ones(arc.shape, dtype=bool)
    if travel is not None:
        driven[:, 1:] = arc[:, :-1] < travel[:, None]
    return cast(NDArrayF64, np.where(driven, np.abs(curvature), 0.0).max(axis=1))


def _hermite(
    end_xy: NDArrayF64,
    end_heading: NDArrayF64,
    end_curvature: NDArrayF64,
    start_curvature: float,
    scale: float,
) -> tuple[NDArrayF64, NDArrayF64, NDArrayF64, NDArrayF64]:
    """:func:`hermite_paths` with tangents of ``scale`` times the chord."""
    chord = np.maximum(np.linalg.norm(end_xy, axis=1), 1e-3)  # (K,)
    eta = scale * chord
    tb = np.stack((np.cos(end_heading), np.sin(end_heading)), axis=-1)  # (K, 2)
    nb = np.stack((-tb[:, 1], tb[:, 0]), axis=-1)
    # control vectors [P0, P0', P0'', P1'', P1', P1]: (K, 6, 2)
    ctrl = np.zeros((len(chord), 6, 2))
    ctrl[:, 1, 0] = eta
    ctrl[:, 2, 1] = eta**2 * start_curvature
    ctrl[:, 3] = (eta**2 * end_curvature)[:, None] * nb
    ctrl[:, 4] = eta[:, None] * tb
    ctrl[:, 5] = end_xy
    xy = np.einsum("uj,kjc->kuc", _B0, ctrl)
    d1 = np.einsum("uj,kjc->kuc", _B1, ctrl)
    d2 = np.einsum("uj,kjc->kuc", _B2, ctrl)
    speed = np.maximum(np.hypot(d1[..., 0], d1[..., 1]), 1e-9)  # |dP/du|
    heading = np.unwrap(np.arctan2(d1[..., 1], d1[..., 0]), axis=1)
    curvature = (d1[..., 0] * d2[..., 1] - d1[..., 1] * d2[..., 0]) / speed**3
    du = np.diff(_U)
    seg = 0.5 * (speed[:, 1:] + speed[:, :-1]) * du  # (K, U - 1)
    arc = np.concatenate((np.zeros((len(chord), 1)), np.cumsum(seg, axis=1)), axis=1)
    return xy, heading, curvature, arc


def _along(arc: NDArrayF64, values: NDArrayF64, ell: NDArrayF64) -> NDArrayF64:
    """Interpolate per-path ``values`` (K, U, ...) at arc lengths ``ell`` (K, T) -> (K, T, ...),
    holding the end value beyond the path's end."""
    K, U = arc.shape
    q = np.clip(ell, 0.0, arc[:, -1:])
    i = np.clip(np.sum(arc[:, None, :] <= q[:, :, None], axis=2) - 1, 0, U - 2)  # (K, T)
    a0 = np.take_along_axis(arc, i, axis=1)
    a1 = np.take_along_axis(arc, i + 1, axis=1)
    f = np.where(a1 > a0, (q - a0) / np.where(a1 > a0, a1 - a0, 1.0), 0.0)
    extra = values.ndim - 2
    idx = i.reshape(K, -1, *([1] * extra))
    v0 = np.take_along_axis(values, idx, axis=1)
    v1 = np.take_along_axis(values, idx + 1, axis=1)
    return v0 + f.reshape(*f.shape, *([1] * extra)) * (v1 - v0)


def lowspeed_states(
    ref: ReferenceLine,
    offsets: NDArrayF64,
    ell: NDArrayF64,
    start_curvature: float,
) -> tuple[NDArrayF64, NDArrayF64, NDArrayF64, NDArrayF64, NDArrayF64]:
    """Positions of every (offset i, longitudinal profile j) sample on one reference line.

    Args:
        ref: the reference line (ego frame).
        offsets: (n_d,) lateral end offsets, m.
        ell: (n_long, T) arc length travelled by each longitudinal profile, m (0 at t = 0).
        start_curvature: the ego's current path curvature, 1/m.

    Returns:
        xy (n_d * n_long, T, 2), yaw (.., T) rad, curvature (.., T) 1/m, s and d (.., T) m
        (Frenet coordinates of the points on ``ref``), in the lattice's sample order
        (offset-major).
    """
    n_d, (n_long, T) = len(offsets), ell.shape
    K = n_d * n_long
    s0, d0 = ref.origin_frenet
    travel = np.broadcast_to(ell[:, -1], (n_d, n_long)).reshape(K)
    off = np.repeat(offsets, n_long)  # (K,)
    # a lane change (the car along its line) merges gently; a car standing across its line
    # turns into it over the shortest reach: the bound fades with the heading's cosine
    _, _, th0, _ = ref.interpolate(np.array([s0]))
    along = max(float(np.cos(th0[0])), 0.0)
    shortest = np.maximum(MIN_REACH_M, MERGE_RATIO * along * np.abs(off - d0))  # (K,) m
    best: list[NDArrayF64] | None = None
    for mult in REACH_MULTIPLES:
        reach = np.maximum(mult * travel, shortest)  # (K,)
        x_r, y_r, th, kr = ref.interpolate(s0 + reach)
        end = np.stack((x_r - off * np.sin(th), y_r + off * np.cos(th)), axis=-1)
        end_k = kr / np.clip(1.0 - kr * off, 0.2, 5.0)
        path = [*hermite_paths(end, th, end_k, start_curvature, travel), s0 + reach]
        peak = _driven_peak(path[2], path[3], travel)
        if best is None:
            best, best_peak = path, peak
            continue
        better = peak < best_peak - 1e-9
        best = [
            np.where(better.reshape(-1, *([1] * (b.ndim - 1))), p, b)
            for p, b in zip(path, best, strict=True)
        ]
        best_peak = np.where(better, peak, best_peak)
    assert best is not None
    pxy, ph, pk, arc, s_end = best
    ell_k = np.broadcast_to(ell, (n_d, n_long, T)).reshape(K, T)
    xy = _along(arc, pxy, ell_k)  # (K, T, 2)
    yaw = _along(arc, ph, ell_k)
    curv = _along(arc, pk, ell_k)
    # past the path's end: along the line at the sample's offset
    beyond = ell_k - arc[:, -1:]  # (K, T) > 0 past the end
    past = beyond > 0.0
    if np.any(past):
        s_past = s_end[:, None] + np.maximum(beyond, 0.0)
        off = off[:, None]
        xr, yr, hr, krr = ref.interpolate(s_past)
        xy = np.where(
            past[..., None],
            np.stack((xr - off * np.sin(hr), yr + off * np.cos(hr)), axis=-1),
            xy,
        )
        yaw = np.where(past, hr + 2 * np.pi * np.round((yaw - hr) / (2 * np.pi)), yaw)
        curv = np.where(past, krr / np.clip(1.0 - krr * off, 0.2, 5.0), curv)
    s_guess = s0 + ell_k
    s, d = ref.refine(xy, s_guess, iterations=2)
    return xy, yaw, curv, s, d
