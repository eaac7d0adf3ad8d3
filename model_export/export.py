"""ONNX export of the trained predictor (encoder + SeqMVN decoder), its parity check and manifest.

``riskmap-export --checkpoint CKPT --out models/default`` (:func:`export_model`):

1. loads the :class:`~model_export.networks.Predictor` of a training checkpoint;
2. exports :class:`~model_export.networks.OnnxPredictor` with torch's dynamo exporter at
   opset 18, one file (no external data), the batch, agent and polyline axes dynamic and named
   ``B``, ``A``, ``P`` (the example has B = 2, A = 5, P = 7, all above 1 and distinct, so no
   axis is silently fixed); checks it with ``onnx.checker`` and that every one of those axes
   is a named dimension of the graph;
3. writes into the model's ``metadata_props`` and into ``manifest.json`` the input and output
   names, dtypes and shapes (:data:`riskmap.model_io.INPUT_SPEC` / ``OUTPUT_SPEC``), the
   feature spec and the normalisation constants the graph has baked in;
4. checks parity, onnxruntime against torch eager (:func:`parity_report`): 50 random feature
   sets with 1-128 agents and 1-256 polylines, an all-masked context (only the ego observed)
   and, where given, real dataset windows; the export fails above ``tolerance`` (1e-4 absolute);
5. copies the checkpoint's weights and config (``predictor.pt``, for the parity tests and for
   fine-tuning) and writes ``manifest.json`` with the sha256 of every file, the training
   data manifest's sha256, the training summary and, where given, the evaluation metrics.

The service (:mod:`service.runtime`) verifies the sha256 of every listed file at start-up and
runs ``predictor.onnx`` with onnxruntime through :mod:`riskmap.model_io`.
"""

from __future__ import annotations

import dataclasses
import datetime as dt
import hashlib
import json
import time
import warnings
from collections.abc import Iterable
from pathlib import Path
from typing import Any

import numpy as np
import torch

from model_export.networks import (
    INPUT_KEYS,
    MASK_VALUE,
    OUTPUT_KEYS,
    SIZE_SCALE,
    OnnxPredictor,
    Predictor,
    count_parameters,
    encoder_config_from_dict,
)
from riskmap.features import (
    MAP_TYPES,
    POSITION_SCALE,
    SPEED_LIMIT_SCALE,
    SPEED_SCALE,
    FeatureSpec,
)
from riskmap.model_io import INPUT_SPEC, OUTPUT_SPEC, PREDICTOR_FORMAT

OPSET = 18
ONNX_NAME = "predictor.onnx"
WEIGHTS_NAME = "predictor.pt"
DYNAMIC_AXES = {"B": 0, "A": 1, "P": 1}
EXAMPLE_SIZES = {"B": 2, "A": 5, "P": 7}
TOLERANCE = 1e-4


class ExportError(RuntimeError):
    """The export or its checks failed (the output folder is left without a manifest)."""


def sha256_file(path: Path) -> str:
    """Hex sha256 of a file."""
    h = hashlib.sha256()
    with path.open("rb") as f:
        while block := f.read(1 << 20):
            h.update(block)
    return h.hexdigest()


def load_checkpoint(path: Path | str) -> tuple[Predictor, dict[str, Any]]:
    """The eval-mode :class:`Predictor` of a training checkpoint or of an exported
    ``predictor.pt``, and the checkpoint dict."""
    ckpt = torch.load(Path(path), map_location="cpu", weights_only=False)
    model = Predictor(encoder_config_from_dict(ckpt["config"]["model"]))
    model.load_state_dict(ckpt["model"])
    return model.eval(), ckpt


