"""A model folder's ``manifest.json`` and the verification of its files' sha256."""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from service.inference.base import ModelLoadError

MANIFEST_NAME = "manifest.json"


@dataclass(frozen=True)
class ManifestFile:
    path: str
    sha256: str


@dataclass(frozen=True)
class Manifest:
    """``manifest.json`` of a model folder.

    ``{"name", "version", "format", "entry": "model.onnx",
    "files": [{"path": "model.onnx", "sha256": "<hex>"}, ...]}`` (``files`` may also be a
    ``{path: sha256}`` object); any other keys are kept as metadata and shown by ``/v1/model``.
    """

    name: str
    version: str
    format: str
    entry: str
    files: tuple[ManifestFile, ...]
    raw: dict[str, Any] = field(default_factory=dict)

    @classmethod
    def load(cls, path: Path) -> Manifest:
        """Parse a manifest; raises :class:`ModelLoadError` naming what is wrong."""
        try:
            raw = json.loads(path.read_text(encoding="utf-8"))
        except (OSError, ValueError) as exc:
            raise ModelLoadError(f"{path}: cannot read the model manifest: {exc}") from None
        if not isinstance(raw, dict):
            raise ModelLoadError(f"{path}: the manifest must be a JSON object")
        files_raw = raw.get("files")
        if isinstance(files_raw, dict):
            files_raw = [{"path": k, "sha256": v} for k, v in files_raw.items()]
        if not isinstance(files_raw, list) or not files_raw:
            raise ModelLoadError(f"{path}: 'files' must list the model's files with their sha256")
        files = []
        for i, item in enumerate(files_raw):
            if not (isinstance(item, dict) and isinstance(item.get("path"), str)):
                raise ModelLoadError(f"{path}: files[{i}] needs a 'path'")
            digest = item.get("sha256")
            if not (isinstance(digest, str) and len(digest) == 64):
                raise ModelLoadError(f"{path}: files[{i}] ({item['path']}) needs a hex 'sha256'")
            files.append(ManifestFile(item["path"], digest.lower()))
        for key in ("name", "version", "format"):
            if not isinstance(raw.get(key), str) or not raw[key]:
                raise ModelLoadError(f"{path}: '{key}' must be a non-empty string")
        entry = raw.get("entry", files[0].path)
        if entry not in {f.path for f in files}:
            raise ModelLoadError(f"{path}: entry {entry!r} is not among the listed files")
        return cls(raw["name"], raw["version"], raw["format"], entry, tuple(files), raw)


def sha256_file(path: Path, chunk: int = 1 << 20) -> str:
    """Hex sha256 of a file's bytes."""
    h = hashlib.sha256()
    with path.open("rb") as f:
        while block := f.read(chunk):
            h.update(block)
    return h.hexdigest()


def verify_files(model_dir: Path, manifest: Manifest) -> dict[str, Path]:
    """Check that every listed file lies inside ``model_dir`` and has its sha256.

    Raises:
        ModelLoadError: a path escaping the folder, a missing file or a sha256 mismatch.
    """
    root = model_dir.resolve()
    out: dict[str, Path] = {}
    for f in manifest.files:
        path = (root / f.path).resolve()
        if not path.is_relative_to(root):
            raise ModelLoadError(f"{model_dir}: manifest path {f.path!r} leaves the model folder")
        if not path.is_file():
            raise ModelLoadError(f"{model_dir}: manifest lists {f.path!r}, which does not exist")
        actual = sha256_file(path)
        if actual != f.sha256:
            raise ModelLoadError(
                f"{model_dir}: sha256 mismatch for {f.path!r}: the manifest says {f.sha256}, "
                f"the file has {actual}; refusing to serve an unverified model"
            )
        out[f.path] = path
    return out
