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


# a closed-loop ego's exact rows (SUMO, random seed 1, t = 1.0 s), ego frame [x, y, yaw, vx, vy]:
# its acceleration rose from 2 to 5.5 m/s^2 over the window
_SUMO_ROWS = [
    [-14.9567, -0.3273, 0.0163, 7.4897, 0.1223], [-14.181, -0.3179, 0.0266, 7.6944, 0.2049],
    [-13.3849, -0.3028, 0.0339, 7.8973, 0.2677], [-12.5687, -0.2828, 0.0384, 8.0986, 0.3115],
    [-11.7326, -0.2581, 0.0404, 8.2985, 0.3352], [-10.877, -0.2287, 0.0397, 8.4959, 0.3377],
    [-10.0023, -0.1947, 0.0382, 8.8483, 0.3382], [-9.0908, -0.1612, 0.0354, 9.2439, 0.3275],
    [-8.1386, -0.1291, 0.032, 9.6873, 0.31], [-7.1338, -0.099, 0.0281, 10.2419, 0.2883],
    [-6.0813, -0.0716, 0.0239, 10.7195, 0.256], [-4.9746, -0.0477, 0.0194, 11.2603, 0.2187],
    [-3.8129, -0.0279, 0.0148, 11.811, 0.1744], [-2.5962, -0.0128, 0.01, 12.3606, 0.1231],
    [-1.3252, -0.0033, 0.005, 12.9037, 0.065], [0.0, 0.0, 0.0, 13.4452, 0.0],
]  # fmt: skip


def test_exact_rows_of_a_rising_acceleration_are_not_read_as_late() -> None:
    """Exact reports of a rising acceleration (the jerk is not constant): no lag is read into
    them and the speed is the reported one. With quarter-step lag candidates the fit took
    0.025 s, 13.59 m/s against the true 13.45, every cycle, and the closed-loop ego ran away
    from 13 to 26 m/s on a 16.7 m/s road."""
    st = np.asarray(_SUMO_ROWS)
    m = fit_motion(HISTORY_T, st, np.ones(16, dtype=bool))
    assert m.lag == 0.0
    assert m.speed == pytest.approx(13.4452, abs=0.02)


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
