"""Stage 2: torch cost parity with riskmap, the loss terms, a training step, the data pipeline."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
import torch

from model_export.cost_measure import MEAS_KEYS, measurements_from_array
from model_export.cost_model import (
    HeadConfig,
    LossConfig,
    RiskHeads,
    imitation_losses,
    sample_distance,
    torch_cost,
)
from riskmap.context import DrivingContext
from riskmap.contract import parse_request
from riskmap.cost import default_params, evaluate_cost
from riskmap.lattice import sample_lattice, trajectory_lattice
from riskmap.measurements import measure
from riskmap.model_io import cost_params_from_outputs
from riskmap.prediction import constant_velocity
from riskmap.synthetic import straight_road


def _meas(rng: np.random.Generator, B: int, S: int) -> np.ndarray:
    m = np.empty((B, S, 30, 7))
    m[..., 0] = rng.uniform(0, 3, (B, S, 30))  # d_ref
    m[..., 1] = rng.uniform(-0.5, 3, (B, S, 30))  # d_sdf
    m[..., 2] = rng.uniform(-5, 100, (B, S, 30))  # d_tl
    m[..., 3] = rng.uniform(0, 1, (B, S, 30))  # p_col
    m[..., 4] = rng.normal(0, 2, (B, S, 30))
    m[..., 5] = rng.normal(0, 0.3, (B, S, 30))
    m[..., 6] = rng.uniform(0, 15, (B, S, 30))
    return m


@pytest.mark.parametrize("form", ["risk", "linear"])
@pytest.mark.parametrize("time_varying", [True, False])
def test_torch_cost_equals_the_numpy_cost(form: str, time_varying: bool) -> None:
    rng = np.random.default_rng(0)
    torch.manual_seed(0)
    heads = RiskHeads(HeadConfig(context_dim=8, hidden=16, time_varying=time_varying, form=form))
    for p in heads.parameters():  # move away from the hand-set init
        p.data += 0.3 * torch.randn_like(p)
    ctx = torch.randn(3, 8)
    # [speed, limit, accel, lead gap, lead speed, stop gap, curve speed] (riskmap.situation)
    state = torch.tensor(
        [
            [8.0, 13.9, 0.5, 60.0, 0.0, 60.0, 13.9],
            [0.0, 8.3, 0.0, 7.0, 0.0, 60.0, 8.3],
            [14.0, 13.9, -1.0, 25.0, 12.0, 30.0, 9.0],
        ]
    )
    meas = _meas(rng, 3, 11)
    with torch.no_grad():
        params = heads(ctx, state)
        got = torch_cost(torch.from_numpy(meas), {k: v.double() for k, v in params.items()}, form)
    for b in range(3):
        cp = cost_params_from_outputs({k: v[b].numpy() for k, v in params.items()}, form)
        ref = evaluate_cost(measurements_from_array(meas[b]), cp, np.zeros((11, 1)))
        np.testing.assert_allclose(got["cost"][b].numpy(), ref.cost, rtol=1e-5)
        np.testing.assert_allclose(got["components"][b].numpy(), ref.components, rtol=1e-5)


def test_heads_start_at_the_handset_cost() -> None:
    heads = RiskHeads(HeadConfig(context_dim=8, hidden=16))
    with torch.no_grad():
        state = torch.tensor(
            [[7.0, 13.9, 0.0, 60.0, 0.0, 60.0, 13.9], [3.0, 8.3, 1.0, 9.0, 2.0, 60.0, 8.3]]
        )
        p = heads(torch.randn(2, 8), state)
    d = default_params()
    np.testing.assert_allclose(p["beta"][0, :, 0].numpy(), d.beta, rtol=1e-5)
    np.testing.assert_allclose(p["lam"][1, :, 7].numpy(), d.lam, rtol=1e-5)
    np.testing.assert_allclose(p["w_smooth"][0].numpy(), d.w_smooth, rtol=1e-5)
    assert float(p["w_col"][0, 3]) == pytest.approx(float(d.w_col), rel=1e-5)
    # the speed prior: 7 m/s on a free road, 2 m/s^2 towards the limit, after 0.1 s
    assert float(p["v_bar"][0, 0]) == pytest.approx(7.2, abs=0.01)


def test_cost_params_from_outputs_rejects_broken_heads() -> None:
    good = {"beta": np.ones((3, 30)), "lam": np.zeros((3, 30)), "w_col": np.ones(30),
            "w_smooth": np.ones(2), "w_d": np.ones(1), "v_bar": np.ones(30)}  # fmt: skip
    assert cost_params_from_outputs(good).v_target.shape == (30,)
    with pytest.raises(ValueError, match="beta"):
        cost_params_from_outputs({**good, "beta": np.full((3, 30), np.nan)})
    with pytest.raises(ValueError, match="w_col"):
        cost_params_from_outputs({**good, "w_col": np.ones(29)})


def _batch(seed: int = 0) -> dict[str, torch.Tensor]:
    rng = np.random.default_rng(seed)
    B, S = 6, 20
    xy = np.cumsum(rng.uniform(0, 1.2, (B, S, 30, 2)) * [1.0, 0.05], axis=2)
    return {
        "meas": torch.from_numpy(_meas(rng, B, S)).float(),
        "demo_meas": torch.from_numpy(_meas(rng, B, 1)[:, 0]).float(),
        "xy": torch.from_numpy(xy).float(),
        "demo_xy": torch.from_numpy(xy[:, 3] + rng.normal(0, 0.2, (B, 30, 2))).float(),
        "valid": torch.from_numpy(rng.random((B, S)) > 0.3) | (torch.arange(S) == 3),
        "context": torch.randn(B, 8),
        "state": torch.tensor([[8.0, 13.9, 0.0, 60.0, 0.0, 60.0, 13.9]] * B),
        "demo_speed": torch.full((B, 30), 9.0),
    }


def _losses(heads: RiskHeads, b: dict[str, torch.Tensor], cfg: LossConfig | None = None) -> dict:
    params = heads(b["context"], b["state"])
    cost = torch_cost(b["meas"], params)["cost"]
    demo = torch_cost(b["demo_meas"][:, None], params)["cost"][:, 0]
    dist = sample_distance(b["xy"], b["demo_xy"])
    return imitation_losses(cost, demo, dist, b["valid"], params["v_bar"], b["demo_speed"], cfg)


def test_every_loss_term_is_finite_and_of_the_right_sign() -> None:
    torch.manual_seed(0)
    out = _losses(RiskHeads(HeadConfig(context_dim=8, hidden=16)), _batch())
    for k in ("loss", "demo", "sel", "l2", "con", "v"):
        assert torch.isfinite(out[k]), k
    assert out["demo"] > 0 and out["sel"] > 0 and out["con"] > 0
    assert out["l2"] >= 0 and out["v"] > 0  # v_bar starts at 8 m/s, the demo drives 9
    only_v = _losses(RiskHeads(HeadConfig(context_dim=8, hidden=16)), _batch(),
                     LossConfig(terms=("v",)))  # fmt: skip
    assert float(only_v["loss"].detach()) == pytest.approx(float(only_v["v"].detach()))


def test_training_steps_lower_the_loss_on_a_fixed_batch() -> None:
    torch.manual_seed(0)
    heads = RiskHeads(HeadConfig(context_dim=8, hidden=16))
    b = _batch(1)
    opt = torch.optim.AdamW(heads.parameters(), lr=3e-3)
    first = float(_losses(heads, b)["loss"].detach())
    for _ in range(30):
        loss = _losses(heads, b)["loss"]
        opt.zero_grad()
        loss.backward()
        opt.step()
    assert float(_losses(heads, b)["loss"].detach()) < 0.9 * first


def test_a_sample_measured_as_a_demonstration_matches_its_lattice_measurements() -> None:
    doc = straight_road(agents=[{"x": 25.0, "y": 0.0, "vx": 6.0, "vy": 0.0}])
    ctx = DrivingContext.from_request(parse_request(doc))
    lat = sample_lattice(ctx, 100)
    pred = constant_velocity(ctx)
    m = measure(ctx, lat, pred)
    # a speed profile (a stop's speed has a kink where it halts, which finite differences smear)
    pick = np.flatnonzero(lat.feasible & np.isnan(lat.stop_time) & (lat.v_end > 0.0))
    i = int(pick[len(pick) // 2])
    v = lat.v[i, 1:]
    fut = np.column_stack(
        (lat.xy[i, 1:], lat.yaw[i, 1:], v * np.cos(lat.yaw[i, 1:]), v * np.sin(lat.yaw[i, 1:]))
    )
    dm = measure(ctx, trajectory_lattice(ctx, fut), pred)
    for k in ("d_ref", "d_sdf", "d_tl", "p_col", "speed"):
        np.testing.assert_allclose(getattr(dm, k)[0], getattr(m, k)[i], atol=1e-3, err_msg=k)
    # accelerations come from finite differences of the speeds: close, not equal
    np.testing.assert_allclose(dm.accel[0, 1:-1], m.accel[i, 1:-1], atol=0.05)
    assert MEAS_KEYS[3] == "p_col"


def test_cost_data_training_and_evaluation_end_to_end(root: Path, tmp_path: Path) -> None:
    from model_export.cost_data import CostDataConfig, build_cost_data, load_split
    from model_export.evaluate_planner import evaluate_methods
    from model_export.networks import EncoderConfig, Predictor
    from model_export.train_cost import cost_config_from_dict, train_cost

    torch.manual_seed(0)
    tiny = EncoderConfig(d_model=32, rnn_dim=16, point_dim=16, heads=2, layers=1, ffn_dim=32)
    ckpt = tmp_path / "pred.pt"
    torch.save({"model": Predictor(tiny).state_dict(), "config": {"model": tiny.__dict__}}, ckpt)
    cfg = CostDataConfig(data_root=str(root), predictor=str(ckpt), out_dir=str(tmp_path / "c"),
                         windows={"train": 12, "val": 6}, processes=1, chunk=8,
                         progress=False)  # fmt: skip
    manifest = build_cost_data(cfg)
    assert manifest["splits"]["train"]["windows"] == 12
    data = load_split(tmp_path / "c", "train")
    S = data["meas"].shape[1]
    assert data["meas"].shape == (12, S, 30, 7) and data["context"].shape == (12, 32)
    assert np.isfinite(data["meas"][data["sample_mask"]]).all()
    assert np.isfinite(data["demo_meas"]).all() and data["valid"].any()
    summary = train_cost(cost_config_from_dict({
        "data_root": str(tmp_path / "c"), "out_dir": str(tmp_path / "run"), "epochs": 2,
        "progress": False, "head": {"context_dim": 32},
    }))  # fmt: skip
    assert np.isfinite(summary["best_val_ade"]) and (tmp_path / "run" / "best.pt").exists()
    res = evaluate_methods(str(tmp_path / "c"), "val", {
        "constant_velocity": ("constant_velocity", None), "handset": ("handset", None),
        "riskmap": ("riskmap", str(tmp_path / "run" / "best.pt")),
    })  # fmt: skip
    # constant-speed traffic along straight lanes: every planner stays close to the demo
    for name, m in res.items():
        assert m["windows"] == 6 and np.isfinite(m["ade"]), name
    assert res["constant_velocity"]["ade"] < 0.5


def test_heads_read_every_state_feature_and_old_checkpoints_keep_two() -> None:
    """The situation features reach the heads (a free road and a red line 8 m ahead give other
    target speeds), and a checkpoint saved before them loads as [speed, speed limit]."""
    import dataclasses

    from model_export.train_cost import load_heads_checkpoint
    from riskmap.situation import LEGACY_HEAD_STATE

    torch.manual_seed(0)
    heads = RiskHeads(HeadConfig(context_dim=8, hidden=16))
    for p in heads.parameters():
        p.data += 0.3 * torch.randn_like(p)
    ctx = torch.randn(1, 8).repeat(2, 1)
    free = [3.0, 13.9, 0.0, 60.0, 0.0, 60.0, 13.9]
    red = [3.0, 13.9, 0.0, 60.0, 0.0, 8.0, 13.9]
    with torch.no_grad():
        v = heads(ctx, torch.tensor([free, red]))["v_bar"]
    assert not torch.allclose(v[0], v[1])
    with pytest.raises(ValueError, match="speed"):
        HeadConfig(state_features=("speed_limit", "speed"))
    old = RiskHeads(HeadConfig(context_dim=8, hidden=16, state_features=LEGACY_HEAD_STATE))
    cfg = dataclasses.asdict(old.cfg)
    del cfg["state_features"]  # what a checkpoint of before the features holds
    import tempfile
    from pathlib import Path

    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "old.pt"
        torch.save({"heads": old.state_dict(), "head_config": cfg}, path)
        loaded, _ = load_heads_checkpoint(path)
    assert loaded.cfg.state_features == LEGACY_HEAD_STATE
    assert loaded(torch.randn(2, 8), torch.tensor([[5.0, 13.9]] * 2))["v_bar"].shape == (2, 30)


def test_the_speed_prior_moves_towards_what_the_road_allows() -> None:
    """v_bar at initialisation (or as the prior itself): from standstill on a free road it
    rises at 2 m/s^2 towards the limit; 10 m before a red line at 8 m/s it falls to the speed a
    3 m/s^2 stop 2 m short allows, sqrt(2 * 3 * 8); the speed-term weight
    never drops below its floor."""
    torch.manual_seed(0)
    heads = RiskHeads(HeadConfig(context_dim=8, hidden=16, learn_v_bar=False, w_d_floor=0.15))
    for p in heads.parameters():
        p.data += 0.5 * torch.randn_like(p)  # trained-like; v_bar must not depend on it
    free = [0.0, 13.9, 0.0, 60.0, 0.0, 60.0, 13.9]
    red = [8.0, 13.9, 0.0, 60.0, 0.0, 10.0, 13.9]
    with torch.no_grad():
        out = heads(torch.randn(2, 8), torch.tensor([free, red]))
    v = out["v_bar"]
    assert float(v[0, -1]) == pytest.approx(6.0, abs=0.01)  # 2 m/s^2 for 3 s
    assert float(v[0, 9]) == pytest.approx(2.0 + math.log1p(math.exp(-2.0)), abs=1e-3)
    assert float(v[1, -1]) == pytest.approx(math.sqrt(48.0), abs=0.01)
    assert torch.all(out["w_d"] >= 0.15)
