"""What every model gives the runtime: the :class:`Inference` of a context, the
:class:`PlanningModel` protocol, the load error, and the cost parameters as a document."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np

from riskmap.context import DrivingContext
from riskmap.contract import RISK_COMPONENTS
from riskmap.cost import CHANNELS, CostParams
from riskmap.prediction import Prediction


class ModelLoadError(RuntimeError):
    """The model folder cannot be served (bad manifest, missing file, sha256 mismatch)."""


@dataclass
class Inference:
    """What a model gives the planner for one context: agents' futures and the cost."""

    prediction: Prediction
    params: CostParams | None = None


class PlanningModel(Protocol):
    """A model the runtime can plan with (hand-set or learned)."""

    kind: str

    @property
    def ref(self) -> dict[str, str]:
        """``{"name", "version", "sha256"}`` as in every response's ``model``."""
        ...

    def infer(self, ctx: DrivingContext) -> Inference: ...

    def describe(self) -> dict[str, Any]: ...

    def close(self) -> None: ...


def describe_params(params: CostParams) -> dict[str, Any]:
    """The cost parameters as a plain document (per-step arrays as lists)."""

    def value(row: np.ndarray) -> float | list[float]:
        return float(row[0]) if row.size == 1 else row.tolist()

    beta = np.asarray(params.beta, dtype=float).reshape(len(CHANNELS), -1)
    lam = np.asarray(params.lam, dtype=float).reshape(len(CHANNELS), -1)
    w_acc, w_yaw = np.asarray(params.w_smooth, dtype=float).tolist()
    return {
        "form": params.form,
        "channels": {
            name: {"beta": value(beta[i]), "lambda": value(lam[i])}
            for i, name in enumerate(CHANNELS)
        },
        "w_col": value(np.asarray(params.w_col, dtype=float).reshape(-1)),
        "w_smooth": {"acceleration": w_acc, "yaw_rate": w_yaw},
        "w_d": float(params.w_d),
        "v_target": (
            "the route line's speed limit, lowered before and in curves (planner.target_speeds)"
            if params.v_target is None
            else np.asarray(params.v_target).tolist()
        ),
        "risk_components": list(RISK_COMPONENTS),
    }


InferFn = Callable[[DrivingContext], Inference]
