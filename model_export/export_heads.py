"""ONNX export of the stage-2 risk heads into an exported model folder, with its parity check.

``riskmap-export --checkpoint runs/predictor/best.pt --heads runs/cost/best.pt ...`` (or
:func:`export_heads` on a folder that :func:`model_export.export.export_model` wrote):

1. loads the :class:`~model_export.cost_model.RiskHeads` of a ``riskmap-train cost`` checkpoint;
2. exports them with torch's dynamo exporter at opset 18 to ``risk_heads.onnx`` (one file, the
   batch axis dynamic and named ``B``; inputs and outputs
   :data:`riskmap.model_io.RISK_HEADS_INPUT_SPEC` / ``RISK_HEADS_OUTPUT_SPEC``);
3. checks parity, onnxruntime against torch: random context features (scaled like the real
   ones), and, where given, real stage-2 windows (their stored context feature and state);
   every output at most ``tolerance`` absolute **and** relative to its scale; end to end, the
   least-cost sample of each real window under the onnxruntime parameters is the one under the
   torch parameters (``riskmap.cost.evaluate_cost`` on the stored measurements);
4. adds ``risk_heads.onnx`` and ``risk_heads.pt`` to the manifest's files (with sha256) and a
   ``risk_heads`` section (entry, form, interface, parity, training, evaluation), so that the
   service plans with the learned cost (``service.inference.adapters``).
"""

from __future__ import annotations

import dataclasses
import json
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor, nn

from model_export.cost_model import RiskHeads
from model_export.export import (
    ExportError,
    dynamo_export,
    make_session,
    max_abs_diff,
    sha256_file,
)
from model_export.train_cost import load_heads_checkpoint
from riskmap.cost import evaluate_cost
from riskmap.model_io import (
    RISK_HEADS_INPUT_SPEC,
    RISK_HEADS_OUTPUT_SPEC,
    cost_params_from_outputs,
)

HEADS_NAME = "risk_heads.onnx"
HEADS_WEIGHTS = "risk_heads.pt"
HEADS_OUTPUTS: tuple[str, ...] = tuple(RISK_HEADS_OUTPUT_SPEC)
TOLERANCE = 1e-4


class OnnxRiskHeads(nn.Module):
    """:class:`RiskHeads` with positional inputs and a tuple of outputs (the export's form)."""

    def __init__(self, heads: RiskHeads) -> None:
        super().__init__()
        self.heads = heads

    def forward(self, context: Tensor, state: Tensor) -> tuple[Tensor, ...]:
        out = self.heads(context, state)
        return tuple(out[k] for k in HEADS_OUTPUTS)


def torch_head_outputs(heads: RiskHeads, context: np.ndarray, state: np.ndarray) -> dict:
    """``context`` (B, D), ``state`` (B, 2) m/s -> {name: (B, ...) float32 arrays}."""
    with torch.no_grad():
        out = heads(torch.from_numpy(context), torch.from_numpy(state))
    return {k: out[k].numpy() for k in HEADS_OUTPUTS}


def onnx_head_outputs(session: Any, context: np.ndarray, state: np.ndarray) -> dict:
    """The same through onnxruntime."""
    values = session.run(list(HEADS_OUTPUTS), {"context": context, "state": state})
    return dict(zip(HEADS_OUTPUTS, values, strict=True))


