"""ONNX export of the stage-2 risk heads: named batch axis, parity, the manifest, and a service
that plans with the learned cost of the exported folder."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import onnx
import pytest
import torch

from model_export.cost_model import HeadConfig, RiskHeads
from model_export.export import export_model, torch_outputs
from model_export.export_heads import (
    HEADS_NAME,
    HEADS_WEIGHTS,
    export_heads,
    heads_parity,
    torch_head_outputs,
)
from model_export.networks import EncoderConfig, Predictor
from riskmap.context import DrivingContext
from riskmap.contract import parse_request
from riskmap.cost import default_params
from riskmap.model_io import cost_params_from_outputs, predictor_feeds, risk_head_state
from riskmap.situation import HEAD_STATE_FEATURES
from riskmap.synthetic import straight_road

TINY = EncoderConfig(d_model=32, rnn_dim=16, point_dim=16, heads=2, layers=1, ffn_dim=32)


def _trained_like_heads(seed: int, dim: int = 32) -> RiskHeads:
    """Heads moved away from their hand-set initialisation (so the context matters)."""
    torch.manual_seed(seed)
    heads = RiskHeads(HeadConfig(context_dim=dim, hidden=16)).eval()
    with torch.no_grad():
        for p in heads.parameters():
            p.add_(0.05 * torch.randn_like(p))
    return heads


def _save_heads(heads: RiskHeads, path: Path) -> Path:
    import dataclasses

    torch.save(
        {"heads": heads.state_dict(), "head_config": dataclasses.asdict(heads.cfg), "epoch": 1},
        path,
    )
    return path


@pytest.fixture(scope="module")
def folder(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Predictor, RiskHeads]:
    torch.manual_seed(0)
    model = Predictor(TINY).eval()
    tmp = tmp_path_factory.mktemp("heads")
    ckpt = tmp / "best.pt"
    torch.save({"model": model.state_dict(), "config": {"model": TINY.__dict__}}, ckpt)
    export_model(ckpt, tmp / "model", contexts=3)
    heads = _trained_like_heads(0)
    export_heads(_save_heads(heads, tmp / "cost.pt"), tmp / "model", contexts=20)
    return tmp / "model", model, heads


def _ctx() -> DrivingContext:
    cars = [{"x": 20.0, "y": 0.0, "vx": 8.0, "vy": 0.0}, {"x": 40.0, "y": 3.5, "vx": 0.0}]
    return DrivingContext.from_request(parse_request(straight_road(agents=cars)))


def test_heads_graph_has_a_named_batch_axis_and_the_manifest_lists_it(folder: tuple) -> None:
    path, _, _ = folder
    proto = onnx.load(str(path / HEADS_NAME))
    onnx.checker.check_model(proto)
    dims = {
        v.name: [d.dim_param or d.dim_value for d in v.type.tensor_type.shape.dim]
        for v in (*proto.graph.input, *proto.graph.output)
    }
    assert dims["context"] == ["B", 32] and dims["state"] == ["B", len(HEAD_STATE_FEATURES)]
    assert dims["beta"] == ["B", 3, 30] and dims["w_d"] == ["B"]
    manifest = json.loads((path / "manifest.json").read_text())
    listed = {f["path"] for f in manifest["files"]}
    assert {HEADS_NAME, HEADS_WEIGHTS, "predictor.onnx"} <= listed
    assert manifest["risk_heads"]["entry"] == HEADS_NAME
    assert manifest["risk_heads"]["state_features"] == list(HEAD_STATE_FEATURES)
    assert manifest["risk_heads"]["parity"]["random"]["max_abs"] <= 1e-4


def test_parity_report_catches_different_heads(folder: tuple) -> None:
    from model_export.export import make_session

    path, _, heads = folder
    session = make_session(path / HEADS_NAME)
    assert heads_parity(heads, session, contexts=5)["random"]["max_abs"] <= 1e-4
    other = _trained_like_heads(1)
    assert heads_parity(other, session, contexts=5)["random"]["max_abs"] > 1e-3


def test_service_plans_with_the_exported_learned_cost(folder: tuple) -> None:
    from service.inference import load_model
    from service.settings import Settings

    path, model, heads = folder
    served = load_model(Settings(model_dir=path))
    assert served.describe()["cost"]["learned"] is True
    ctx = _ctx()
    inference = served.infer(ctx)
    assert inference.params is not None
    feeds, _ = predictor_feeds(ctx)
    context = torch_outputs(model, feeds)["context"]
    expect = cost_params_from_outputs(torch_head_outputs(heads, context, risk_head_state(ctx)))
    np.testing.assert_allclose(inference.params.beta, expect.beta, rtol=1e-4, atol=1e-5)
    np.testing.assert_allclose(inference.params.v_target, expect.v_target, rtol=1e-4, atol=1e-5)
    assert not np.allclose(inference.params.beta, default_params().beta[:, None])


def test_heads_of_another_width_are_refused_and_the_manifest_is_kept(
    folder: tuple, tmp_path: Path
) -> None:
    from model_export.export import ExportError

    path, _, _ = folder
    copy = tmp_path / "m"
    shutil.copytree(path, copy)
    before = (copy / "manifest.json").read_text()
    wide = _save_heads(_trained_like_heads(2, dim=48), tmp_path / "wide.pt")
    with pytest.raises(ExportError, match="48-d context"):
        export_heads(wide, copy, contexts=2)
    assert (copy / "manifest.json").read_text() == before


def test_a_tampered_heads_file_stops_the_service(folder: tuple, tmp_path: Path) -> None:
    from service.inference import ModelLoadError, load_model
    from service.settings import Settings

    path, _, _ = folder
    bad = tmp_path / "bad"
    shutil.copytree(path, bad)
    data = bytearray((bad / HEADS_NAME).read_bytes())
    data[len(data) // 2] ^= 0x01
    (bad / HEADS_NAME).write_bytes(bytes(data))
    with pytest.raises(ModelLoadError, match="sha256 mismatch"):
        load_model(Settings(model_dir=bad))


def test_state_features_that_disagree_with_the_graph_stop_the_service(
    folder: tuple, tmp_path: Path
) -> None:
    """A manifest naming two state features for heads that take seven (a hand-edited or
    mixed-up folder) is refused at load, not served with a wrong state."""
    from service.inference import ModelLoadError, load_model
    from service.settings import Settings

    path, _, _ = folder
    bad = tmp_path / "mixed"
    shutil.copytree(path, bad)
    manifest = json.loads((bad / "manifest.json").read_text())
    del manifest["risk_heads"]["state_features"]  # reads as the old [speed, speed limit]
    (bad / "manifest.json").write_text(json.dumps(manifest))
    with pytest.raises(ModelLoadError, match="state of 7"):
        load_model(Settings(model_dir=bad))
