"""The lattice's closed forms on the time grid ``T_GRID`` (t = 0 ... 3 s, 31 points): the
jerk-optimal quintic and quartic polynomials, their evaluation, the lateral profiles of a line
(in time, and in arc length for the profiles that end at standstill).
"""

from __future__ import annotations

from typing import cast

import numpy as np

from riskmap.contract import DT, TRAJECTORY_STEPS
from riskmap.types import NDArrayBool, NDArrayF64, NDArrayInt

HORIZON_S = 3.0
STEPS = TRAJECTORY_STEPS
T_GRID: NDArrayF64 = np.round(np.arange(STEPS + 1) * DT, 10)  # (31,)


# --------------------------------------------------------------------------------------------
# Closed forms
# --------------------------------------------------------------------------------------------
def quintic_coefficients(
    x0: float | NDArrayF64,
    v0: float | NDArrayF64,
    a0: float | NDArrayF64,
    x_end: NDArrayF64,
    T: float | NDArrayF64,
) -> NDArrayF64:
    """Quintic x(t) = sum c_i t^i from (x0, v0, a0) at 0 to (x_end, 0, 0) at T.

    Args:
        x0, v0, a0: the start (scalars, or arrays broadcasting with ``x_end`` and T);
        x_end: (n,) end positions; T: end time (s), a scalar or an array broadcasting with
            ``x_end`` (e.g. (k, 1) for k end times).

    Returns:
        (..., 6) coefficients c0..c5, ``...`` the broadcast shape of the start, x_end and T
        ((n,) for scalars).
    """
    x_end = np.asarray(x_end, dtype=np.float64)
    T = np.asarray(T, dtype=np.float64)
    c0, c1, c2 = x0, v0, a0 / 2.0
    # residuals of the end conditions after the known terms
    r0 = x_end - (c0 + c1 * T + c2 * T**2)
    r1 = -(c1 + 2 * c2 * T)
    r2 = -(2 * c2)
    T2, T3, T4, T5 = T**2, T**3, T**4, T**5
    c3 = (10 * r0 - 4 * r1 * T + 0.5 * r2 * T2) / T3
    c4 = (-15 * r0 + 7 * r1 * T - r2 * T2) / T4
    c5 = (6 * r0 - 3 * r1 * T + 0.5 * r2 * T2) / T5
    c3, c4, c5 = np.broadcast_arrays(c3, c4, c5)
    known = [np.full(c3.shape, c) for c in (c0, c1, c2)]
    return np.stack((*known, c3, c4, c5), axis=-1)


def quartic_coefficients(
    x0: float | NDArrayF64,
    v0: float | NDArrayF64,
    a0: float | NDArrayF64,
    v_end: NDArrayF64,
    T: NDArrayF64,
) -> NDArrayF64:
    """Quartic x(t) = sum c_i t^i from (x0, v0, a0) at 0 to speed v_end, acceleration 0 at T.

    Args:
        x0, v0, a0: the start (scalars, or arrays broadcasting with ``v_end``, e.g. (R, 1)
            for R starts); v_end: (n,) end speeds; T: (n,) end times (s).

    Returns:
        (..., n, 5) coefficients c0..c4 ((n, 5) for scalar starts).
    """
    v_end = np.asarray(v_end, dtype=np.float64)
    T = np.broadcast_to(np.asarray(T, dtype=np.float64), v_end.shape)
    c0, c1, c2 = x0, v0, a0 / 2.0
    r1 = v_end - (c1 + 2 * c2 * T)  # = 3 c3 T^2 + 4 c4 T^3
    r2 = -(2 * c2)  # = 6 c3 T + 12 c4 T^2
    c3 = (3 * r1 - r2 * T) / (3 * T**2)
    c4 = (r2 * T - 2 * r1) / (4 * T**3)
    c3, c4 = np.broadcast_arrays(c3, c4)
    known = [np.full(c3.shape, c) for c in (c0, c1, c2)]
    return np.stack((*known, c3, c4), axis=-1)


