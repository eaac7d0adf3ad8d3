"""The committed default model (models/default): verified files, parity with its torch weights."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import onnx
import pytest

from model_export.export import (
    ONNX_NAME,
    WEIGHTS_NAME,
    load_checkpoint,
    make_session,
    max_abs_diff,
    onnx_outputs,
    random_feeds,
    selection_agreement,
    torch_outputs,
)
from riskmap.model_io import (
    INPUT_SPEC,
    OUTPUT_SPEC,
    PREDICTOR_FORMAT,
)
from service.inference import Manifest, verify_files

ROOT = Path(__file__).resolve().parents[2]
FOLDER = ROOT / "models" / "default"


@pytest.fixture(scope="module")
def default_model() -> tuple:
    if not (FOLDER / "manifest.json").is_file():
        pytest.fail(f"{FOLDER} has no manifest.json: the default model must be committed")
    manifest = Manifest.load(FOLDER / "manifest.json")
    model, _ = load_checkpoint(FOLDER / WEIGHTS_NAME)
    return manifest, model, make_session(FOLDER / ONNX_NAME)


def test_default_model_files_verify_and_fit_the_budget(default_model: tuple) -> None:
    manifest, _, session = default_model
    files = verify_files(FOLDER, manifest)
    assert sum(p.stat().st_size for p in files.values()) <= 20 * 2**20
    assert manifest.format == PREDICTOR_FORMAT
    raw = manifest.raw
    assert raw["training"]["data_manifest_sha256"] and raw["evaluation"]
    assert [i.name for i in session.get_inputs()] == list(INPUT_SPEC)
    assert [o.name for o in session.get_outputs()] == list(OUTPUT_SPEC)
    meta = {p.key: p.value for p in onnx.load(str(FOLDER / ONNX_NAME)).metadata_props}
    assert json.loads(meta["inputs"]) == raw["inputs"]


def test_default_model_parity_on_random_and_all_masked_contexts(default_model: tuple) -> None:
    _, model, session = default_model
    rng = np.random.default_rng(11)
    for agents, polylines in ((1, 1), (128, 256), (32, 128), (5, 40)):
        feeds = random_feeds(rng, 1, agents, polylines)
        assert max_abs_diff(onnx_outputs(session, feeds), torch_outputs(model, feeds)) <= 1e-4
    masked = onnx_outputs(session, random_feeds(rng, 1, 3, 3, all_masked=True))
    assert all(np.isfinite(v).all() for v in masked.values())


def test_default_model_plans_like_torch_on_real_av2_frames(
    default_model: tuple, av2_contexts: list
) -> None:
    _, model, session = default_model
    report = selection_agreement(model, session, av2_contexts)
    assert report["contexts"] == len(av2_contexts) > 10
    assert report["max_abs"] <= 1e-4 and report["same_selection"] >= 0.99


def test_default_model_plans_with_the_hand_set_cost_and_says_why(default_model: tuple) -> None:
    """The default folder holds the learned predictor only: retrained risk heads failed the
    closed-loop goals of issue 18 (docs/model.md) and are withheld, and the manifest says so."""
    manifest, _, _ = default_model
    assert "risk_heads" not in manifest.raw
    assert not any(f.path.startswith("risk_heads") for f in manifest.files)
    assert manifest.raw["cost"].startswith("hand-set") and "docs/model.md" in manifest.raw["cost"]
