"""Model-format adapters: how the runtime runs each kind of exported model (numpy + onnxruntime).

``riskmap-predictor-v1`` (:data:`riskmap.model_io.PREDICTOR_FORMAT`, written by
``riskmap-export``): one ONNX graph, the encoder and SeqMVN predictor. Its inputs are
:func:`riskmap.model_io.predictor_feeds` of the context with the manifest's feature spec (the
nearest ``max_agents`` agents and ``max_polylines`` polylines, as in training), its outputs go
through :func:`riskmap.model_io.prediction_from_outputs`. Where the manifest has a
``risk_heads`` section (``riskmap-export --heads``), a second graph maps the predictor's
``context`` output and :func:`riskmap.model_io.risk_head_state` to the cost parameters of this
context (:func:`riskmap.model_io.cost_params_from_outputs`): the learned cost; without it the
cost is the hand-set one.
"""

from __future__ import annotations

from typing import Any

from riskmap.context import DrivingContext
from riskmap.features import FeatureSpec
from riskmap.model_io import (
    OUTPUT_SPEC,
    RISK_HEADS_INPUT_SPEC,
    RISK_HEADS_OUTPUT_SPEC,
    cost_params_from_outputs,
    prediction_from_outputs,
    predictor_feeds,
    risk_head_state,
)
from riskmap.situation import LEGACY_HEAD_STATE, check_state_features
from service.inference.base import Inference, InferFn, ModelLoadError
from service.inference.manifest import Manifest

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

    heads, form, state_features = _risk_heads(sessions, manifest)
    run_names = list(OUTPUT_NAMES) + (["context"] if heads is not None else [])
    head_names = list(RISK_HEADS_OUTPUT_SPEC)

    def infer(ctx: DrivingContext) -> Inference:
        feeds, index = predictor_feeds(ctx, spec)
        values = session.run(run_names, feeds)
        outputs = dict(zip(run_names, values, strict=True))
        prediction = prediction_from_outputs(outputs, index, ctx)
        if heads is None:
            return Inference(prediction, None)
        state = risk_head_state(ctx, state_features)
        hv = heads.run(head_names, {"context": outputs["context"], "state": state})
        params = cost_params_from_outputs(dict(zip(head_names, hv, strict=True)), form)
        return Inference(prediction, params)

    return infer


def _risk_heads(sessions: dict[str, Any], manifest: Manifest) -> tuple[Any, str, tuple[str, ...]]:
    """The risk-head session (or None), cost form and state features of a manifest's
    ``risk_heads`` section (``state_features`` absent: the heads of before them,
    :data:`riskmap.situation.LEGACY_HEAD_STATE`)."""
    section = manifest.raw.get("risk_heads")
    if not section:
        return None, "risk", LEGACY_HEAD_STATE
    entry = section.get("entry")
    session = sessions.get(entry)
    form = section.get("form", "risk")
    if session is None or form not in ("risk", "linear"):
        raise ModelLoadError(
            f"{manifest.name}: risk_heads entry {entry!r} is not a listed ONNX file "
            f"or its form {form!r} is unknown"
        )
    inputs = {i.name: i for i in session.get_inputs()}
    ins = set(inputs)
    outs = {o.name for o in session.get_outputs()}
    if ins != set(RISK_HEADS_INPUT_SPEC) or not set(RISK_HEADS_OUTPUT_SPEC) <= outs:
        raise ModelLoadError(
            f"{manifest.name}: the risk heads' inputs {sorted(ins)} / outputs {sorted(outs)} do "
            f"not match {list(RISK_HEADS_INPUT_SPEC)} / {list(RISK_HEADS_OUTPUT_SPEC)}"
        )
    try:
        features = check_state_features(section.get("state_features", LEGACY_HEAD_STATE))
    except (TypeError, ValueError) as exc:
        raise ModelLoadError(f"{manifest.name}: risk_heads.state_features: {exc}") from None
    width = inputs["state"].shape[-1]
    if isinstance(width, int) and width != len(features):
        raise ModelLoadError(
            f"{manifest.name}: the risk heads take a state of {width}, the manifest names "
            f"{len(features)} state_features {list(features)}"
        )
    return session, form, features