def random_feeds(
    rng: np.random.Generator,
    batch: int,
    agents: int,
    polylines: int,
    spec: FeatureSpec | None = None,
    all_masked: bool = False,
) -> dict[str, np.ndarray]:
    """Random network inputs of plausible ranges (:data:`INPUT_SPEC` layout, numpy).

    Positions N(0, 30 m), speeds N(0, 8 m/s), random history gaps, random valid polylines;
    ``all_masked`` keeps only the ego observed (no agent step, no polyline valid).

    Returns:
        arrays ``ego`` (B, T, 6), ``agents`` (B, A, T, 6), ``map`` (B, P, K, 2), ... .
    """
    spec = spec or FeatureSpec()
    B, A, P, T, K = batch, agents, polylines, spec.history, spec.points

    def states(*lead: int) -> np.ndarray:
        yaw = rng.uniform(-np.pi, np.pi, (*lead, T))
        xy = rng.normal(0.0, 30.0, (*lead, 1, 2)) + np.cumsum(rng.normal(0, 0.5, (*lead, T, 2)), -2)
        v = rng.normal(0.0, 8.0, (*lead, T, 2))
        return np.concatenate(
            (xy, np.cos(yaw)[..., None], np.sin(yaw)[..., None], v), axis=-1
        ).astype(np.float32)

    ego_mask = rng.random((B, T)) > 0.2
    ego_mask[:, -1] = True
    agents_mask = rng.random((B, A, T)) > 0.3
    map_mask = rng.random((B, P)) > 0.2
    if all_masked:
        agents_mask[:] = False
        map_mask[:] = False
    mp = rng.normal(0.0, 40.0, (B, P, 1, 2)) + np.cumsum(rng.normal(0, 2.0, (B, P, K, 2)), -2)
    attr = np.zeros((B, P, 5), np.float32)
    attr[..., 4] = rng.uniform(0, 1.5, (B, P))
    feeds = {
        "ego": states(B),
        "ego_mask": ego_mask,
        "agents": np.where(agents_mask[..., None], states(B, A), 0.0).astype(np.float32),
        "agents_mask": agents_mask,
        "agent_type": rng.integers(0, 4, (B, A)).astype(np.int64),
        "agent_size": rng.uniform(0.5, 12.0, (B, A, 2)).astype(np.float32),
        "map": mp.astype(np.float32),
        "map_mask": map_mask,
        "map_type": rng.integers(0, len(MAP_TYPES), (B, P)).astype(np.int64),
        "map_attr": attr,
    }
    return feeds