def export_heads_onnx(heads: RiskHeads, path: Path) -> None:
    """Export ``heads`` to ``path`` (module docstring, step 2) and check the named batch axis."""
    import onnx

    d = heads.cfg.context_dim
    scales = heads.state_scale  # (F,) the features' unit ranges, as the heads scale them
    ex = (
        torch.randn(3, d),
        torch.rand(3, len(scales), generator=torch.Generator().manual_seed(0)) * scales,
    )
    batch = torch.export.Dim("B")
    dynamo_export(
        OnnxRiskHeads(heads).eval(), ex, path, {"context": {0: batch}, "state": {0: batch}},
        RISK_HEADS_INPUT_SPEC, HEADS_OUTPUTS,
    )  # fmt: skip
    proto = onnx.load(str(path))
    onnx.checker.check_model(proto, full_check=True)
    for value in (*proto.graph.input, *proto.graph.output):
        first = value.type.tensor_type.shape.dim[0]
        if first.dim_param != "B":
            raise ExportError(f"{path.name}: {value.name}'s batch axis was fixed ({first})")
    del proto.metadata_props[:]
    for key, val in {
        "format": "riskmap-risk-heads-v1",
        "head_config": json.dumps(dataclasses.asdict(heads.cfg)),
        "inputs": json.dumps({k: list(s) for k, (_, s) in RISK_HEADS_INPUT_SPEC.items()}),
        "outputs": json.dumps({k: list(s) for k, (_, s) in RISK_HEADS_OUTPUT_SPEC.items()}),
    }.items():
        entry = proto.metadata_props.add()
        entry.key, entry.value = key, val
    onnx.save(proto, str(path))


def _diff(a: dict, b: dict) -> tuple[float, float]:
    """(max absolute difference, max difference relative to each output's scale)."""
    absd = max_abs_diff(a, b, HEADS_OUTPUTS)
    rel = max(
        float(np.max(np.abs(a[k] - b[k]) / np.maximum(np.abs(a[k]), 1.0))) for k in HEADS_OUTPUTS
    )
    return absd, rel


def heads_parity(
    heads: RiskHeads,
    session: Any,
    contexts: int = 50,
    real: dict[str, np.ndarray] | None = None,
) -> dict[str, Any]:
    """Parity of the exported heads (module docstring, step 3).

    Args:
        real: stage-2 arrays of real windows: ``context`` (W, D), ``state`` (W, F) and, for the
            end-to-end check, ``meas`` (W, S, 30, 7) and ``valid`` (W, S) (the hard constraints).
    """
    rng = np.random.default_rng(0)
    d = heads.cfg.context_dim
    scale = float(np.std(real["context"])) if real is not None and len(real["context"]) else 1.0
    worst_abs, worst_rel = 0.0, 0.0
    scales = heads.state_scale.numpy()
    for i in range(contexts):
        b = 1 + i % 7
        ctx = (rng.standard_normal((b, d)) * scale).astype(np.float32)
        st = (rng.uniform(0.0, 1.0, (b, len(scales))) * scales).astype(np.float32)
        a, r = _diff(torch_head_outputs(heads, ctx, st), onnx_head_outputs(session, ctx, st))
        worst_abs, worst_rel = max(worst_abs, a), max(worst_rel, r)
    report: dict[str, Any] = {
        "random": {"contexts": contexts, "max_abs": worst_abs, "max_rel": worst_rel},
        "real": {"windows": 0, "max_abs": 0.0, "max_rel": 0.0},
    }
    if real is not None and len(real["context"]):
        ctx, st = real["context"].astype(np.float32), real["state"].astype(np.float32)
        t_out, o_out = torch_head_outputs(heads, ctx, st), onnx_head_outputs(session, ctx, st)
        a, r = _diff(t_out, o_out)
        same, total = 0, 0
        form = heads.cfg.form
        for w in range(len(ctx)):  # one numpy cost per window (the service's own code)
            ok = real["valid"][w]
            if not ok.any():
                continue
            picks = []
            for out in (t_out, o_out):
                params = cost_params_from_outputs({k: v[w : w + 1] for k, v in out.items()}, form)
                meas = _measurements(real["meas"][w])
                cost = evaluate_cost(meas, params, params.v_target).cost
                picks.append(int(np.argmin(np.where(ok, cost, np.inf))))
            same += picks[0] == picks[1]
            total += 1
        report["real"] = {
            "windows": len(ctx),
            "max_abs": a,
            "max_rel": r,
            "same_selection": same / total if total else None,
            "selection_windows": total,
        }
    return report


def _measurements(meas: np.ndarray) -> Any:
    from model_export.cost_measure import measurements_from_array

    return measurements_from_array(meas)


def _spec(spec: dict[str, tuple[str, tuple[str | int, ...]]]) -> dict[str, Any]:
    return {k: {"dtype": d, "shape": list(s)} for k, (d, s) in spec.items()}


