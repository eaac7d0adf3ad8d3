"""The ego's current motion state, fitted over its history rows.

A planning cycle starts from the ego's state at t = 0: position, speed, acceleration and yaw
rate. Clients report rows ``[t, x, y, yaw, vx, vy]`` from whatever estimator they have; the two
last rows alone are a poor start: a position-only estimator's velocity is the mean over the
last step (half a step late), and 0.1 m of position noise or 0.2 m/s of speed noise make
two-row differences of acceleration worth +-3 m/s^2. A plan that restarts each cycle from a
lagging speed brakes at about half the rate it asks for (only its first 0.1 s is executed).

:func:`fit_motion` fits, per axis of the ego frame, a constant-jerk motion to the rows of the
last ``window_s`` seconds by weighted least squares:

    x(t_k) = p + v t_k + a t_k^2 / 2 + j t_k^3 / 6     (positions, std ``position_std``)
    vx(t_k - lag) = v + a (t_k - lag) + j (t_k - lag)^2 / 2   (velocities, std ``velocity_std``)

with a prior of std ``jerk_std`` on ``j`` and the velocity rows read ``lag`` seconds late, the
lag of ``lags_s`` (0 to one step) that fits best: exact reports and a position-only estimator
(half a step late) both come out without their lag, because positions pin the timing. Rows are
weighted by recency, ``exp(t_k / memory_s)``. The speed is ``|v|`` at t = 0, the acceleration
the component of ``a`` along ``v`` (along the heading when standing), the yaw rate the slope at
t = 0 of a parabola through the last ``yaw_window_s`` of unwrapped yaw rows (lag matters more
than noise there). Exact rows of a constant acceleration are returned exactly; see
tests/riskmap/test_estimation.py. The planner's origin stays the last row (the request's
current pose): the fit only gives the motion.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from riskmap.geometry.se2 import wrap_angle
from riskmap.types import NDArrayBool, NDArrayF64


@dataclass(frozen=True)
class MotionFitConfig:
    """Noise model and window of :func:`fit_motion` (SI units)."""

    window_s: float = 0.8  # rows older than this are not used
    memory_s: float = 0.6  # recency weight exp(t / memory_s)
    position_std: float = 0.1  # m, assumed noise of reported positions
    velocity_std: float = 0.2  # m/s, assumed noise of reported velocities
    jerk_std: float = 10.0  # m/s^3, prior on the window's constant jerk
    # candidate velocity lags: none, a position-only estimator's half step, a whole step. Not
    # the quarter steps in between: exact reports of a motion whose jerk is not constant fit a
    # 0.025 s lag a little better than none (by 0.04-0.16 in chi-square), which put the start
    # speed a * 0.025 ahead of the truth every cycle; a closed-loop ego told its exact state
    # accelerating at 5 m/s^2 ran away from 13 to 26 m/s on a 16.7 m/s road (random seed 1)
    lags_s: tuple[float, ...] = (0.0, 0.05, 0.1)
    max_accel: float = 10.0  # m/s^2, |acceleration| is clipped to this
    max_yaw_rate: float = 2.0  # rad/s
    yaw_window_s: float = 0.4  # yaw rows used for the yaw rate


@dataclass(frozen=True)
class MotionState:
    """The fitted state at t = 0 (ego frame of the last row: x forward, y left).

    Attributes:
        position: (2,) m (near the origin; the fit's position at t = 0).
        velocity: (2,) m/s.   speed: m/s.   accel: m/s^2 along the motion.   yaw_rate: rad/s.
        lag: s, the lag of the reported velocities that fits best.
    """

    position: NDArrayF64
    velocity: NDArrayF64
    speed: float
    accel: float
    yaw_rate: float
    lag: float = 0.0


def fit_motion(
    t: NDArrayF64,
    states: NDArrayF64,
    mask: NDArrayBool,
    cfg: MotionFitConfig | None = None,
) -> MotionState:
    """Fit the ego's motion at t = 0 from its history (module docstring).

    Args:
        t: (K,) row times, s (t <= 0, the current row at 0).
        states: (K, 5) [x, y, yaw, vx, vy], ego frame (m, rad, m/s).
        mask: (K,) valid rows; the last valid row must be the current one.

    Returns:
        The :class:`MotionState` at t = 0. With a single valid row: that row's velocity, zero
        acceleration and yaw rate.
    """
    cfg = cfg or MotionFitConfig()
    use = mask & (t >= -cfg.window_s - 1e-9)
    tk, rows = t[use], states[use]
    n = len(tk)
    if n < 2:
        vel = rows[-1, 3:5] if n else np.zeros(2)
        pos = rows[-1, 0:2] if n else np.zeros(2)
        return MotionState(pos.copy(), vel.copy(), float(np.hypot(*vel)), 0.0, 0.0)
    w = np.exp(tk / cfg.memory_s)  # (n,) recency
    lags = np.asarray(cfg.lags_s, dtype=np.float64)  # (L,)
    ones = np.ones(n)
    # unknowns [p, v, a, j]; per candidate lag L: n position rows, n velocity rows measured at
    # t_k - lag, one prior row on j -> design (L, 2n + 1, 4)
    pos_rows = np.column_stack((ones, tk, tk**2 / 2, tk**3 / 6)) / cfg.position_std  # (n, 4)
    tv = tk[None, :] - lags[:, None]  # (L, n)
    vel_rows = np.stack((np.zeros_like(tv), np.ones_like(tv), tv, tv**2 / 2), axis=-1)
    vel_rows = vel_rows / cfg.velocity_std
    prior = np.array([[0.0, 0.0, 0.0, 1.0 / cfg.jerk_std]])
    design = np.concatenate(
        (
            np.broadcast_to(pos_rows, (len(lags), n, 4)),
            vel_rows,
            np.broadcast_to(prior, (len(lags), 1, 4)),
        ),
        axis=1,
    )
    sw = np.sqrt(np.concatenate((w, w, [1.0])))[None, :, None]
    target = np.concatenate(
        (rows[:, 0:2] / cfg.position_std, rows[:, 3:5] / cfg.velocity_std, np.zeros((1, 2)))
    )  # (2n + 1, 2): both axes share the design
    A, b = design * sw, target[None] * sw  # (L, 2n + 1, 4), (L, 2n + 1, 2)
    normal = A.transpose(0, 2, 1) @ A + 1e-9 * np.eye(4)
    coef = np.linalg.solve(normal, A.transpose(0, 2, 1) @ b)  # (L, 4, 2)
    rss = np.sum((A @ coef - b) ** 2, axis=(1, 2))  # (L,)
    best = int(np.argmin(rss + 1e-9 * np.arange(len(lags))))  # ties: the smaller lag
    pos, vel, acc = coef[best, 0], coef[best, 1], coef[best, 2]
    speed = float(np.hypot(*vel))
    heading = vel / speed if speed > 0.05 else np.array([1.0, 0.0])
    accel = float(np.clip(acc @ heading, -cfg.max_accel, cfg.max_accel))
    if speed <= 0.05 and accel < 0.0:
        accel = 0.0  # a standing car does not brake
    yaw_rate = _yaw_rate(t[mask], states[mask, 2], cfg)
    return MotionState(pos, vel, speed, accel, yaw_rate, float(lags[best]))


def _yaw_rate(t: NDArrayF64, yaw: NDArrayF64, cfg: MotionFitConfig) -> float:
    """Yaw rate at t = 0 (rad/s): the slope at 0 of a parabola through the unwrapped yaw of the
    rows of the last ``yaw_window_s`` (a line through two rows, 0 with one). Lag matters more
    here than noise: a yaw rate half a step late already makes the lateral plans weave in
    closed loop (a lateral acceleration the car no longer has starts every plan).

    Args:
        t: (K,) times of the valid rows, s; yaw: (K,) rad.
    """
    use = t >= -cfg.yaw_window_s - 1e-9
    tk, yk = t[use], np.unwrap(yaw[use])
    if len(tk) < 2:
        return 0.0
    degree = 2 if len(tk) >= 4 else 1
    design = np.vander(tk, degree + 1, increasing=True)  # [1, t, t^2]
    coef, *_ = np.linalg.lstsq(design, yk, rcond=None)
    return float(np.clip(coef[1], -cfg.max_yaw_rate, cfg.max_yaw_rate))


def last_two_rows(t: NDArrayF64, states: NDArrayF64, mask: NDArrayBool) -> MotionState:
    """The former start state (for comparison in tests and benchmarks): the last row's speed,
    the acceleration from the speed two rows (or one row) back, the yaw rate from the last two
    yaws. Same arguments as :func:`fit_motion`."""
    speed = float(np.hypot(*states[-1, 3:5]))
    accel, yaw_rate = 0.0, 0.0
    if mask[-2] and mask[-1]:
        v_prev = float(np.hypot(*states[-2, 3:5]))
        dt = float(t[-1] - t[-2])
        accel = float(np.clip((speed - v_prev) / dt, -10.0, 10.0))
        yaw_rate = float(np.clip(wrap_angle(states[-1, 2] - states[-2, 2]) / dt, -2, 2))
    if mask[-3] and mask[-1]:
        v_prev2 = float(np.hypot(*states[-3, 3:5]))
        accel = float(np.clip((speed - v_prev2) / float(t[-1] - t[-3]), -10.0, 10.0))
    return MotionState(states[-1, 0:2].copy(), states[-1, 3:5].copy(), speed, accel, yaw_rate)
