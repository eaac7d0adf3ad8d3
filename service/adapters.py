"""Model-format adapters: how the runtime runs each kind of exported model (numpy + onnxruntime).

``riskmap-predictor-v1`` (:data:`riskmap.model_io.PREDICTOR_FORMAT`, written by
``riskmap-export``): one ONNX graph, the encoder and SeqMVN predictor. Its inputs are
:func:`riskmap.model_io.predictor_feeds` of the context with the manifest's feature spec (the
nearest ``max_agents`` agents and ``max_polylines`` polylines, as in training), its outputs go
through :func:`riskmap.model_io.prediction_from_outputs`; the cost stays the hand-set one until
the risk heads are exported.
"""

from __future__ import annotations

from typing import Any

from riskmap.context import DrivingContext
from riskmap.features import FeatureSpec
from riskmap.model_io import (
    OUTPUT_SPEC,
    PREDICTOR_FORMAT,
    prediction_from_outputs,
    predictor_feeds,
)
from service.runtime import Inference, InferFn, Manifest, ModelLoadError, register_adapter

OUTPUT_NAMES = ("mu", "sigma", "rho", "probs")


def predictor_adapter(sessions: dict[str, Any], manifest: Manifest) -> InferFn:
    """``infer(ctx)`` for a ``riskmap-predictor-v1`` folder (module docstring)."""
    session = sessions.get(manifest.entry)
    if session is None:
        raise ModelLoadError(f"{manifest.name}: the entry {manifest.entry!r} is not an ONNX file")
    names = {i.name for i in session.get_inputs()}
    want = set(manifest.raw.get("inputs", {})) or names
    outs = {o.name for o in session.get_outputs()}
    if names != want or not set(OUTPUT_NAMES) <= outs or not outs <= set(OUTPUT_SPEC):
        raise ModelLoadError(
            f"{manifest.name}: the graph's inputs {sorted(names)} / outputs {sorted(outs)} do not "
            f"match the manifest's {sorted(want)} / {list(OUTPUT_SPEC)}"
        )
    try:
        spec = FeatureSpec(**manifest.raw.get("feature_spec", {}))
    except TypeError as exc:
        raise ModelLoadError(f"{manifest.name}: bad feature_spec in the manifest: {exc}") from None

    def infer(ctx: DrivingContext) -> Inference:
        feeds, index = predictor_feeds(ctx, spec)
        values = session.run(list(OUTPUT_NAMES), feeds)
        outputs = dict(zip(OUTPUT_NAMES, values, strict=True))
        return Inference(prediction_from_outputs(outputs, index, ctx), None)

    return infer


register_adapter(PREDICTOR_FORMAT, predictor_adapter)
