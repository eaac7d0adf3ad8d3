"""The numpy side of the learned predictor: its inputs from a context, its outputs as a Prediction.

Training (``model_export``), the ONNX parity checks and the service all go through these two
functions, so the network sees the same arrays wherever it runs and its outputs are read the
same way.

- :func:`predictor_feeds`: :func:`riskmap.features.featurize` with a batch axis of 1, as the
  ONNX graph's inputs (:data:`INPUT_SPEC` names, dtypes and shapes).
- :func:`prediction_from_outputs`: the graph's outputs (:data:`OUTPUT_SPEC`) for the featurised
  agent rows, mapped back onto the context's agents. Agents beyond the ``max_agents`` nearest
  (not featurised) keep the constant-velocity Gaussian as one mode of M (the others get
  probability 0, so the collision gates skip them).
"""

from __future__ import annotations

from typing import Any, cast

import numpy as np

from riskmap.context import DrivingContext
from riskmap.cost import CostParams
from riskmap.features import FeatureSpec, featurize
from riskmap.prediction import Prediction, constant_velocity
from riskmap.situation import HEAD_STATE_FEATURES, head_state
from riskmap.types import NDArrayBool

PREDICTOR_FORMAT = "riskmap-predictor-v1"

# name -> (dtype, shape); B batch, A agents, P polylines, T history, K points, M modes, F future
INPUT_SPEC: dict[str, tuple[str, tuple[str | int, ...]]] = {
    "ego": ("float32", ("B", "T", 6)),
    "ego_mask": ("bool", ("B", "T")),
    "agents": ("float32", ("B", "A", "T", 6)),
    "agents_mask": ("bool", ("B", "A", "T")),
    "agent_type": ("int64", ("B", "A")),
    "agent_size": ("float32", ("B", "A", 2)),
    "map": ("float32", ("B", "P", "K", 2)),
    "map_mask": ("bool", ("B", "P")),
    "map_type": ("int64", ("B", "P")),
    "map_attr": ("float32", ("B", "P", 5)),
}
OUTPUT_SPEC: dict[str, tuple[str, tuple[str | int, ...]]] = {
    "mu": ("float32", ("B", "A", "M", "F", 2)),
    "sigma": ("float32", ("B", "A", "M", "F", 2)),
    "rho": ("float32", ("B", "A", "M", "F")),
    "logits": ("float32", ("B", "A", "M")),
    "probs": ("float32", ("B", "A", "M")),
    "context": ("float32", ("B", "D")),
}

# the risk heads (stage 2, an optional second graph of the same model folder); D context width
RISK_HEADS_INPUT_SPEC: dict[str, tuple[str, tuple[str | int, ...]]] = {
    "context": ("float32", ("B", "D")),
    "state": ("float32", ("B", "F")),
}
RISK_HEADS_OUTPUT_SPEC: dict[str, tuple[str, tuple[str | int, ...]]] = {
    "beta": ("float32", ("B", 3, 30)),
    "lam": ("float32", ("B", 3, 30)),
    "w_col": ("float32", ("B", 30)),
    "w_smooth": ("float32", ("B", 2)),
    "w_d": ("float32", ("B",)),
    "v_bar": ("float32", ("B", 30)),
}


def risk_head_state(
    ctx: DrivingContext, features: tuple[str, ...] = HEAD_STATE_FEATURES
) -> np.ndarray:
    """The risk heads' ``state`` input of one context: (1, F) float32, the named features of
    :mod:`riskmap.situation` in order, unscaled (m/s, m/s^2, m), exactly what stage-2 training
    stored per window. Heads exported before these features take
    :data:`~riskmap.situation.LEGACY_HEAD_STATE` ([ego speed, first route's speed limit])."""
    return head_state(ctx, features)


def predictor_feeds(
    ctx: DrivingContext, spec: FeatureSpec | None = None
) -> tuple[dict[str, np.ndarray], np.ndarray]:
    """The network inputs of one context with a batch axis of 1, and the agent rows' indices.

    Returns:
        feeds: :data:`INPUT_SPEC` arrays, B = 1 (A, P from ``spec``).
        agent_index: (A,) int64, the context agent of each row, -1 for padding.
    """
    f = featurize(ctx, spec)
    feeds = {
        k: np.ascontiguousarray(f[k][None], dtype=np.dtype(INPUT_SPEC[k][0])) for k in INPUT_SPEC
    }
    return feeds, f["agent_index"].astype(np.int64)