def poly_eval(coef: NDArrayF64, t: NDArrayF64) -> tuple[NDArrayF64, NDArrayF64, NDArrayF64]:
    """Value, first and second derivative of polynomials.

    Args:
        coef: (n, k) coefficients of t^0 .. t^(k-1) per polynomial.
        t: (m,) times, s.

    Returns:
        value, first and second derivative, each (n, m).
    """
    k = coef.shape[1]
    powers = np.arange(k)
    tp = t[None, :] ** powers[:, None]  # (k, m)
    x = coef @ tp
    d1c = coef[:, 1:] * powers[1:]
    xd = d1c @ tp[: k - 1]
    d2c = coef[:, 2:] * (powers[2:] * (powers[2:] - 1))
    xdd = d2c @ tp[: k - 2]
    return x, xd, xdd


LateralBasis = tuple[NDArrayF64, NDArrayInt, NDArrayF64, NDArrayBool]


def lateral_basis(t_end: NDArrayF64) -> LateralBasis:
    """What :func:`lateral_profiles` needs of the end times, the same for every line.

    Args:
        t_end: (n_long,) end times of the lateral motions, s.

    Returns:
        the distinct end times (n_ends,), which of them each profile has (n_long,), the powers
        0..5 of min(t, end) (n_ends, 31, 6) and where t is past the end (n_ends, 1, 31).
    """
    ends, which = np.unique(t_end, return_inverse=True)
    t = np.minimum(T_GRID[None, :], ends[:, None])  # (n_ends, 31)
    tp = t[..., None] ** np.arange(6)  # (n_ends, 31, 6)
    held = (ends[:, None] < T_GRID[None, :])[:, None, :]  # (n_ends, 1, 31)
    return cast(LateralBasis, (ends, which, tp, held))


def lateral_profiles(
    d0: float,
    d0_dot: float,
    d0_ddot: float,
    offsets: NDArrayF64,
    t_end: NDArrayF64,
    basis: LateralBasis | None = None,
) -> tuple[NDArrayF64, NDArrayF64, NDArrayF64]:
    """Lateral quintics for every (offset i, longitudinal profile j), m, m/s, m/s^2.

    Profile j's lateral motion ends with its longitudinal one (T for speed profiles, the stop
    time for stopping profiles) and then holds, so a stopped car does not slide sideways.

    Args:
        offsets: (n_d,) end offsets; t_end: (n_long,) end times (s); basis:
            :func:`lateral_basis` of ``t_end`` where the caller has it (several lines).

    Returns:
        d, d_dot, d_ddot, each (n_d, n_long, 31) on ``T_GRID``.
    """
    ends, which, tp, held = lateral_basis(t_end) if basis is None else basis
    # one quintic family per distinct end time: coefficients (n_ends, n_d, 6)
    coef = quintic_coefficients(d0, d0_dot, d0_ddot, offsets[None, :], ends[:, None])
    k = np.arange(6)
    x = np.einsum("etk,edk->edt", tp, coef)
    xd = np.where(held, 0.0, np.einsum("etk,edk->edt", tp[..., :5], coef[..., 1:] * k[1:]))
    xdd = np.einsum("etk,edk->edt", tp[..., :4], coef[..., 2:] * (k[2:] * (k[2:] - 1)))
    xdd = np.where(held, 0.0, xdd)
    d, d_dot, d_ddot = (v[which].transpose(1, 0, 2) for v in (x, xd, xdd))
    return d, d_dot, d_ddot


def lateral_lines(start: NDArrayF64, offsets: NDArrayF64, basis: LateralBasis) -> NDArrayF64:
    """:func:`lateral_profiles` of R lines at once (the same operations, bit for bit).

    Args:
        start: (R, 3) lateral starts [d0, d0_dot, d0_ddot] (m, m/s, m/s^2).
        offsets: (R, n_d) end offsets, m.
        basis: :func:`lateral_basis` of the end times.

    Returns:
        (3, R, n_d, n_long, 31) [d, d_dot, d_ddot] on ``T_GRID``.
    """
    ends, which, tp, held = basis
    d0, dd0, ddd0 = (start[:, i, None, None] for i in range(3))  # (R, 1, 1)
    coef = quintic_coefficients(d0, dd0, ddd0, offsets[:, None, :], ends[None, :, None])
    k = np.arange(6)  # coef: (R, n_ends, n_d, 6)
    x = np.einsum("etk,redk->redt", tp, coef)
    xd = np.where(held, 0.0, np.einsum("etk,redk->redt", tp[..., :5], coef[..., 1:] * k[1:]))
    xdd = np.einsum("etk,redk->redt", tp[..., :4], coef[..., 2:] * (k[2:] * (k[2:] - 1)))
    xdd = np.where(held, 0.0, xdd)
    R, n_d, n_long = offsets.shape[0], offsets.shape[1], len(which)
    out = np.empty((3, R, n_d, n_long, T_GRID.size))  # C-contiguous, as the kernel reads it
    for i, v in enumerate((x, xd, xdd)):
        out[i] = v[:, which].transpose(0, 2, 1, 3)
    return out


