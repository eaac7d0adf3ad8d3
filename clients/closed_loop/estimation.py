"""What the planner is told about the ego: its executed states, or what an estimator gives.

The closed loop executes the plan exactly (the ego's true box state after each step is the
plan's row at 0.1 s); a vehicle's own state estimate is not that exact. :class:`EgoEstimator`
turns the true states into the ego rows of each request:

* ``speed_from_positions``: the speed and velocity of row k are those of the last step's
  displacement, ``(p_k - p_(k-1)) / dt`` (true positions): the mean velocity over that step,
  i.e. the velocity of half a step earlier (0.05 s late; a braking ego is reported faster
  than it is by ``a * dt / 2``). The first row of a history, without a predecessor, keeps its
  own velocity.
* ``position_noise_m``: independent Gaussian noise of that std (m) on x and on y of each
  reported position. Drawn once per row when the row is estimated, so a past row keeps its
  value in every later request (as a logged estimate does).
* ``speed_noise_mps``: Gaussian noise of that std (m/s) added to each reported speed (clipped
  at 0), along the reported direction.

The differencing uses the true positions: differencing noisy ones would turn 0.1 m of position
noise into ~1.4 m/s of speed noise, which the speed-noise option models on its own. Yaw stays
the executed one. The noise comes from ``numpy.random.default_rng([seed, NOISE_SEED_TAG])``:
same seed, same noise, whatever the driver does.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from clients.closed_loop.config import NOISE_SEED_TAG
from riskmap.contract import DT
from riskmap.types import NDArrayF64


@dataclass(frozen=True)
class Estimation:
    """The estimation options (m, m/s); the default reports the exact state."""

    speed_from_positions: bool = False
    position_noise_m: float = 0.0
    speed_noise_mps: float = 0.0

    @property
    def exact(self) -> bool:
        return not (self.speed_from_positions or self.position_noise_m or self.speed_noise_mps)


LAG = Estimation(speed_from_positions=True, position_noise_m=0.1, speed_noise_mps=0.2)
"""The lagging estimate of the report (issue #18): speed from positions, 0.1 m and 0.2 m/s."""


def reported_row(
    est: Estimation,
    prev: NDArrayF64 | None,
    now: NDArrayF64,
    rng: np.random.Generator,
    dt: float = DT,
) -> NDArrayF64:
    """The reported box state [x, y, yaw, vx, vy] (m, rad, m/s) for the true state ``now`` (5,),
    the true state one step earlier being ``prev`` (5,; None: none)."""
    out = np.array(now, dtype=np.float64)
    if est.speed_from_positions and prev is not None:
        out[3:5] = (now[:2] - prev[:2]) / dt
    if est.speed_noise_mps > 0:
        speed = float(np.hypot(out[3], out[4]))
        if speed > 1e-9:
            direction = out[3:5] / speed
        else:
            direction = np.array([np.cos(now[2]), np.sin(now[2])])
        speed = max(speed + est.speed_noise_mps * float(rng.standard_normal()), 0.0)
        out[3:5] = speed * direction
    if est.position_noise_m > 0:
        out[:2] += est.position_noise_m * rng.standard_normal(2)
    return out


class EgoEstimator:
    """The reported ego history (H, 5) beside the true one (see the module docstring)."""

    def __init__(self, est: Estimation, seed: int, history: NDArrayF64) -> None:
        """``history`` (H, 5): the true box states of the last H steps, the newest last."""
        self.est = est
        self.rng = np.random.default_rng([int(seed), NOISE_SEED_TAG])
        self.last_true = np.array(history[-1], dtype=np.float64)
        rows = [
            reported_row(est, history[i - 1] if i else None, history[i], self.rng)
            for i in range(history.shape[0])
        ]
        self.rows = np.stack(rows) if rows else np.zeros((0, 5))

    def push(self, true_now: NDArrayF64) -> NDArrayF64:
        """Append the reported row of the true state ``true_now`` (5,); returns the reported
        history (H, 5), the oldest row dropped."""
        row = reported_row(self.est, self.last_true, true_now, self.rng)
        self.last_true = np.array(true_now, dtype=np.float64)
        self.rows = np.concatenate([self.rows[1:], row[None]])
        return self.rows
