"""Model loading apart from HTTP: the base types (:mod:`.base`), the manifest and its
verification (:mod:`.manifest`), the hand-set model (:mod:`.handset`), the ONNX model and its
format adapters (:mod:`.onnx`, :mod:`.adapters`), and :func:`load_model`, which picks one as the
settings say. The service fails closed: the learned model of ``settings.model_dir`` unless the
hand-set one is asked for by name (``RISKMAP_MODEL=handset``).
"""

from __future__ import annotations

from service.inference.base import (
    Inference,
    InferFn,
    ModelLoadError,
    PlanningModel,
    describe_params,
)
from service.inference.handset import HandsetModel
from service.inference.manifest import (
    MANIFEST_NAME,
    Manifest,
    ManifestFile,
    sha256_file,
    verify_files,
)
from service.inference.onnx import ADAPTERS, OnnxModel, predictor_session_options, register_adapter
from service.settings import Settings

__all__ = [
    "ADAPTERS",
    "MANIFEST_NAME",
    "HandsetModel",
    "InferFn",
    "Inference",
    "Manifest",
    "ManifestFile",
    "ModelLoadError",
    "OnnxModel",
    "PlanningModel",
    "describe_params",
    "load_model",
    "predictor_session_options",
    "register_adapter",
    "sha256_file",
    "verify_files",
]


def load_model(settings: Settings) -> PlanningModel:
    """The model the settings name: the hand-set one where ``settings.model`` is ``handset``,
    else the learned model of ``settings.model_dir``.

    Raises:
        ModelLoadError: the folder or its manifest is missing or unreadable, or it cannot be
            served as it is (the service fails closed rather than plan with another model).
    """
    if settings.model == "handset":
        return HandsetModel(settings.model_dir, "RISKMAP_MODEL=handset")
    model_dir = settings.model_dir
    hint = (
        "point RISKMAP_MODEL_DIR at a model folder, or set RISKMAP_MODEL=handset to plan with "
        "the hand-set cost and the constant-velocity predictor"
    )
    if not model_dir.is_dir():
        raise ModelLoadError(f"model folder {model_dir} does not exist or is no folder: {hint}")
    manifest_path = model_dir / MANIFEST_NAME
    if not manifest_path.is_file():
        raise ModelLoadError(f"model folder {model_dir} has no {MANIFEST_NAME}: {hint}")
    return OnnxModel(model_dir, Manifest.load(manifest_path), settings.threads)
