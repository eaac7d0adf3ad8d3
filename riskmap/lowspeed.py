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

Where that path turns more sharply than the car can on the part driven (a car standing behind
the heading of a tight turn), longer reaches (``REACH_MULTIPLES``) are tried, and for a
standing car paths that start at a steered curvature (``START_STEER``): the first variant
within the limit is kept, else the one that turns least. Only the samples that need them pay
for the extra variants.
"""

from __future__ import annotations

from typing import cast

import numpy as np

from riskmap.geometry.polyline import ReferenceLine
from riskmap.types import NDArrayF64, NDArrayInt

LOW_SPEED = 3.0  # m/s: below this the lattice samples paths in the plane
MIN_REACH_M = 10.0  # m along the line: the shortest merge of a path into its line
MERGE_RATIO = 4.0  # a path's reach is at least this times the lateral distance it crosses
TANGENT_SCALES = (0.6, 0.8, 1.0, 1.3)  # Hermite tangent lengths / chord length tried per path
PATH_POINTS = 48  # points per path (curve parameter u in [0, 1])
# a path ends this many times the distance its profile travels along the line (at least
# MIN_REACH_M) ahead, the first of them whose part driven turns within the curvature limit: a
# car in its lane takes the short merge, one standing across a curving line (mid-turn, behind
# the line's heading) needs room to turn into it (closed loop, ``grid`` seed 29 with lag: every
# moving path at the single multiple 1 turned at 0.35-0.8 1/m, and the car stood for 13 s)
REACH_MULTIPLES = (1.0, 2.0, 3.0)
# a standing car steers its wheels before it moves: its paths may start at this fraction of the
# curvature limit, either way, where one that starts straight would turn too sharply
START_STEER = 0.8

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
_DU = np.diff(_U)


def _least_turning(
    end_xy: NDArrayF64,
    end_heading: NDArrayF64,
    end_curvature: NDArrayF64,
    start_curvature: float | NDArrayF64,
    travel: NDArrayF64 | None,
) -> tuple[NDArrayF64, NDArrayF64, NDArrayF64]:
    """Quintic Hermite paths from the origin (heading 0) to K end poses, each with the tangent
    scale of ``TANGENT_SCALES`` whose peak |curvature| over the part travelled is least.

    Args:
        end_xy: (K, 2) end points, m; end_heading: (K,) rad; end_curvature: (K,) 1/m;
        start_curvature: 1/m at the origin, one for all paths or (K,);
        travel: (K,) m of each path that will be driven (the whole path when None).

    Returns:
        the chosen paths' control values (K, 6) per axis (:func:`_evaluate` gives their
        points), and their peak |curvature| (K,) 1/m over the part travelled.
    """
    n_sc, K = len(TANGENT_SCALES), len(end_xy)
    # every scale at once: (n_sc * K,) paths, scale-major
    cx, cy = _controls(
        np.tile(end_xy, (n_sc, 1)),
        np.tile(end_heading, n_sc),
        np.tile(end_curvature, n_sc),
        np.tile(np.broadcast_to(start_curvature, (K,)), n_sc),
        np.repeat(np.asarray(TANGENT_SCALES, dtype=np.float64), K),
    )
    curvature, arc = _shape(cx, cy)
    peaks = _driven_peak(curvature, arc, None if travel is None else np.tile(travel, n_sc))
    # ties within 1e-9 1/m keep the earlier scale: on a straight path every scale's peak
    # is rounding noise, and the noise picked the scale (whose arc-length sampling moves
    # the points by ~1 mm), so a plan moved with the map frame moved by 1 mm
    choice = _first_least(peaks.reshape(n_sc, K))
    rows = choice * K + np.arange(K)
    return cx[rows], cy[rows], peaks[rows]


def _first_least(peaks: NDArrayF64, tol: float = 1e-9) -> NDArrayInt:
    """Per column of ``peaks`` (V, K), the variant kept when the V are tried in order and a
    later one replaces the kept one only if its peak is lower by more than ``tol``: (K,)."""
    choice = np.zeros(peaks.shape[1], dtype=np.int64)
    best = peaks[0].copy()
    for v in range(1, len(peaks)):
        better = peaks[v] < best - tol
        choice = np.where(better, v, choice)
        best = np.minimum(best, peaks[v])
    return choice


def _driven_peak(curvature: NDArrayF64, arc: NDArrayF64, travel: NDArrayF64 | None) -> NDArrayF64:
    """Peak |curvature| (K,) of paths (K, U) over the points up to the first one at or past
    ``travel`` (K,) m of arc (the whole path when None)."""
    driven = np.ones(arc.shape, dtype=bool)
    if travel is not None:
        driven[:, 1:] = arc[:, :-1] < travel[:, None]
    return cast(NDArrayF64, np.where(driven, np.abs(curvature), 0.0).max(axis=1))


def _controls(
    end_xy: NDArrayF64,
    end_heading: NDArrayF64,
    end_curvature: NDArrayF64,
    start_curvature: NDArrayF64,
    scale: NDArrayF64,
) -> tuple[NDArrayF64, NDArrayF64]:
    """Control values [P0, P0', P0'', P1'', P1', P1] per axis, (K, 6) x and y, of K paths from
    the origin (heading 0, ``start_curvature`` (K,) 1/m) to ``end_xy`` (K, 2) m with
    ``end_heading`` (K,) rad and ``end_curvature`` (K,) 1/m, path k with tangents of
    ``scale[k]`` times its chord."""
    chord = np.maximum(np.linalg.norm(end_xy, axis=1), 1e-3)  # (K,)
    eta = scale * chord
    cos_e, sin_e = np.cos(end_heading), np.sin(end_heading)
    k_end = eta**2 * end_curvature
    zero = np.zeros_like(chord)
    cx = np.stack((zero, eta, zero, -k_end * sin_e, eta * cos_e, end_xy[:, 0]), axis=1)
    cy = np.stack((zero, zero, eta**2 * start_curvature, k_end * cos_e, eta * sin_e,
                   end_xy[:, 1]), axis=1)  # fmt: skip
    return cx, cy


def _shape(cx: NDArrayF64, cy: NDArrayF64) -> tuple[NDArrayF64, NDArrayF64]:
    """Curvature (K, U) 1/m and arc length from the start (K, U) m of the paths with control
    values ``cx``, ``cy`` (K, 6), at the curve parameters ``_U``."""
    return _curvature_arc(cx @ _B1.T, cy @ _B1.T, cx @ _B2.T, cy @ _B2.T)


def _curvature_arc(
    d1x: NDArrayF64, d1y: NDArrayF64, d2x: NDArrayF64, d2y: NDArrayF64
) -> tuple[NDArrayF64, NDArrayF64]:
    """:func:`_shape` from the paths' first and second derivatives in u, (K, U) each."""
    # sqrt and products, not hypot and **: 10-30x cheaper in numpy, and paths are never
    # long enough for hypot's overflow guard to matter
    speed = np.maximum(np.sqrt(d1x * d1x + d1y * d1y), 1e-9)  # |dP/du|
    curvature = (d1x * d2y - d1y * d2x) / (speed * speed * speed)
    seg = 0.5 * (speed[:, 1:] + speed[:, :-1]) * _DU  # (K, U - 1)
    arc = np.concatenate((np.zeros((len(d1x), 1)), np.cumsum(seg, axis=1)), axis=1)
    return curvature, arc