def prediction_from_outputs(
    outputs: dict[str, Any], agent_index: np.ndarray, ctx: DrivingContext
) -> Prediction:
    """The context's :class:`Prediction` from the network outputs of one context.

    Args:
        outputs: ``mu`` / ``sigma`` (1, A, M, 30, 2) m, ego frame; ``rho`` (1, A, M, 30);
            ``probs`` (1, A, M).
        agent_index: (A,) context agent per row (-1 padding), from :func:`predictor_feeds`.
        ctx: the context (N agents).

    Returns:
        Prediction (N, M, 30, ...) in float64; agents the network did not predict (beyond
        the featurised rows, or never observed) carry the constant-velocity Gaussian in mode 0
        with probability 1.

    Raises:
        ValueError: the outputs have the wrong shapes or break the prediction's invariants
        (non-finite, sigma <= 0, |rho| >= 1).
    """
    mu = np.asarray(outputs["mu"], dtype=np.float64)
    if mu.ndim != 5 or mu.shape[0] != 1 or mu.shape[1] != len(agent_index):
        raise ValueError(f"mu must be (1, {len(agent_index)}, M, F, 2); got {mu.shape}")
    M = mu.shape[2]
    cv = constant_velocity(ctx)
    n = ctx.num_agents
    out = Prediction(
        mu=np.repeat(cv.mu, M, axis=1),
        sigma=np.repeat(cv.sigma, M, axis=1),
        rho=np.repeat(cv.rho, M, axis=1),
        probs=np.zeros((n, M)),
    )
    out.probs[:, 0] = 1.0
    rows = np.flatnonzero(agent_index >= 0)
    idx = agent_index[rows]
    if idx.size and (idx.max() >= n or len(np.unique(idx)) != idx.size):
        raise ValueError("agent_index must name distinct agents of the context")
    # never-observed agents keep the far-away CV
    observed = cast(NDArrayBool, ctx.agent_mask.any(axis=1))[idx]
    rows, idx = rows[observed], idx[observed]
    out.mu[idx] = mu[0, rows]
    out.sigma[idx] = np.asarray(outputs["sigma"], dtype=np.float64)[0, rows]
    out.rho[idx] = np.asarray(outputs["rho"], dtype=np.float64)[0, rows]
    probs = np.asarray(outputs["probs"], dtype=np.float64)[0, rows]
    out.probs[idx] = probs / probs.sum(axis=1, keepdims=True)
    out.check()
    return out


def cost_params_from_outputs(outputs: dict[str, Any], form: str = "risk") -> CostParams:
    """:class:`~riskmap.cost.CostParams` of one context from the risk heads' outputs.

    Args:
        outputs: ``beta`` / ``lam`` (1, 3, 30) or (3, 30), ``w_col`` (1, 30), ``w_smooth``
            (1, 2), ``w_d`` (1,), ``v_bar`` (1, 30) m/s (a leading batch axis of 1 is dropped).
        form: ``"risk"`` or ``"linear"``.

    Raises:
        ValueError: non-finite parameters or wrong shapes.
    """

    def arr(key: str, shape: tuple[int, ...]) -> np.ndarray:
        a = np.asarray(outputs[key], dtype=np.float64)
        if a.shape[:1] == (1,) and a.shape[1:] == shape:
            a = a[0]
        if a.shape != shape or not np.isfinite(a).all():
            raise ValueError(f"risk head output {key} must be finite with shape {shape}")
        return a

    return CostParams(
        beta=arr("beta", (3, 30)),
        lam=arr("lam", (3, 30)),
        w_col=arr("w_col", (30,)),
        w_smooth=arr("w_smooth", (2,)),
        w_d=float(np.asarray(outputs["w_d"], dtype=np.float64).reshape(-1)[0]),
        v_target=arr("v_bar", (30,)),
        form=form,
    )