def torch_outputs(model: Predictor, feeds: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """Torch eager outputs (:data:`OUTPUT_KEYS`) for numpy feeds."""
    with torch.inference_mode():
        out = model({k: torch.from_numpy(np.asarray(v)) for k, v in feeds.items()})
    return {k: out[k].numpy() for k in OUTPUT_KEYS}


def onnx_outputs(session: Any, feeds: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """onnxruntime outputs (:data:`OUTPUT_KEYS`) for numpy feeds."""
    res = session.run(list(OUTPUT_KEYS), {k: feeds[k] for k in INPUT_KEYS})
    return dict(zip(OUTPUT_KEYS, res, strict=True))


def max_abs_diff(
    a: dict[str, np.ndarray], b: dict[str, np.ndarray], keys: Iterable[str] = OUTPUT_KEYS
) -> float:
    """Largest absolute difference over the outputs ``keys`` (inf where shapes differ or not
    finite)."""
    worst = 0.0
    for k in keys:
        if a[k].shape != b[k].shape or not (np.isfinite(a[k]).all() and np.isfinite(b[k]).all()):
            return float("inf")
        worst = max(worst, float(np.max(np.abs(a[k].astype(np.float64) - b[k]), initial=0.0)))
    return worst


def make_session(path: Path | str, threads: int = 1) -> Any:
    """An onnxruntime CPU session with ``threads`` intra-op threads."""
    import onnxruntime as ort

    opts = ort.SessionOptions()
    opts.intra_op_num_threads = threads
    opts.inter_op_num_threads = 1
    return ort.InferenceSession(str(path), opts, providers=["CPUExecutionProvider"])


def parity_report(
    model: Predictor,
    session: Any,
    contexts: int = 50,
    seed: int = 0,
    real: Iterable[dict[str, np.ndarray]] = (),
) -> dict[str, Any]:
    """onnxruntime vs torch on random feature sets, an all-masked one and real windows.

    Returns:
        ``{"random": {"cases", "max_abs", "agents": [lo, hi], "polylines": [lo, hi]},
        "all_masked": {"max_abs", "finite"}, "real": {"cases", "max_abs"}}``.
    """
    rng = np.random.default_rng(seed)
    worst, sizes = 0.0, []
    for i in range(contexts):
        # the ends of the ranges first, then random sizes
        a = (1, 128)[i] if i < 2 else int(rng.integers(1, 129))
        p = (256, 1)[i] if i < 2 else int(rng.integers(1, 257))
        feeds = random_feeds(rng, 1, a, p)
        worst = max(worst, max_abs_diff(onnx_outputs(session, feeds), torch_outputs(model, feeds)))
        sizes.append((a, p))
    masked = random_feeds(rng, 2, 3, 4, all_masked=True)
    o_m, t_m = onnx_outputs(session, masked), torch_outputs(model, masked)
    real_worst, n_real = 0.0, 0
    for feeds in real:
        real_worst = max(
            real_worst, max_abs_diff(onnx_outputs(session, feeds), torch_outputs(model, feeds))
        )
        n_real += 1
    return {
        "random": {
            "cases": contexts,
            "max_abs": worst,
            "agents": [min(s[0] for s in sizes), max(s[0] for s in sizes)],
            "polylines": [min(s[1] for s in sizes), max(s[1] for s in sizes)],
        },
        "all_masked": {
            "max_abs": max_abs_diff(o_m, t_m),
            "finite": bool(all(np.isfinite(v).all() for v in o_m.values())),
        },
        "real": {"cases": n_real, "max_abs": real_worst},
    }


def export_onnx(model: Predictor, path: Path, spec: FeatureSpec | None = None) -> dict[str, Any]:
    """Export ``model`` to ``path`` (module docstring, steps 2-3); returns the metadata dict."""
    import onnx

    spec = spec or FeatureSpec()
    rng = np.random.default_rng(0)
    ex = random_feeds(rng, EXAMPLE_SIZES["B"], EXAMPLE_SIZES["A"], EXAMPLE_SIZES["P"], spec)
    args = tuple(torch.from_numpy(ex[k]) for k in INPUT_KEYS)
    dims = {name: torch.export.Dim(name) for name in DYNAMIC_AXES}
    dynamic_shapes = {}
    for k in INPUT_KEYS:
        shape = INPUT_SPEC[k][1]
        dynamic_shapes[k] = {i: dims[s] for i, s in enumerate(shape) if s in dims}
    wrapper = OnnxPredictor(model).eval()
    path.parent.mkdir(parents=True, exist_ok=True)
    dynamo_export(wrapper, args, path, dynamic_shapes, INPUT_KEYS, OUTPUT_KEYS)
    proto = onnx.load(str(path))
    onnx.checker.check_model(proto, full_check=True)
    problems = []
    for value in (*proto.graph.input, *proto.graph.output):
        spec_shape = {**INPUT_SPEC, **OUTPUT_SPEC}[value.name][1]
        got = [d.dim_param or d.dim_value for d in value.type.tensor_type.shape.dim]
        for want, have in zip(spec_shape, got, strict=True):
            if want in DYNAMIC_AXES and have != want:
                problems.append(f"{value.name}: axis {want} exported as {have!r}")
    if problems:
        raise ExportError("dynamic axes were fixed by the exporter: " + "; ".join(problems))
    meta = metadata(model, spec)
    del proto.metadata_props[:]
    for key, value in meta.items():
        entry = proto.metadata_props.add()
        entry.key, entry.value = key, json.dumps(value) if not isinstance(value, str) else value
    onnx.save(proto, str(path))
    return meta


def dynamo_export(
    wrapper: torch.nn.Module,
    args: tuple,
    path: Path,
    dynamic_shapes: dict,
    input_names: Iterable[str],
    output_names: Iterable[str],
) -> None:
    """torch's dynamo exporter at ``OPSET``, one file without external data (every graph of a
    model folder is exported through here)."""
    with warnings.catch_warnings():
        # the exporter notes that axis B is named B twice (one Dim shared by every input)
        warnings.filterwarnings("ignore", message=".*axis name.*will not be used")
        torch.onnx.export(
            wrapper,
            args,
            str(path),
            dynamo=True,
            opset_version=OPSET,
            input_names=list(input_names),
            output_names=list(output_names),
            dynamic_shapes=dynamic_shapes,
            external_data=False,
            verbose=False,
        )


def metadata(model: Predictor, spec: FeatureSpec) -> dict[str, Any]:
    """Interface and preprocessing facts of the graph (model metadata and manifest)."""
    return {
        "format": PREDICTOR_FORMAT,
        "opset": OPSET,
        "inputs": {k: {"dtype": d, "shape": list(s)} for k, (d, s) in INPUT_SPEC.items()},
        "outputs": {k: {"dtype": d, "shape": list(s)} for k, (d, s) in OUTPUT_SPEC.items()},
        "feature_spec": dataclasses.asdict(spec),
        "constants": {
            "position_scale_m": POSITION_SCALE,
            "speed_scale_mps": SPEED_SCALE,
            "speed_limit_scale_mps": SPEED_LIMIT_SCALE,
            "size_scale_m": SIZE_SCALE,
            "attention_mask_value": MASK_VALUE,
            "map_types": list(MAP_TYPES),
            "frame": "ego frame at t = 0 (x forward, y left), metres, m/s, radians",
            "dt_s": 0.1,
        },
        "model_config": dataclasses.asdict(model.cfg),
        "parameters": count_parameters(model),
    }


def export_model(
    checkpoint: Path | str,
    out_dir: Path | str,
    *,
    name: str = "riskmap-default",
    version: str = "1",
    evaluation: Path | str | None = None,
    real_feeds: Iterable[dict[str, np.ndarray]] = (),
    contexts: int = 50,
    tolerance: float = TOLERANCE,
) -> dict[str, Any]:
    """Export, check and write the model folder (module docstring); returns the manifest.

    Raises:
        ExportError: parity above ``tolerance``, non-finite all-masked outputs, or fixed axes.
    """
    t0 = time.perf_counter()
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    (out / "manifest.json").unlink(missing_ok=True)  # no stale manifest beside new files
    model, ckpt = load_checkpoint(checkpoint)
    spec = FeatureSpec()
    meta = export_onnx(model, out / ONNX_NAME, spec)
    parity = parity_report(model, make_session(out / ONNX_NAME), contexts, real=real_feeds)
    worst = max(parity["random"]["max_abs"], parity["all_masked"]["max_abs"])
    worst = max(worst, parity["real"]["max_abs"])
    if not parity["all_masked"]["finite"] or not worst <= tolerance:
        raise ExportError(f"parity failed (max abs {worst:.3g} > {tolerance}): {parity}")
    cfg = ckpt.get("config", {})
    torch.save({"model": model.state_dict(), "config": {"model": cfg["model"]}}, out / WEIGHTS_NAME)
    data_manifest = Path(cfg.get("data_root", "")) / "manifest.json"
    training = {
        "checkpoint": str(checkpoint),
        "step": ckpt.get("step"),
        "epoch": ckpt.get("epoch"),
        "val": ckpt.get("val"),
        "config": cfg,
        "data_manifest_sha256": sha256_file(data_manifest) if data_manifest.is_file() else None,
    }
    manifest: dict[str, Any] = {
        "name": name,
        "version": version,
        "created": dt.datetime.now(dt.UTC).replace(microsecond=0).isoformat(),
        "format": PREDICTOR_FORMAT,
        "entry": ONNX_NAME,
        "files": [
            {"path": ONNX_NAME, "sha256": sha256_file(out / ONNX_NAME)},
            {"path": WEIGHTS_NAME, "sha256": sha256_file(out / WEIGHTS_NAME)},
        ],
        "cost": "hand-set (riskmap.cost.default_params): the learned risk heads are not exported",
        **{k: meta[k] for k in ("inputs", "outputs", "feature_spec", "constants", "opset")},
        "model_config": meta["model_config"],
        "parameters": meta["parameters"],
        "training": training,
        "parity": parity,
        "evaluation": json.loads(Path(evaluation).read_text()) if evaluation else None,
        "export_time_s": round(time.perf_counter() - t0, 2),
    }
    (out / "manifest.json").write_text(json.dumps(manifest, indent=2) + "\n")
    return manifest


def selection_agreement(
    model: Predictor, session: Any, contexts: Iterable[Any], num_samples: int = 100
) -> dict[str, Any]:
    """End-to-end parity: plan every context under the onnxruntime and the torch outputs.

    Args:
        contexts: :class:`riskmap.context.DrivingContext` objects (ego frame).

    Returns:
        ``{"contexts", "same_selection" (share of plans selecting the same sample),
        "max_abs" (worst output difference)}``.
    """
    from riskmap.model_io import prediction_from_outputs, predictor_feeds
    from riskmap.planner import plan

    same, total, worst = 0, 0, 0.0
    for ctx in contexts:
        feeds, index = predictor_feeds(ctx)
        o, t = onnx_outputs(session, feeds), torch_outputs(model, feeds)
        worst = max(worst, max_abs_diff(o, t))
        a = plan(ctx, prediction_from_outputs(o, index, ctx), num_samples=num_samples)
        b = plan(ctx, prediction_from_outputs(t, index, ctx), num_samples=num_samples)
        same += a.selected_index == b.selected_index
        total += 1
    return {"contexts": total, "same_selection": same / total if total else None, "max_abs": worst}


def dataset_feeds(
    root: Path | str, split: str = "test", limit: int = 32
) -> list[dict[str, np.ndarray]]:
    """Up to ``limit`` windows of a dataset split (evenly spread) as B = 1 numpy feeds."""
    from model_export.data import WindowDataset

    ds = WindowDataset(Path(root), split, INPUT_KEYS)
    if len(ds) == 0:
        return []
    picks = np.unique(np.linspace(0, len(ds) - 1, min(limit, len(ds))).round().astype(int))
    out = []
    for i in picks.tolist():
        item = ds[i]
        out.append({k: item[k].numpy()[None].astype(INPUT_SPEC[k][0]) for k in INPUT_KEYS})
    return out
