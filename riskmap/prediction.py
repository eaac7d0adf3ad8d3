"""Predicted agent futures as SeqMVN mixtures, and the constant-velocity Gaussian predictor.

A prediction gives every agent M modes, each a sequence of 30 bivariate Gaussians at
t = 0.1 ... 3.0 s (paper III-C): means (mu_x, mu_y), standard deviations (sigma_x, sigma_y) and
correlation rho, plus mode probabilities. All positions are in the ego frame at t = 0.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, cast

import numpy as np

from riskmap.context import HISTORY_T, DrivingContext
from riskmap.contract import DT, TRAJECTORY_STEPS
from riskmap.geometry.se2 import SE2
from riskmap.types import NDArrayBool, NDArrayF64

FUTURE_STEPS = TRAJECTORY_STEPS
FUTURE_T: NDArrayF64 = np.round(np.arange(1, FUTURE_STEPS + 1) * DT, 10)  # (30,)


@dataclass
class Prediction:
    """SeqMVN mixtures for N agents (ego frame).

    Attributes:
        mu: (N, M, 30, 2) means, m.
        sigma: (N, M, 30, 2) standard deviations (sigma_x, sigma_y) > 0, m.
        rho: (N, M, 30) correlation in (-1, 1).
        probs: (N, M) mode probabilities summing to 1 per agent.
    """

    mu: NDArrayF64
    sigma: NDArrayF64
    rho: NDArrayF64
    probs: NDArrayF64

    def check(self) -> None:
        """Raise ValueError unless every array is finite, sigma > 0, |rho| < 1, probs sum to 1.

        A broken prediction must fail loudly: the collision gates would otherwise drop a NaN
        agent silently and the plan would ignore it.
        """
        problems = []
        for name in ("mu", "sigma", "rho", "probs"):
            if not np.all(np.isfinite(getattr(self, name))):
                problems.append(f"{name} has non-finite values")
        if np.any(self.sigma <= 0):
            problems.append("sigma must be > 0")
        if np.any(np.abs(self.rho) >= 1):
            problems.append("|rho| must be < 1")
        if self.probs.size and not np.allclose(self.probs.sum(axis=1), 1.0, atol=1e-4):
            problems.append("mode probabilities must sum to 1 per agent")
        if problems:
            raise ValueError("invalid prediction: " + "; ".join(problems))

    @property
    def num_agents(self) -> int:
        return int(self.mu.shape[0])

    @property
    def num_modes(self) -> int:
        return int(self.mu.shape[1])

    @classmethod
    def from_array(cls, params: NDArrayF64, logits_or_probs: NDArrayF64) -> Prediction:
        """From the network layout: params (N, M, 30, 5) [mu_x, mu_y, sigma_x, sigma_y, rho] and
        mode probabilities (N, M) (already normalised)."""
        p = np.asarray(params, dtype=np.float64)
        return cls(
            mu=p[..., 0:2],
            sigma=p[..., 2:4],
            rho=p[..., 4],
            probs=np.asarray(logits_or_probs, dtype=np.float64),
        )

    def headings(self, fallback_yaw: NDArrayF64) -> NDArrayF64:
        """Heading of each mode's mean motion (N, M, 30) rad; where a step moves less than 5 cm
        the agent's current yaw ``fallback_yaw`` (N,) is used."""
        steps = np.gradient(self.mu, axis=2) if self.mu.shape[2] > 1 else np.zeros_like(self.mu)
        moving = np.hypot(steps[..., 0], steps[..., 1]) > 0.05
        ang = np.arctan2(steps[..., 1], steps[..., 0])
        return np.where(moving, ang, np.asarray(fallback_yaw)[:, None, None])