def _evaluate(
    cx: NDArrayF64, cy: NDArrayF64
) -> tuple[NDArrayF64, NDArrayF64, NDArrayF64, NDArrayF64]:
    """xy (K, U, 2) m, heading (K, U) rad (unwrapped), curvature (K, U) 1/m and arc length
    (K, U) m of the paths with control values ``cx``, ``cy`` (K, 6)."""
    d1x, d1y = cx @ _B1.T, cy @ _B1.T
    curvature, arc = _curvature_arc(d1x, d1y, cx @ _B2.T, cy @ _B2.T)
    xy = np.stack((cx @ _B0.T, cy @ _B0.T), axis=-1)
    raw = np.arctan2(d1y, d1x)
    turn = np.diff(raw, axis=1)
    turn -= 2.0 * np.pi * np.round(turn / (2.0 * np.pi))
    heading = np.concatenate((raw[:, :1], raw[:, :1] + np.cumsum(turn, axis=1)), axis=1)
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
    max_curvature: float = np.inf,
    free_start: bool = False,
) -> tuple[NDArrayF64, NDArrayF64, NDArrayF64, NDArrayF64, NDArrayF64]:
    """Positions of every (offset i, longitudinal profile j) sample on one reference line.

    Each sample's path is the first of the variants (reach multiple of ``REACH_MULTIPLES``,
    then start curvature: ``start_curvature``, then, with ``free_start``, ``+-START_STEER``
    times ``max_curvature``) whose peak |curvature| over the part driven is within
    ``max_curvature``; where none is, the one that turns least sharply.

    Args:
        ref: the reference line (ego frame).
        offsets: (n_d,) lateral end offsets, m.
        ell: (n_long, T) arc length travelled by each longitudinal profile, m (0 at t = 0).
        start_curvature: the ego's current path curvature, 1/m.
        max_curvature: the curvature a path may reach, 1/m (inf: the first variant).
        free_start: the car stands, so its wheels may be steered before it moves: paths may
            start at a curvature other than ``start_curvature``.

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
    starts = [start_curvature]
    if free_start and np.isfinite(max_curvature):
        starts += [START_STEER * max_curvature, -START_STEER * max_curvature]
    # the variants in order, each tried only on the samples that no earlier one kept within
    # the limit (most take the first); those none keeps take the one that turns least
    cx, cy = np.zeros((K, 6)), np.zeros((K, 6))
    s_end = np.zeros(K)
    best_peak = np.full(K, np.inf)
    todo = np.arange(K)
    for mult in REACH_MULTIPLES:
        if len(todo) == 0:
            break
        # the end poses at this reach, for the samples still open (the starts share them)
        reach = np.full(K, np.nan)
        reach[todo] = np.maximum(mult * travel[todo], shortest[todo])
        end, th, end_k = np.zeros((K, 2)), np.zeros(K), np.zeros(K)
        o = off[todo]
        x_r, y_r, th[todo], kr = ref.interpolate(s0 + reach[todo])
        end[todo] = np.stack((x_r - o * np.sin(th[todo]), y_r + o * np.cos(th[todo])), axis=-1)
        end_k[todo] = kr / np.clip(1.0 - kr * o, 0.2, 5.0)
        for k_start in starts:
            if len(todo) == 0:
                break
            vx, vy, peak = _least_turning(end[todo], th[todo], end_k[todo], k_start, travel[todo])
            better = peak < best_peak[todo] - 1e-9
            keep = todo[better]
            cx[keep], cy[keep], s_end[keep] = vx[better], vy[better], s0 + reach[keep]
            best_peak[todo] = np.minimum(best_peak[todo], peak)
            todo = todo[peak > max_curvature]
    pxy, ph, pk, arc = _evaluate(cx, cy)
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
