"""Learned models: verified ONNX sessions and the adapter of their manifest's format.

The formats this service runs are an explicit mapping (:data:`ADAPTERS`, the built-in
``riskmap-predictor-v1`` of :mod:`service.inference.adapters`); :func:`register_adapter` adds one.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

from riskmap.context import DrivingContext
from riskmap.cost import default_params
from riskmap.model_io import PREDICTOR_FORMAT
from service.inference.adapters import predictor_adapter
from service.inference.base import Inference, InferFn, ModelLoadError, describe_params
from service.inference.manifest import Manifest, verify_files

AdapterFactory = Callable[[dict[str, Any], Manifest], InferFn]
ADAPTERS: dict[str, AdapterFactory] = {PREDICTOR_FORMAT: predictor_adapter}


def register_adapter(format_name: str, factory: AdapterFactory) -> None:
    """Teach the runtime a model format: ``factory(sessions, manifest) -> infer(ctx)``.

    ``sessions`` maps each listed ``.onnx`` path to its ``onnxruntime.InferenceSession``; the
    returned function builds the inputs from the context and turns the outputs into an
    :class:`Inference` (prediction in the ego frame, cost parameters or None for hand-set).
    """
    ADAPTERS[format_name] = factory


class OnnxModel:
    """A learned model: verified ONNX sessions plus the adapter of its manifest's format."""

    kind = "onnx"

    def __init__(self, model_dir: Path, manifest: Manifest, threads: int) -> None:
        paths = verify_files(model_dir, manifest)
        factory = ADAPTERS.get(manifest.format)
        if factory is None:
            known = ", ".join(sorted(ADAPTERS)) or "none yet"
            raise ModelLoadError(
                f"{model_dir}: model format {manifest.format!r} has no adapter in this service "
                f"(known: {known}); refusing to start rather than plan with a model it cannot run"
            )
        import onnxruntime as ort  # only where a learned model is configured

        opts = predictor_session_options(ort, threads)
        try:
            self.sessions = {
                name: ort.InferenceSession(str(p), opts, providers=["CPUExecutionProvider"])
                for name, p in paths.items()
                if name.endswith(".onnx")
            }
        except Exception as exc:  # onnxruntime raises its own exception types
            raise ModelLoadError(f"{model_dir}: onnxruntime cannot load the model: {exc}") from exc
        self.model_dir = model_dir
        self.manifest = manifest
        self.threads = threads
        self._infer = factory(self.sessions, manifest)
        entry_sha = next(f.sha256 for f in manifest.files if f.path == manifest.entry)
        self._ref = {"name": manifest.name, "version": manifest.version, "sha256": entry_sha}

    @property
    def ref(self) -> dict[str, str]:
        return dict(self._ref)

    def infer(self, ctx: DrivingContext) -> Inference:
        return self._infer(ctx)

    def describe(self) -> dict[str, Any]:
        return {
            **self.ref,
            "kind": self.kind,
            "format": self.manifest.format,
            "predictor": f"onnx ({self.manifest.entry})",
            "cost": self._describe_cost(),
            "note": (
                "learned predictor loaded from the manifest (every file's sha256 verified); "
                + (
                    "learned cost: the risk heads give the parameters per request"
                    if self.manifest.raw.get("risk_heads")
                    else "the cost is the hand-set one (the folder has no risk heads)"
                )
            ),
            "model_dir": str(self.model_dir),
            "threads": self.threads,
            "manifest": self.manifest.raw,
        }

    def _describe_cost(self) -> dict[str, Any]:
        heads = self.manifest.raw.get("risk_heads")
        if not heads:
            return {"learned": False, **describe_params(default_params())}
        features = heads.get("state_features", ["speed", "speed_limit"])
        return {
            "learned": True,
            "entry": heads.get("entry"),
            "form": heads.get("form"),
            "time_varying": (heads.get("head_config") or {}).get("time_varying"),
            "parameters": f"per request, from the context feature and {features}",
        }

    def close(self) -> None:
        self.sessions.clear()


def predictor_session_options(ort: Any, threads: int) -> Any:
    """onnxruntime session options of the model's graphs: every graph optimisation, one
    sequential stream, ``threads`` intra-op threads (one per worker by default), the memory
    arena and memory patterns on (buffers reused across runs). ``bench/session_options.py``
    compares the alternatives on the AV2 frames (``docs/results.md``): none ran measurably
    faster, and a second thread ran slower on the shared 2 cores."""
    opts = ort.SessionOptions()
    opts.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    opts.intra_op_num_threads = threads
    opts.inter_op_num_threads = 1
    opts.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    opts.enable_cpu_mem_arena = True
    opts.enable_mem_pattern = True
    return opts
