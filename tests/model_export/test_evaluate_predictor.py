"""The stage-1 evaluation: metrics on the tiny constant-speed dataset and the command's files."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from model_export.eval_cli import main as eval_main
from model_export.evaluate_predictor import (
    DatasetSpec,
    batch_sums,
    evaluate_split,
    last_states,
)
from model_export.networks import EncoderConfig, Predictor
from model_export.train_predictor import config_from_dict

TINY = EncoderConfig(d_model=32, rnn_dim=16, point_dim=16, heads=2, layers=1, ffn_dim=32)


def test_dataset_spec_parsing() -> None:
    assert DatasetSpec.parse("av2=data/real/av2") == DatasetSpec("av2", Path("data/real/av2"))
    assert DatasetSpec.parse("s=data/sumo:val").split == "val"
    with pytest.raises(ValueError, match="NAME=DIR"):
        DatasetSpec.parse("data/sumo")


def test_last_states_takes_the_last_valid_row() -> None:
    agents = torch.zeros(1, 2, 16, 6)
    agents[0, 0, :, 0] = torch.arange(16.0)  # x = step index
    agents[0, 0, :, 2] = 1.0  # cos: yaw 0
    agents[0, 0, :, 4] = 5.0
    mask = torch.zeros(1, 2, 16, dtype=torch.bool)
    mask[0, 0, :12] = True  # the last 4 steps are missing
    current, tau, has = last_states(agents, mask)
    assert current[0, 0, 0] == 11.0 and current[0, 0, 3] == 5.0
    assert tau[0, 0] == pytest.approx(-0.4)
    assert has.tolist() == [[True, False]]


def test_perfect_prediction_scores_zero_error_and_full_coverage() -> None:
    target = torch.cumsum(torch.ones(1, 1, 30, 2), dim=2)
    fmask = torch.ones(1, 1, 30, dtype=torch.bool)
    hmask = torch.ones(1, 1, 16, dtype=torch.bool)
    pred = {
        "mu": target[:, :, None].repeat(1, 1, 2, 1, 1),
        "sigma": torch.full((1, 1, 2, 30, 2), 0.5),
        "rho": torch.zeros(1, 1, 2, 30),
        "probs": torch.tensor([[[0.5, 0.5]]]),
    }
    pred["mu"][:, :, 1] += 10.0  # the second mode is far off
    s = batch_sums(pred, target, fmask, hmask, 2.0)
    assert s["agents"] == 1 and s["min_ade"] == pytest.approx(0.0, abs=1e-5)
    assert s["coverage_2sigma"] == 30 and s["miss_rate"] == 0
    # mixture NLL per point of a 0.5-sigma Gaussian hit at its mean, plus log(2)/30 for p = 0.5
    expect = np.log(2 * np.pi * 0.25) + np.log(2) / 30
    assert s["nll"] == pytest.approx(expect, rel=1e-6)


def test_constant_velocity_is_near_exact_on_constant_speed_traffic(root: Path) -> None:
    torch.manual_seed(0)
    model = Predictor(TINY).eval()
    from model_export.evaluate_predictor import constant_velocity_batch

    res = evaluate_split(
        {"net": model, "cv": constant_velocity_batch}, DatasetSpec("tiny", root, "val"),
        batch_size=8, progress=False,
    )  # fmt: skip
    cv, net = res["cv"], res["net"]
    assert cv["agents"] > 0 and cv["agents"] == net["agents"]
    assert cv["min_ade"] < 0.05 and cv["miss_rate"] == 0.0
    assert cv["coverage_2sigma"] > 0.99
    assert net["min_ade"] > 10 * cv["min_ade"]  # an untrained network is far off
    assert all(np.isfinite(v) for m in res.values() for v in m.values())


def test_eval_command_writes_json_and_csv(root: Path, tmp_path: Path) -> None:
    torch.manual_seed(0)
    model = Predictor(TINY)
    cfg = config_from_dict({"data_root": str(root), "model": TINY.__dict__})
    ckpt = tmp_path / "best.pt"
    torch.save({"model": model.state_dict(), "config": cfg.to_dict(), "step": 0}, ckpt)
    out = tmp_path / "eval"
    rc = eval_main(
        ["predictor", "--checkpoint", str(ckpt), "--data", f"tiny={root}:val",
         "--out", str(out), "--no-progress"]
    )  # fmt: skip
    assert rc == 0
    doc = json.loads((out / "predictor_eval.json").read_text())
    assert set(doc["datasets"]["tiny"]["metrics"]) == {"riskmap", "constant_velocity"}
    rows = (out / "predictor_eval.csv").read_text().splitlines()
    assert rows[0].startswith("dataset,split,predictor") and len(rows) == 3
    assert eval_main(["predictor", "--checkpoint", str(ckpt), "--data", f"x={tmp_path}"]) == 2
