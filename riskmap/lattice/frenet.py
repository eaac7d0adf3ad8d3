"""Frenet <-> Cartesian for the lattice: the ego's start state on a reference line and the
Cartesian states (position, yaw, speed, acceleration, curvature) of Frenet samples, and whether
a sample ends its stop along its line (:func:`stop_heading_ok`).
"""

from __future__ import annotations

import math

import numpy as np

from riskmap.geometry.polyline import ReferenceLine
from riskmap.geometry.se2 import wrap_angle
from riskmap.types import NDArrayBool, NDArrayF64


def frenet_start(
    ref: ReferenceLine, speed: float, accel: float, yaw_rate: float
) -> tuple[float, float, float, float, float, float]:
    """The ego's state at the ego-frame origin (yaw 0) in the Frenet frame of ``ref``.

    Returns:
        s0, s0_dot, s0_ddot, d0, d0_dot, d0_ddot (m, m/s, m/s^2).
    """
    s0, d0 = ref.origin_frenet
    _, _, th, kr = ref.origin_state
    one = max(1.0 - kr * d0, 0.2)
    dth = -th  # ego yaw is 0 in its own frame
    s_dot = speed * math.cos(dth) / one
    d_dot = speed * math.sin(dth)
    # acceleration vector of the ego in the ego frame: (a, v * omega); project onto T_r, N_r
    ax, ay = accel, speed * yaw_rate
    a_t = ax * math.cos(th) + ay * math.sin(th)
    a_n = -ax * math.sin(th) + ay * math.cos(th)
    s_ddot = (a_t + 2 * kr * s_dot * d_dot) / one
    d_ddot = a_n - kr * s_dot**2 * one
    return s0, s_dot, s_ddot, d0, d_dot, d_ddot


def frenet_to_cartesian(
    ref: ReferenceLine,
    s: NDArrayF64,
    s_d: NDArrayF64,
    s_dd: NDArrayF64,
    d: NDArrayF64,
    d_d: NDArrayF64,
    d_dd: NDArrayF64,
    yaw0: float = 0.0,
) -> tuple[NDArrayF64, NDArrayF64, NDArrayF64, NDArrayF64, NDArrayF64]:
    """Cartesian states from Frenet states on ``ref`` (all inputs (n, m), SI units).

    Uses P = r(s) + d n(s) with the reference curvature held constant locally:
    dP/dt = s'(1 - k d) t + d' n and
    d2P/dt2 = (s''(1 - k d) - 2 k s' d') t + (d'' + k s'^2 (1 - k d)) n.
    Where the point stands still (v < 1 mm/s) the yaw of its last moving point is held (the
    ego's current yaw ``yaw0`` when it has not moved yet): standing still does not turn a car.

    Returns:
        xy (n, m, 2), yaw (n, m), v (n, m), a (n, m) tangential, curvature (n, m).
    """
    x_r, y_r, th, kr = ref.interpolate(s)
    return cartesian_states(x_r, y_r, th, kr, s_d, s_dd, d, d_d, d_dd, yaw0)


def cartesian_states(
    x_r: NDArrayF64,
    y_r: NDArrayF64,
    th: NDArrayF64,
    kr: NDArrayF64,
    s_d: NDArrayF64,
    s_dd: NDArrayF64,
    d: NDArrayF64,
    d_d: NDArrayF64,
    d_dd: NDArrayF64,
    yaw0: float,
) -> tuple[NDArrayF64, NDArrayF64, NDArrayF64, NDArrayF64, NDArrayF64]:
    """:func:`frenet_to_cartesian` given the reference state at the points' arc lengths.

    Every array broadcasts to one shape (..., m), time last.

    Args:
        x_r, y_r: the reference points, m; th: their heading, rad; kr: their curvature, 1/m.
        s_d, s_dd: arc-length speed (m/s) and acceleration (m/s^2) along the line.
        d, d_d, d_dd: lateral offset (m) and its first two time derivatives.
        yaw0: the yaw held where a point stands still before it has moved (the ego's
            current yaw), rad.

    Returns:
        xy (..., m, 2) m, yaw (..., m) rad, v (..., m) m/s, a (..., m) m/s^2 and curvature
        (..., m) 1/m, in the reference line's frame.
    """
    shape = np.broadcast_shapes(th.shape, d.shape, s_d.shape, d_d.shape)
    c, sn = np.cos(th), np.sin(th)
    xy = np.stack(np.broadcast_arrays(x_r - d * sn, y_r + d * c), axis=-1)
    one = 1.0 - kr * d
    vt, vn = s_d * one, d_d
    at = s_dd * one - 2 * kr * s_d * d_d
    an = d_dd + kr * s_d**2 * one
    v = np.broadcast_to(np.hypot(vt, vn), shape)
    moving = v > 1e-3
    yaw = np.where(moving, th + np.arctan2(vn, vt), yaw0)
    cols = np.arange(yaw.shape[-1])
    last = np.maximum.accumulate(np.where(moving, cols, 0), axis=-1)  # last moving step
    yaw = np.take_along_axis(yaw, last, axis=-1)
    safe_v = np.where(moving, v, 1.0)
    a = np.where(moving, (vt * at + vn * an) / safe_v, at)
    curv = np.where(moving, (vt * an - vn * at) / safe_v**3, 0.0)
    return xy, yaw, v, a, curv


def heading_offset(ref: ReferenceLine) -> float:
    """|angle| between the ego's heading (+x of the ego frame) and ``ref`` at the ego's
    projection onto it, rad."""
    return float(abs(wrap_angle(ref.origin_state[2])))


def stop_heading_ok(
    yaw_end: NDArrayF64,
    line_heading_end: NDArrayF64,
    v_end: NDArrayF64,
    now_dev: NDArrayF64,
    max_dev: float,
) -> NDArrayBool:
    """(S,) samples that do not end at standstill crooked on their line.

    A sample ending slower than 0.1 m/s must end within ``max(max_dev, now_dev + 0.05)`` rad
    of its line's heading there. Lateral motion planned in time (the Frenet quintics) ends at
    the stop with a heading set by the ratio of the lateral to the longitudinal deceleration,
    not by the line: a stop sample across half a lane ended 0.3-0.5 rad off the line, and a
    closed-loop ego braking into a queue mid-lane-change stood 0.23 rad across the lane line,
    its rear in the next lane, until traffic from behind hit it (``grid`` seed 9 under lag).
    An ego already off the line (standing across it) may stop as it is, never worse.

    Args:
        yaw_end: (S,) rad, each sample's last heading (ego frame).
        line_heading_end: (S,) rad, its line's heading at its last station (ego frame).
        v_end: (S,) m/s, its last speed.
        now_dev: (S,) rad, |ego heading - line heading| at the ego's projection, per sample's line.
        max_dev: rad.

    Returns:
        (S,) bool.
    """
    dev = np.abs(wrap_angle(yaw_end - line_heading_end))
    return (v_end >= 0.1) | (dev <= np.maximum(max_dev, now_dev + 0.05))
