"""The hand-set model: the documented cost with the constant-velocity predictor."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from riskmap.context import DrivingContext
from riskmap.cost import default_params
from riskmap.planner import HANDSET_MODEL
from riskmap.prediction import constant_velocity
from service.inference.base import Inference, describe_params


class HandsetModel:
    """The documented hand-set cost with the constant-velocity predictor (no learned model)."""

    kind = "handset"

    def __init__(self, model_dir: Path, reason: str) -> None:
        self.model_dir = model_dir
        self.reason = reason
        self.params = default_params()

    @property
    def ref(self) -> dict[str, str]:
        return dict(HANDSET_MODEL)

    def infer(self, ctx: DrivingContext) -> Inference:
        return Inference(constant_velocity(ctx), self.params)

    def describe(self) -> dict[str, Any]:
        return {
            **self.ref,
            "kind": self.kind,
            "predictor": "constant-velocity",
            "cost": describe_params(self.params),
            "note": (
                "no learned model is loaded: plans use the hand-set cost and the "
                f"constant-velocity predictor ({self.reason})"
            ),
            "model_dir": None,
            "manifest": None,
        }

    def close(self) -> None:
        return None