def export_heads(
    heads_checkpoint: Path | str,
    model_dir: Path | str,
    *,
    real: dict[str, np.ndarray] | None = None,
    evaluation: Path | str | None = None,
    contexts: int = 50,
    tolerance: float = TOLERANCE,
) -> dict[str, Any]:
    """Add the risk heads to an exported model folder (module docstring); returns the manifest.

    Raises:
        ExportError: no predictor manifest in ``model_dir``, a context width that differs from
            the predictor's, or parity above ``tolerance`` (the manifest is left as it was).
    """
    t0 = time.perf_counter()
    out = Path(model_dir)
    mpath = out / "manifest.json"
    if not mpath.is_file():
        raise ExportError(f"{out}: no manifest.json (export the predictor first)")
    manifest = json.loads(mpath.read_text())
    heads, ckpt = load_heads_checkpoint(heads_checkpoint)
    width = manifest.get("model_config", {}).get("d_model")
    if width is not None and width != heads.cfg.context_dim:
        raise ExportError(
            f"the heads take a {heads.cfg.context_dim}-d context, the predictor gives {width}-d"
        )
    export_heads_onnx(heads, out / HEADS_NAME)
    parity = heads_parity(heads, make_session(out / HEADS_NAME), contexts, real)
    worst = max(parity["random"]["max_abs"], parity["real"]["max_abs"])
    same = parity["real"].get("same_selection")
    if not worst <= tolerance or (same is not None and same < 0.99):
        (out / HEADS_NAME).unlink(missing_ok=True)
        raise ExportError(f"risk-head parity failed (tolerance {tolerance}): {parity}")
    torch.save(
        {"heads": heads.state_dict(), "head_config": dataclasses.asdict(heads.cfg)},
        out / HEADS_WEIGHTS,
    )
    files = [f for f in manifest["files"] if f["path"] not in (HEADS_NAME, HEADS_WEIGHTS)]
    files += [
        {"path": HEADS_NAME, "sha256": sha256_file(out / HEADS_NAME)},
        {"path": HEADS_WEIGHTS, "sha256": sha256_file(out / HEADS_WEIGHTS)},
    ]
    manifest["files"] = files
    cfg = ckpt.get("config", {})
    data_manifest = Path(cfg.get("data_root", "")) / "manifest.json"
    manifest["cost"] = f"learned risk heads ({HEADS_NAME}, form {heads.cfg.form})"
    manifest["risk_heads"] = {
        "entry": HEADS_NAME,
        "form": heads.cfg.form,
        "head_config": dataclasses.asdict(heads.cfg),
        "inputs": _spec(RISK_HEADS_INPUT_SPEC),
        "outputs": _spec(RISK_HEADS_OUTPUT_SPEC),
        "state": "riskmap.model_io.risk_head_state: the state_features, unscaled (m/s, m/s^2, m)",
        "state_features": list(heads.cfg.state_features),
        "parity": parity,
        "training": {
            "checkpoint": str(heads_checkpoint),
            "epoch": ckpt.get("epoch"),
            "val_ade": ckpt.get("val_ade"),
            "config": cfg,
            "data_manifest_sha256": sha256_file(data_manifest) if data_manifest.is_file() else None,
        },
        "evaluation": json.loads(Path(evaluation).read_text()) if evaluation else None,
        "export_time_s": round(time.perf_counter() - t0, 2),
    }
    mpath.write_text(json.dumps(manifest, indent=2) + "\n")
    return manifest


def real_stage2_arrays(root: Path | str, split: str = "test", limit: int = 200) -> dict:
    """Up to ``limit`` windows (evenly spread) of a stage-2 split for :func:`heads_parity`."""
    from model_export.cost_data import load_split

    arrays = load_split(root, split)
    n = len(arrays["context"])
    picks = np.unique(np.linspace(0, n - 1, min(limit, n)).round().astype(int)) if n else []
    return {k: arrays[k][picks] for k in ("context", "state", "meas", "valid")}