def prediction_document(
    pred: Prediction, agent_ids: list[str], pose: SE2 | None = None
) -> dict[str, Any]:
    """The response's ``predictions`` (plain lists, ``docs/api.md``) of ``pred`` (ego frame).

    ``pose`` (ego -> map) moves the means into the map frame and rotates each covariance
    (``R S R^T``; sigma and rho are re-derived from it); None keeps the ego frame.

    Returns:
        ``agent_ids`` (N,), ``probs`` (N, M), ``mean`` (N, M, 30, 2) m, ``sigma`` (N, M, 30, 2)
        m along the frame's axes, ``rho`` (N, M, 30).
    """
    mu, sigma, rho = pred.mu, pred.sigma, pred.rho
    if pose is not None:
        mu = pose.transform_points(mu)
        sxx, syy = sigma[..., 0] ** 2, sigma[..., 1] ** 2
        sxy = rho * sigma[..., 0] * sigma[..., 1]
        c, s = np.cos(pose.yaw), np.sin(pose.yaw)
        nxx = c * c * sxx - 2.0 * c * s * sxy + s * s * syy
        nyy = s * s * sxx + 2.0 * c * s * sxy + c * c * syy
        nxy = c * s * (sxx - syy) + (c * c - s * s) * sxy
        sigma = np.stack((np.sqrt(nxx), np.sqrt(nyy)), axis=-1)
        rho = np.clip(nxy / (sigma[..., 0] * sigma[..., 1]), -0.999999, 0.999999)
    return {
        "agent_ids": list(agent_ids),
        "probs": pred.probs.tolist(),
        "mean": mu.tolist(),
        "sigma": sigma.tolist(),
        "rho": rho.tolist(),
    }


@dataclass(frozen=True)
class ConstantVelocityConfig:
    """Standard deviations along and across the direction of motion: s0 + k * t (m, m/s)."""

    sigma_lon0: float = 0.3
    sigma_lon_rate: float = 0.6
    sigma_lat0: float = 0.2
    sigma_lat_rate: float = 0.25


def constant_velocity(ctx: DrivingContext, cfg: ConstantVelocityConfig | None = None) -> Prediction:
    """One-mode Gaussian prediction: each agent keeps its last observed velocity.

    The context form of :func:`constant_velocity_from_states` (see there).

    Returns:
        Prediction with M = 1 (N, 1, 30, ...).
    """
    return constant_velocity_from_states(
        ctx.agent_current,
        HISTORY_T[ctx.agent_last_index],
        cast(NDArrayBool, ctx.agent_mask.any(axis=1)),
        cfg,
    )


def constant_velocity_from_states(
    current: NDArrayF64,
    tau: NDArrayF64,
    has: NDArrayBool,
    cfg: ConstantVelocityConfig | None = None,
) -> Prediction:
    """One-mode Gaussian prediction from each agent's last observed state.

    The last valid history step (time tau <= 0) is propagated to every future time t, so the
    horizon since the observation is t - tau; sigma grows linearly with it, aligned with the
    direction of motion (the agent's yaw when slower than 0.5 m/s). Agents without any valid
    step get a far-away, tiny Gaussian (they cannot be predicted and must not cause risk).

    Args:
        current: (N, 5) [x, y, yaw, vx, vy] of the last valid step, m, rad, m/s (ego frame).
        tau: (N,) time of that step, s (<= 0).
        has: (N,) bool, the agent has a valid step at all.

    Returns:
        Prediction with M = 1 (N, 1, 30, ...).
    """
    cfg = cfg or ConstantVelocityConfig()
    st = np.asarray(current, dtype=np.float64)
    has = np.asarray(has, dtype=bool)
    n = st.shape[0]
    h = FUTURE_T[None, :] - np.asarray(tau, dtype=np.float64)[:, None]  # (N, 30)
    mu = st[:, None, 0:2] + st[:, None, 3:5] * h[..., None]
    speed = np.hypot(st[:, 3], st[:, 4])
    ang = np.where(speed > 0.5, np.arctan2(st[:, 4], st[:, 3]), st[:, 2])
    s_lon = cfg.sigma_lon0 + cfg.sigma_lon_rate * h
    s_lat = cfg.sigma_lat0 + cfg.sigma_lat_rate * h
    c, s = np.cos(ang)[:, None], np.sin(ang)[:, None]
    var_x = (c * s_lon) ** 2 + (s * s_lat) ** 2
    var_y = (s * s_lon) ** 2 + (c * s_lat) ** 2
    cov = c * s * (s_lon**2 - s_lat**2)
    sx, sy = np.sqrt(var_x), np.sqrt(var_y)
    rho = np.clip(cov / (sx * sy), -0.999, 0.999)
    mu = np.where(has[:, None, None], mu, 1e6)
    return Prediction(
        mu=mu[:, None],
        sigma=np.stack((sx, sy), axis=-1)[:, None],
        rho=rho[:, None],
        probs=np.ones((n, 1)),
    )
