"""The plan-v1 response document of a plan: samples, risk values, the chosen trajectory in the
request's map frame, the model, the timings.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from riskmap.context import DrivingContext
from riskmap.contract import RISK_COMPONENTS
from riskmap.cost import CostParams, default_params
from riskmap.geometry.se2 import wrap_angle
from riskmap.planner.result import (
    PlanResult,
)
from riskmap.prediction import Prediction, prediction_document
from riskmap.types import NDArrayInt


# --------------------------------------------------------------------------------------------
def params_digest(params: CostParams) -> str:
    """sha256 of a cost configuration (so that clients can tell configurations apart)."""
    import hashlib

    parts = [
        np.asarray(x, dtype=np.float64).tobytes()
        for x in (
            params.beta,
            params.lam,
            params.w_col,
            params.w_smooth,
            params.w_d,
        )
    ]
    parts.append(params.form.encode())
    return hashlib.sha256(b"|".join(parts)).hexdigest()


HANDSET_MODEL = {
    "name": "handset-cost+constant-velocity",
    "version": "0",
    "sha256": params_digest(default_params()),
}


def request_route_index(ctx: DrivingContext, route_index: NDArrayInt) -> NDArrayInt:
    """(S,) each sample's line as an index into the request's ``map.route``: ``ctx.routes``
    leaves out degenerate lines (``ctx.route_source`` maps them back), so the lattice's own
    ``route_index`` (S,) is into ``ctx.routes``."""
    src = ctx.route_source
    if len(src) and src.tolist() != list(range(len(ctx.routes))):
        return src[np.asarray(route_index, dtype=np.int64)]
    return np.asarray(route_index, dtype=np.int64)


def build_response(
    result: PlanResult,
    ctx: DrivingContext,
    *,
    request_id: str | None,
    model: dict[str, str],
    return_level: str = "summary",
    frame: str = "map",
    status: str | None = None,
    warnings: list[str] | None = None,
    timing_ms: dict[str, float] | None = None,
    prediction: Prediction | None = None,
) -> dict[str, Any]:
    """The plan-v1 response document (plain lists and floats, ready for JSON or msgpack).

    Positions are returned in the request's map frame unless ``frame == "ego"``. ``prediction``
    (where given, for ``options.predictions``) is answered as ``predictions``.
    """
    traj = result.trajectory.copy()
    if frame == "map":
        traj[:, 1:3] = ctx.pose.transform_points(traj[:, 1:3])
        traj[:, 3] += ctx.pose.yaw
    traj[:, 3] = wrap_angle(traj[:, 3])
    doc: dict[str, Any] = {
        "request_id": request_id,
        "status": status or result.status,
        "warnings": list(ctx.warnings) + list(result.warnings) + list(warnings or []),
        "model": dict(model),
        "frame": frame,
        "trajectory": traj.tolist(),
        "selected_index": result.selected_index,
    }
    if return_level in ("summary", "full"):
        c = result.costs
        samples: dict[str, Any] = {
            "count": result.lattice.count,
            "cost": c.cost.tolist(),
            "risk": c.risk.tolist(),
            "components": {
                name: c.components[:, i].tolist() for i, name in enumerate(RISK_COMPONENTS)
            },
            "valid": result.valid.tolist(),
            "route_index": request_route_index(ctx, result.lattice.route_index).tolist(),
        }
        if return_level == "full":
            pts = result.lattice.xy[:, 1:]
            if frame == "map":
                pts = ctx.pose.transform_points(pts)
            samples["points"] = pts.tolist()
            samples["point_risk"] = c.point_risk.tolist()
        doc["samples"] = samples
    if prediction is not None:
        pose = ctx.pose if frame == "map" else None
        doc["predictions"] = prediction_document(prediction, ctx.agent_ids, pose)
    doc["timing_ms"] = dict(timing_ms or {})
    return doc


def stage_ms(names: tuple[str, ...], marks: tuple[float, ...]) -> dict[str, float]:
    """Milliseconds between consecutive ``time.perf_counter()`` marks, one per stage name
    (``len(marks) == len(names) + 1``)."""
    return {n: (marks[i + 1] - marks[i]) * 1e3 for i, n in enumerate(names)}