STOP_MIN_TRAVEL_M = 0.5  # m: a stop's lateral quintic in arc length spans at least this


def stops_in_arc_length(
    lat_prof: NDArrayF64,
    start: NDArrayF64,
    offsets: NDArrayF64,
    lon_prof: NDArrayF64,
    v_end: NDArrayF64,
) -> None:
    """Replace, in place, the lateral profiles of the longitudinal profiles that end at
    standstill (``v_end == 0``) by quintics in arc length (Werling et al.'s low-speed form):
    ``d(u)``, ``u = s - s0`` from (d0, d0/ds, d2d0/ds2) to (offset, 0, 0) at the profile's
    travel ``L`` (at least ``STOP_MIN_TRAVEL_M``), then in time
    ``d' = d_u s'``, ``d'' = d_uu s'^2 + d_u s''``. In time, the lateral and the longitudinal
    motion both end at the stop and the heading there is the ratio of their last
    decelerations: stop samples across half a lane ended 0.3-0.5 rad off their line, and a
    closed-loop ego braking into a queue mid-lane-change stood 0.23 rad across the lane line
    until traffic from behind hit it (``grid`` seed 9 under lag). In arc length the path's
    slope is 0 where it stops: the stop ends along its line (at the offset's heading).

    Args:
        lat_prof: (3, R, n_d, n_long, 31) [d, d_dot, d_ddot], modified.
        start: (R, 6) [s0, s0_dot, s0_ddot, d0, d0_dot, d0_ddot] per line.
        offsets: (R, n_d) end offsets, m.
        lon_prof: (3, R, n_long, 31) [s, s_dot, s_ddot].
        v_end: (n_long,) end speeds (0: ends at standstill).
    """
    stops = np.flatnonzero(v_end == 0.0)
    if not len(stops):
        return
    s, s_d, s_dd = (lon_prof[i][:, stops] for i in range(3))  # (R, J, 31)
    sd0 = np.maximum(start[:, 1], 0.5)[:, None, None]  # (R, 1, 1) m/s
    p0 = np.clip(start[:, 4, None, None] / sd0, -1.0, 1.0)  # dd/ds, (R, 1, 1)
    q0 = np.clip((start[:, 5, None, None] - p0 * start[:, 2, None, None]) / sd0**2, -1.0, 1.0)
    u_all = s - start[:, 0, None, None]  # (R, J, 31) m travelled
    L = np.maximum(u_all[..., -1:], STOP_MIN_TRAVEL_M)  # (R, J, 1)
    u = np.clip(u_all, 0.0, L)
    coef = quintic_coefficients(
        start[:, 3, None, None], p0, q0, offsets[:, None, :], L
    )  # (R, J, n_d, 6)
    k = np.arange(6)
    up = u[..., None] ** k  # (R, J, 31, 6)
    d = np.einsum("rjtk,rjdk->rdjt", up, coef)
    d_u = np.einsum("rjtk,rjdk->rdjt", up[..., :5], coef[..., 1:] * k[1:])
    d_uu = np.einsum("rjtk,rjdk->rdjt", up[..., :4], coef[..., 2:] * (k[2:] * (k[2:] - 1)))
    sd, sdd = s_d[:, None], s_dd[:, None]  # (R, 1, J, 31)
    lat_prof[0][:, :, stops] = d
    lat_prof[1][:, :, stops] = d_u * sd
    lat_prof[2][:, :, stops] = d_uu * sd**2 + d_u * sdd
