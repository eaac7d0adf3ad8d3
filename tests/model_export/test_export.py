"""ONNX export: named dynamic axes, parity with torch, the manifest, and plans that agree."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import onnx
import pytest
import torch

from model_export.export import (
    ONNX_NAME,
    WEIGHTS_NAME,
    ExportError,
    export_model,
    make_session,
    max_abs_diff,
    onnx_outputs,
    parity_report,
    random_feeds,
    selection_agreement,
    torch_outputs,
)
from model_export.networks import EncoderConfig, Predictor
from riskmap.context import DrivingContext
from riskmap.contract import parse_request
from riskmap.model_io import PREDICTOR_FORMAT, prediction_from_outputs, predictor_feeds

TINY = EncoderConfig(d_model=32, rnn_dim=16, point_dim=16, heads=2, layers=1, ffn_dim=32)


@pytest.fixture(scope="module")
def exported(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Predictor]:
    """A tiny random predictor exported through the real command path."""
    torch.manual_seed(0)
    model = Predictor(TINY).eval()
    tmp = tmp_path_factory.mktemp("export")
    ckpt = tmp / "best.pt"
    torch.save({"model": model.state_dict(), "config": {"model": TINY.__dict__}, "step": 3}, ckpt)
    export_model(ckpt, tmp / "model", contexts=50)
    return tmp / "model", model


def test_export_names_the_dynamic_axes_and_passes_the_checker(exported: tuple) -> None:
    folder, _ = exported
    proto = onnx.load(str(folder / ONNX_NAME))
    onnx.checker.check_model(proto)
    dims = {
        v.name: [d.dim_param or d.dim_value for d in v.type.tensor_type.shape.dim]
        for v in (*proto.graph.input, *proto.graph.output)
    }
    assert dims["agents"] == ["B", "A", 16, 6]
    assert dims["map"] == ["B", "P", 20, 2]
    assert dims["mu"] == ["B", "A", 6, 30, 2]
    meta = {p.key: p.value for p in proto.metadata_props}
    assert meta["format"] == PREDICTOR_FORMAT
    assert json.loads(meta["constants"])["position_scale_m"] == 50.0
    assert not list(folder.glob("*.data"))  # one file, no external data


def test_manifest_lists_every_file_with_its_sha256(exported: tuple) -> None:
    from service.inference import Manifest, verify_files

    folder, _ = exported
    manifest = Manifest.load(folder / "manifest.json")
    assert manifest.format == PREDICTOR_FORMAT and manifest.entry == ONNX_NAME
    assert {f.path for f in manifest.files} == {ONNX_NAME, WEIGHTS_NAME}
    assert set(verify_files(folder, manifest)) == {ONNX_NAME, WEIGHTS_NAME}
    raw = manifest.raw
    assert raw["inputs"]["agents"]["shape"] == ["B", "A", "T", 6]
    assert raw["parity"]["random"]["cases"] == 50
    assert raw["parity"]["random"]["agents"] == [1, 128]
    assert raw["parity"]["random"]["polylines"] == [1, 256]
    assert raw["parity"]["random"]["max_abs"] <= 1e-4
    assert raw["parity"]["all_masked"]["finite"]


def test_parity_on_random_contexts_of_many_sizes(exported: tuple) -> None:
    folder, model = exported
    session = make_session(folder / ONNX_NAME)
    rng = np.random.default_rng(7)
    for a, p in ((1, 1), (128, 256), (37, 3), (2, 200)):
        feeds = random_feeds(rng, 1, a, p)
        assert max_abs_diff(onnx_outputs(session, feeds), torch_outputs(model, feeds)) <= 1e-4
    masked = random_feeds(rng, 1, 4, 5, all_masked=True)
    out = onnx_outputs(session, masked)
    assert all(np.isfinite(v).all() for v in out.values())
    assert (out["sigma"] > 0).all() and (np.abs(out["rho"]) < 1).all()


def test_parity_check_catches_a_different_model(exported: tuple) -> None:
    folder, _ = exported
    torch.manual_seed(1)
    other = Predictor(TINY).eval()
    report = parity_report(other, make_session(folder / ONNX_NAME), contexts=2)
    assert report["random"]["max_abs"] > 1e-3


def test_export_refuses_when_parity_fails(tmp_path: Path) -> None:
    torch.manual_seed(0)
    model = Predictor(TINY).eval()
    ckpt = tmp_path / "best.pt"
    torch.save({"model": model.state_dict(), "config": {"model": TINY.__dict__}}, ckpt)
    with pytest.raises(ExportError, match="parity"):
        export_model(ckpt, tmp_path / "m", contexts=2, tolerance=-1.0)
    assert not (tmp_path / "m" / "manifest.json").exists()


def test_real_av2_frames_parity_and_same_selected_sample(
    exported: tuple, av2_contexts: list
) -> None:
    folder, model = exported
    session = make_session(folder / ONNX_NAME)
    report = selection_agreement(model, session, av2_contexts)
    assert report["contexts"] == len(av2_contexts) > 10
    assert report["max_abs"] <= 1e-4 and report["same_selection"] >= 0.99


def test_the_service_runs_the_exported_folder_and_refuses_a_tampered_one(
    exported: tuple, tmp_path: Path
) -> None:
    import shutil

    from riskmap.synthetic import straight_road
    from service.inference import ModelLoadError, load_model
    from service.settings import Settings

    folder, model = exported
    served = load_model(Settings(model_dir=folder))
    assert served.kind == "onnx" and served.describe()["format"] == PREDICTOR_FORMAT
    cars = [
        {"x": 20.0, "y": 0.0, "vx": 8.0, "vy": 0.0},
        {"x": -15.0, "y": 3.5, "vx": 12.0, "vy": 0.0},
    ]
    cars.append({"x": 40.0, "y": 3.5, "vx": 0.0, "vy": 0.0})
    ctx = DrivingContext.from_request(parse_request(straight_road(agents=cars)))
    inference = served.infer(ctx)
    feeds, index = predictor_feeds(ctx)
    expect = prediction_from_outputs(torch_outputs(model, feeds), index, ctx)
    assert inference.prediction.mu.shape == (3, 6, 30, 2)
    np.testing.assert_allclose(inference.prediction.mu, expect.mu, atol=1e-4)
    assert served.infer(ctx).prediction.mu.tobytes() == inference.prediction.mu.tobytes()

    bad = tmp_path / "bad"
    shutil.copytree(folder, bad)
    data = bytearray((bad / WEIGHTS_NAME).read_bytes())
    data[-1] ^= 0xFF
    (bad / WEIGHTS_NAME).write_bytes(bytes(data))
    with pytest.raises(ModelLoadError, match="sha256 mismatch"):
        load_model(Settings(model_dir=bad))
