"""The start state fitted over the ego's history (riskmap.estimation)."""

from __future__ import annotations

import numpy as np
import pytest

from riskmap.context import HISTORY_T
from riskmap.estimation import fit_motion, last_two_rows

DT = 0.1


def _rows(
    v0: float, a: float, *, lag: bool = False, yaw_rate: float = 0.0
) -> tuple[np.ndarray, np.ndarray]:
    """History (16, 5) [x, y, yaw, vx, vy] of a straight motion at constant acceleration ``a``
    that has speed ``v0`` at t = 0; with ``lag`` the velocities are position differences over
    the previous step (a position-only estimator). Returns (states, mask)."""
    t = HISTORY_T
    x = v0 * t + 0.5 * a * t**2
    v = v0 + a * t
    if lag:
        x_prev = v0 * (t - DT) + 0.5 * a * (t - DT) ** 2
        v = (x - x_prev) / DT
    st = np.zeros((16, 5))
    st[:, 0], st[:, 3] = x, v
    st[:, 2] = yaw_rate * t
    return st, np.ones(16, dtype=bool)


@pytest.mark.parametrize(("v0", "a"), [(10.0, 0.0), (12.0, -4.0), (3.0, 2.0), (8.0, -6.0)])
def test_exact_rows_of_a_constant_acceleration_are_fitted_exactly(v0: float, a: float) -> None:
    st, mask = _rows(v0, a)
    m = fit_motion(HISTORY_T, st, mask)
    assert m.speed == pytest.approx(v0, abs=1e-6)
    assert m.accel == pytest.approx(a, abs=1e-5)
    assert m.lag == 0.0


@pytest.mark.parametrize(("v0", "a"), [(12.0, -4.0), (8.0, -6.0), (3.0, 2.5)])
def test_a_half_step_lag_is_recognised_and_removed(v0: float, a: float) -> None:
    st, mask = _rows(v0, a, lag=True)
    m = fit_motion(HISTORY_T, st, mask)
    assert m.lag == pytest.approx(0.05)
    assert m.speed == pytest.approx(v0, abs=1e-6)
    assert m.accel == pytest.approx(a, abs=1e-5)
    # the former start state reads the mean speed of the last step: half a step late
    old = last_two_rows(HISTORY_T, st, mask)
    assert old.speed == pytest.approx(v0 - 0.05 * a, abs=1e-9)


def test_noise_is_averaged_out_better_than_two_rows() -> None:
    """0.1 m position noise and 0.2 m/s speed noise (with the lag): the fit's errors are
    smaller than the two-row differences', without their lag."""
    rng = np.random.default_rng(3)
    err_fit, err_two = [], []
    for _ in range(300):
        v0, a = rng.uniform(2.0, 15.0), rng.uniform(-4.0, 2.0)
        st, mask = _rows(v0, a, lag=True)
        st[:, 0:2] += rng.normal(0.0, 0.1, (16, 2))
        st[:, 3] += rng.normal(0.0, 0.2, 16)
        st[:, 0:2] -= st[-1, 0:2]  # the last (noisy) row is the origin
        m = fit_motion(HISTORY_T, st, mask)
        two = last_two_rows(HISTORY_T, st, mask)
        err_fit.append((m.speed - v0, m.accel - a))
        err_two.append((two.speed - v0, two.accel - a))
    rms_fit = np.sqrt(np.mean(np.square(err_fit), axis=0))
    rms_two = np.sqrt(np.mean(np.square(err_two), axis=0))
    assert rms_fit[0] < 0.25 and rms_fit[1] < 1.2, rms_fit
    # lag-free and still less noisy than the two-row differences (0.2 m/s noise -> 1.4 m/s^2)
    assert rms_fit[0] <= rms_two[0] and rms_fit[1] < 0.8 * rms_two[1], (rms_fit, rms_two)


def test_yaw_rate_is_the_slope_at_now_not_a_window_average() -> None:
    # a yaw rate growing at 0.5 rad/s^2: a window average would lag behind it
    st, mask = _rows(8.0, 0.0)
    st[:, 2] = 0.3 * HISTORY_T + 0.25 * HISTORY_T**2
    m = fit_motion(HISTORY_T, st, mask)
    assert m.yaw_rate == pytest.approx(0.3, abs=1e-6)


def test_a_single_row_keeps_its_velocity() -> None:
    st, mask = _rows(5.0, 0.0)
    mask[:-1] = False
    m = fit_motion(HISTORY_T, st, mask)
    assert m.speed == pytest.approx(5.0) and m.accel == 0.0 and m.yaw_rate == 0.0
