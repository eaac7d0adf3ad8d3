"""Open-loop planning metrics: the one implementation used by every evaluation.

Conventions (shared with the rest of ``riskmap``):

* Trajectories are arrays ``(..., T, k)`` sampled every ``dt`` seconds (0.1 s by default) at
  ``t = dt, 2 dt, ..., T dt`` (3.0 s for the default ``T = 30``); any ``T`` is accepted.
* Positions are in metres in one common frame (any frame, as long as every input of one call
  uses the same one, e.g. the ego frame at ``t = 0``); yaw is in radians CCW from ``+x``.
* Boxes are ``[centre x, centre y, yaw, length, width]`` (m, m, rad, m, m); length is along the
  heading, width perpendicular to it.

All functions are vectorised over leading batch dimensions; none loops per sample, time step or
point (only over the handful of evaluation horizons).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import asdict, dataclass
from typing import cast

import numpy as np
import numpy.typing as npt

from riskmap.geometry.polygon import box_corners, signed_distance
from riskmap.types import NDArrayBool, NDArrayF64

__all__ = [
    "PlanningMetrics",
    "ade",
    "boxes_overlap",
    "collision_rate_at",
    "collision_rates",
    "distance_to_polylines",
    "fde",
    "fde_lat_lon",
    "jerk_from_positions",
    "mean_abs_jerk",
    "off_route",
    "summarize",
]

# Tolerance (s) when comparing step times ``k * dt`` with a horizon such as 1.0 s.
_T_EPS = 1e-6


def _f64(x: npt.ArrayLike) -> NDArrayF64:
    return np.asarray(x, dtype=np.float64)


def _check_xy(name: str, xy: NDArrayF64) -> None:
    if xy.ndim < 2 or xy.shape[-1] != 2:
        raise ValueError(f"{name} must have shape (..., T, 2), got {xy.shape}")


# --------------------------------------------------------------------------- displacement


def ade(
    pred_xy: npt.ArrayLike, true_xy: npt.ArrayLike, mask: npt.ArrayLike | None = None
) -> NDArrayF64:
    """Average displacement error.

    Args:
        pred_xy, true_xy: (..., T, 2) positions, m, same frame (broadcastable).
        mask: optional (..., T) bool, True where the step is valid; invalid steps are ignored.

    Returns:
        (...,) m: the mean Euclidean distance over the (valid) steps; NaN where every step is
        masked.
    """
    p, q = _f64(pred_xy), _f64(true_xy)
    _check_xy("pred_xy", p)
    _check_xy("true_xy", q)
    d = np.linalg.norm(p - q, axis=-1)  # (..., T)
    if mask is None:
        return cast(NDArrayF64, d.mean(axis=-1))
    m = np.broadcast_to(np.asarray(mask, dtype=bool), d.shape)
    n = m.sum(axis=-1)
    s = np.where(m, d, 0.0).sum(axis=-1)
    return np.where(n > 0, s / np.maximum(n, 1), np.nan)


def fde(pred_xy: npt.ArrayLike, true_xy: npt.ArrayLike) -> NDArrayF64:
    """Final displacement error.

    Args:
        pred_xy, true_xy: (..., T, 2) positions, m, same frame.

    Returns:
        (...,) m: the Euclidean distance at the last step ``T - 1``.
    """
    p, q = _f64(pred_xy), _f64(true_xy)
    _check_xy("pred_xy", p)
    _check_xy("true_xy", q)
    return cast(NDArrayF64, np.linalg.norm(p[..., -1, :] - q[..., -1, :], axis=-1))


def fde_lat_lon(
    pred_xy: npt.ArrayLike, true_xy: npt.ArrayLike, true_final_yaw: npt.ArrayLike
) -> tuple[NDArrayF64, NDArrayF64]:
    """Final-step error split along / across the logged final heading.

    Args:
        pred_xy, true_xy: (..., T, 2) positions, m, same frame.
        true_final_yaw: (...,) rad CCW from +x of that frame (the logged heading at the last
            step).

    Returns:
        ``(lateral, longitudinal)``, each (...,) m and non-negative: the absolute components of
        ``pred[-1] - true[-1]`` perpendicular to and along that heading.
    """
    p, q = _f64(pred_xy), _f64(true_xy)
    _check_xy("pred_xy", p)
    _check_xy("true_xy", q)
    e = p[..., -1, :] - q[..., -1, :]
    yaw = _f64(true_final_yaw)
    c, s = np.cos(yaw), np.sin(yaw)
    lon = e[..., 0] * c + e[..., 1] * s
    lat = -e[..., 0] * s + e[..., 1] * c
    return np.abs(lat), np.abs(lon)


# --------------------------------------------------------------------------- boxes


def boxes_overlap(a: npt.ArrayLike, b: npt.ArrayLike) -> NDArrayBool:
    """Separating-axis overlap test for oriented rectangles.

    ``a``, ``b``: (..., 5) boxes ``[x, y, yaw, length, width]`` (m, m, rad, m, m), same frame,
    broadcastable against each other. Returns the broadcast (...,) bool: True where the
    interiors intersect. Touching (shared edge or corner, zero-area contact) is *not* overlap.

    For each of the 4 candidate axes (the two box axes of ``a`` and of ``b``) the boxes are
    separated when the projected centre distance is >= the sum of the projected half extents.
    """
    A, B = np.broadcast_arrays(_f64(a), _f64(b))
    if A.shape[-1] != 5:
        raise ValueError(f"boxes must have shape (..., 5), got {A.shape}")

    def frame(box: NDArrayF64) -> tuple[NDArrayF64, NDArrayF64]:
        c, s = np.cos(box[..., 2]), np.sin(box[..., 2])
        return np.stack([c, s], axis=-1), np.stack([-s, c], axis=-1)  # (..., 2) each

    ua, va = frame(A)
    ub, vb = frame(B)
    axes = np.stack([ua, va, ub, vb], axis=-2)  # (..., 4, 2)

    def radius(box: NDArrayF64, u: NDArrayF64, v: NDArrayF64) -> NDArrayF64:
        pu: NDArrayF64 = np.abs(np.einsum("...kj,...j->...k", axes, u))
        pv: NDArrayF64 = np.abs(np.einsum("...kj,...j->...k", axes, v))
        return 0.5 * box[..., 3, None] * pu + 0.5 * box[..., 4, None] * pv  # (..., 4)

    dist = np.abs(np.einsum("...kj,...j->...k", axes, B[..., :2] - A[..., :2]))
    return cast(NDArrayBool, np.all(dist < radius(A, ua, va) + radius(B, ub, vb), axis=-1))


def box_gap(a: npt.ArrayLike, b: npt.ArrayLike) -> NDArrayF64:
    """Gap between oriented rectangles: the least distance between their boundaries where
    they are apart, 0 where they overlap or touch.

    Args:
        a, b: (..., 5) boxes ``[x, y, yaw, length, width]`` (m, m, rad, m, m), same frame,
            broadcastable against each other.

    Returns:
        (...,) gap, m.
    """
    A, B = np.broadcast_arrays(_f64(a), _f64(b))
    if A.shape[-1] != 5:
        raise ValueError(f"boxes must have shape (..., 5), got {A.shape}")
    shape = A.shape[:-1]
    A, B = A.reshape(-1, 5), B.reshape(-1, 5)
    ca = box_corners(A[:, :2], A[:, 2], A[:, 3], A[:, 4])  # (N, 4, 2)
    cb = box_corners(B[:, :2], B[:, 2], B[:, 3], B[:, 4])
    # apart, two convex polygons are nearest at a corner of one against the other's boundary
    to_b = signed_distance(ca.reshape(-1, 2), np.repeat(cb, 4, axis=0)).reshape(-1, 4)
    to_a = signed_distance(cb.reshape(-1, 2), np.repeat(ca, 4, axis=0)).reshape(-1, 4)
    gap = np.minimum(to_b.min(axis=1), to_a.min(axis=1))
    gap = np.where(boxes_overlap(A, B), 0.0, np.maximum(gap, 0.0))
    return cast(NDArrayF64, gap.reshape(shape))


def _horizon_steps(horizon_s: float, T: int, dt: float) -> int:
    """Number of steps ``k`` (1-based times ``k dt``) with ``k dt <= horizon_s``, clipped to T."""
    return int(min(T, np.floor(horizon_s / dt + _T_EPS / dt)))


def collision_rates(
    ego_xy: npt.ArrayLike,
    ego_yaw: npt.ArrayLike,
    ego_size: npt.ArrayLike,
    agent_xy: npt.ArrayLike,
    agent_yaw: npt.ArrayLike,
    agent_size: npt.ArrayLike,
    agent_mask: npt.ArrayLike,
    horizons_s: Sequence[float] = (1.0, 2.0, 3.0),
    dt: float = 0.1,
) -> dict[float, NDArrayBool]:
    """Cumulative ego-vs-agents collision flags per horizon.

    Inputs (one common frame, metres / radians):
      ``ego_xy`` (B, T, 2), ``ego_yaw`` (B, T), ``ego_size`` (B, 2) ``[length, width]``: the
      planned ego boxes at ``t = dt .. T dt``;
      ``agent_xy`` (B, N, T, 2), ``agent_yaw`` (B, N, T), ``agent_size`` (B, N, 2): the true
      future boxes of N (padded) agents at the same times; ``agent_mask`` (B, N, T) bool,
      True where the agent box is valid (invalid steps never collide).
    Returns ``{h: (B,) bool}`` for each ``h`` in ``horizons_s`` (seconds): True where the ego
    box strictly overlaps (see :func:`boxes_overlap`) any valid agent box at any step with
    ``t <= h``. A horizon beyond ``T dt`` uses all T steps. The collision *rate* is
    ``flags.mean()`` (see :func:`collision_rate_at`).
    """
    exy, eyaw, esz = _f64(ego_xy), _f64(ego_yaw), _f64(ego_size)
    axy, ayaw, asz = _f64(agent_xy), _f64(agent_yaw), _f64(agent_size)
    amask = np.asarray(agent_mask, dtype=bool)
    Bn, T = eyaw.shape
    N = ayaw.shape[1]
    if exy.shape != (Bn, T, 2) or esz.shape != (Bn, 2):
        raise ValueError("ego_xy must be (B, T, 2), ego_yaw (B, T) and ego_size (B, 2)")
    if axy.shape != (Bn, N, T, 2) or asz.shape != (Bn, N, 2) or amask.shape != (Bn, N, T):
        raise ValueError("agent_xy (B,N,T,2), agent_yaw/mask (B,N,T), agent_size (B,N,2)")
    ego_box = np.concatenate(
        [exy, eyaw[..., None], np.broadcast_to(esz[:, None, :], (Bn, T, 2))], axis=-1
    )  # (B, T, 5)
    agent_box = np.concatenate(
        [axy, ayaw[..., None], np.broadcast_to(asz[:, :, None, :], (Bn, N, T, 2))], axis=-1
    )  # (B, N, T, 5)
    hit = (boxes_overlap(ego_box[:, None], agent_box) & amask).any(axis=1)  # (B, T)
    ever = np.logical_or.accumulate(hit, axis=-1)  # (B, T): collided at or before step k
    out: dict[float, NDArrayBool] = {}
    for h in horizons_s:
        k = _horizon_steps(float(h), T, dt)
        out[float(h)] = ever[:, k - 1].copy() if k > 0 else np.zeros(Bn, dtype=bool)
    return out


def collision_rate_at(
    ego_xy: npt.ArrayLike,
    ego_yaw: npt.ArrayLike,
    ego_size: npt.ArrayLike,
    agent_xy: npt.ArrayLike,
    agent_yaw: npt.ArrayLike,
    agent_size: npt.ArrayLike,
    agent_mask: npt.ArrayLike,
    horizon_s: float = 3.0,
    dt: float = 0.1,
) -> float:
    """Fraction of the batch colliding by ``horizon_s`` seconds.

    Args:
        ego_xy, ego_yaw, ego_size, agent_xy, agent_yaw, agent_size, agent_mask: as in
            :func:`collision_rates`.
        horizon_s: s; dt: the step, s.

    Returns:
        the fraction in [0, 1]; equals ``collision_rates(...)[horizon_s].mean()``.
    """
    flags = collision_rates(
        ego_xy, ego_yaw, ego_size, agent_xy, agent_yaw, agent_size, agent_mask, (horizon_s,), dt
    )
    return float(flags[float(horizon_s)].mean())


# --------------------------------------------------------------------------- route


def distance_to_polylines(
    points: npt.ArrayLike, polylines: npt.ArrayLike, mask: npt.ArrayLike
) -> NDArrayF64:
    """Distance from each point to the nearest segment of any valid polyline.

    Segments join consecutive *valid* points of a polyline in order (masked points, also
    interior ones, are skipped); a polyline with fewer than 2 valid points contributes nothing.
    Memory is O(B K R P).

    Args:
        points: (B, K, 2) m.
        polylines: (B, R, P, 2) m, same frame, padded.
        mask: (B, R, P) bool, True for valid points.

    Returns:
        (B, K) m; +inf where a sample has no valid segment.
    """
    pts, poly = _f64(points), _f64(polylines)
    m = np.asarray(mask, dtype=bool)
    if pts.ndim != 3 or poly.ndim != 4 or m.shape != poly.shape[:-1]:
        raise ValueError("points (B, K, 2), polylines (B, R, P, 2), mask (B, R, P) expected")
    # Compact valid points to the front of each polyline, keeping their order.
    order = np.argsort(~m, axis=-1, kind="stable")
    m = np.take_along_axis(m, order, axis=-1)
    poly = np.take_along_axis(poly, order[..., None], axis=-2)
    poly = np.where(m[..., None], poly, 0.0)
    a, d = poly[:, :, :-1], poly[:, :, 1:] - poly[:, :, :-1]  # (B, R, P-1, 2)
    seg_ok = m[:, :, :-1] & m[:, :, 1:]  # (B, R, P-1)
    rel = pts[:, :, None, None, :] - a[:, None]  # (B, K, R, P-1, 2)
    dd = np.sum(d * d, axis=-1)[:, None]  # (B, 1, R, P-1)
    t = np.clip(np.sum(rel * d[:, None], axis=-1) / np.where(dd > 0, dd, 1.0), 0.0, 1.0)
    diff = rel - t[..., None] * d[:, None]
    d2 = np.where(seg_ok[:, None], np.sum(diff * diff, axis=-1), np.inf)
    return cast(NDArrayF64, np.sqrt(d2.min(axis=(-2, -1), initial=np.inf)))


def off_route(
    traj_xy: npt.ArrayLike,
    route_polylines: npt.ArrayLike,
    route_mask: npt.ArrayLike,
    threshold_m: float = 2.0,
) -> NDArrayBool:
    """Off-route flag per sample.

    Args:
        traj_xy: (B, T, 2) m.
        route_polylines: (B, R, P, 2) route centerlines, m, same frame, padded.
        route_mask: (B, R, P) bool, valid points.
        threshold_m: the largest distance from every centerline that is still on the route, m.

    Returns:
        (B,) bool: True where any trajectory point is farther than ``threshold_m`` from every
        route centerline (see :func:`distance_to_polylines`); a sample with no valid route is
        off-route.
    """
    dist = distance_to_polylines(traj_xy, route_polylines, route_mask)  # (B, T)
    return cast(NDArrayBool, np.any(dist > threshold_m, axis=-1))


# --------------------------------------------------------------------------- comfort


def mean_abs_jerk(accel: npt.ArrayLike, dt: float = 0.1) -> NDArrayF64:
    """Mean absolute longitudinal jerk.

    Args:
        accel: (..., T) longitudinal acceleration, m/s^2, at steps ``dt`` apart (T >= 2).
        dt: the step, s.

    Returns:
        (...,) m/s^3: the mean over time of ``|a[k+1] - a[k]| / dt``.
    """
    a = _f64(accel)
    if a.ndim < 1 or a.shape[-1] < 2:
        raise ValueError(f"accel must have shape (..., T) with T >= 2, got {a.shape}")
    return cast(NDArrayF64, np.abs(np.diff(a, axis=-1) / dt).mean(axis=-1))


def jerk_from_positions(xy: npt.ArrayLike, dt: float = 0.1) -> NDArrayF64:
    """Jerk magnitude from positions (for trajectories without an acceleration channel).

    Args:
        xy: (..., T, 2) positions, m, at steps ``dt`` apart, any fixed frame.
        dt: the step, s.

    Returns:
        (..., T - 3) m/s^3: the norm of the third forward finite difference of positions
        divided by ``dt**3``.
    """
    p = _f64(xy)
    _check_xy("xy", p)
    return cast(NDArrayF64, np.linalg.norm(np.diff(p, n=3, axis=-2), axis=-1) / dt**3)


# --------------------------------------------------------------------------- summary


@dataclass(frozen=True)
class PlanningMetrics:
    """Batch means of the open-loop metrics (metres, fractions in [0, 1], m/s^3)."""

    ade: float
    fde: float
    fde_lat: float
    fde_lon: float
    collision_1s: float
    collision_2s: float
    collision_3s: float
    off_route: float
    jerk: float

    def as_dict(self) -> dict[str, float]:
        return asdict(self)


def summarize(
    *,
    pred_xy: npt.ArrayLike,
    pred_yaw: npt.ArrayLike,
    true_xy: npt.ArrayLike,
    true_yaw: npt.ArrayLike,
    ego_size: npt.ArrayLike,
    agent_xy: npt.ArrayLike,
    agent_yaw: npt.ArrayLike,
    agent_size: npt.ArrayLike,
    agent_mask: npt.ArrayLike,
    route_polylines: npt.ArrayLike,
    route_mask: npt.ArrayLike,
    pred_accel: npt.ArrayLike | None = None,
    dt: float = 0.1,
    off_route_threshold_m: float = 2.0,
) -> PlanningMetrics:
    """All open-loop metrics of a batch of B plans, averaged over the batch.

    ``pred_xy`` (B, T, 2) / ``pred_yaw`` (B, T): planned ego poses; ``true_xy`` (B, T, 2) /
    ``true_yaw`` (B, T): logged ego poses; ``ego_size`` (B, 2) [length, width]; agents and
    routes as in :func:`collision_rates` and :func:`off_route`. One common frame, metres and
    radians. ``pred_accel`` (B, T) m/s^2, when given, yields the longitudinal
    :func:`mean_abs_jerk`; otherwise ``jerk`` is the mean of :func:`jerk_from_positions`.
    The planned boxes (``pred_yaw``) are used for collisions; ``true_yaw[:, -1]`` is the
    heading of the lateral/longitudinal split.
    """
    p, q = _f64(pred_xy), _f64(true_xy)
    lat, lon = fde_lat_lon(p, q, _f64(true_yaw)[:, -1])
    coll = collision_rates(
        p, pred_yaw, ego_size, agent_xy, agent_yaw, agent_size, agent_mask, (1.0, 2.0, 3.0), dt
    )
    if pred_accel is not None:
        jerk = float(mean_abs_jerk(pred_accel, dt).mean())
    else:
        jerk = float(jerk_from_positions(p, dt).mean())
    return PlanningMetrics(
        ade=float(ade(p, q).mean()),
        fde=float(fde(p, q).mean()),
        fde_lat=float(lat.mean()),
        fde_lon=float(lon.mean()),
        collision_1s=float(coll[1.0].mean()),
        collision_2s=float(coll[2.0].mean()),
        collision_3s=float(coll[3.0].mean()),
        off_route=float(off_route(p, route_polylines, route_mask, off_route_threshold_m).mean()),
        jerk=jerk,
    )
