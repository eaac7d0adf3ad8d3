"""BC-Vec (model_export/bc_vec.py): route features, shapes, the anchored output, training, the
checkpoint's interface points (load_bc, evaluate_planner's "bc", riskmap-train bc)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from model_export.bc_vec import (
    BCVec,
    BCVecConfig,
    BCVecTrainConfig,
    fit,
    model_inputs,
    route_ahead,
    wta_losses,
)

T = np.arange(1, 31) * 0.1


def _arrays(n: int, d: int = 16, seed: int = 0) -> dict[str, np.ndarray]:
    """Synthetic windows: straight routes along +x (a second one 3.5 m left on odd windows), the
    ego at speed v0 that speeds up or slows down at 1 m/s^2 by the sign of context[0] (the
    measured acceleration says 0)."""
    rng = np.random.default_rng(seed)
    ctx = rng.normal(size=(n, d)).astype(np.float32)
    v0 = rng.uniform(0.0, 12.0, n)
    state = np.zeros((n, 7), np.float32)
    state[:, 0], state[:, 1], state[:, 3], state[:, 5], state[:, 6] = v0, 13.9, 60, 60, 13.9
    routes = np.zeros((n, 4, 64, 2), np.float32)
    routes[..., 0] = np.linspace(-10.0, 60.0, 64)
    routes[:, 1, :, 1] = 3.5
    mask = np.zeros((n, 4), bool)
    mask[:, 0] = True
    mask[1::2, 1] = True
    acc = np.sign(ctx[:, :1])
    x = np.maximum(v0[:, None] * T + 0.5 * acc * T**2, 0.0)
    demo = np.stack((x, np.zeros_like(x)), -1).astype(np.float32)
    return {"context": ctx, "context_perturbed": ctx + 0.01, "state": state, "routes": routes,
            "route_mask": mask, "demo_xy": demo}  # fmt: skip


def test_route_ahead_resamples_from_the_nearest_point_and_flags_the_end() -> None:
    routes = np.zeros((1, 2, 64, 2))
    routes[..., 0] = np.linspace(-10.0, 40.0, 64)
    routes[0, 1, :, 1] = 3.5
    pts, inside = route_ahead(routes, np.array([[True, False]]), points=24, step_m=2.5)
    assert pts.shape == (1, 2, 24, 2) and inside.shape == (1, 2, 24)
    np.testing.assert_allclose(pts[0, 0, :, 0], 2.5 * np.arange(24), atol=1e-5)  # extended
    np.testing.assert_allclose(pts[0, 0, :, 1], 0.0, atol=1e-6)
    assert inside[0, 0, :17].all() and not inside[0, 0, 17:].any()  # the line ends at 40 m
    assert not inside[0, 1].any() and (pts[0, 1] == 0).all()  # padded route


def test_forward_shapes_and_the_untrained_model_is_the_constant_acceleration_plan() -> None:
    torch.manual_seed(0)
    cfg = BCVecConfig(context_dim=16, modes=4, hidden=32, route_dim=16)
    model = BCVec(cfg).eval()
    a = _arrays(5)
    a["state"][:, 2] = 0.5
    x = model_inputs(a, cfg)
    out = model(**x)
    assert out["xy"].shape == (5, 4, 30, 2) and out["logits"].shape == (5, 4)
    assert out["coef"].shape == (5, 4, 2, 4)
    v0 = torch.from_numpy(a["state"][:, 0])
    prior = v0[:, None] * torch.from_numpy(T).float() + 0.25 * torch.from_numpy(T).float() ** 2
    # the head starts near zero: every mode is the constant-acceleration extrapolation
    assert (out["xy"][..., 0] - prior[:, None]).abs().max() < 0.5
    assert out["xy"][..., 1].abs().max() < 0.5
    loss = wta_losses(out, torch.from_numpy(a["demo_xy"]), 0.5)
    assert loss["ade_top"].shape == (5,) and torch.isfinite(loss["loss"])
    assert (loss["ade_min"] <= loss["ade_top"] + 1e-6).all()


def test_two_epochs_on_a_tiny_slice_reduce_the_loss() -> None:
    data = _arrays(96)
    cfg = BCVecTrainConfig(epochs=2, batch_size=16, lr=3e-3, warmup_epochs=0, progress=False,
                           model=BCVecConfig(hidden=64, route_dim=16, modes=3))  # fmt: skip
    model, rows = fit(cfg, data, data)
    assert [r["epoch"] for r in rows] == [0, 1, 2]
    assert rows[-1]["val_loss"] < rows[0]["val_loss"]
    assert rows[-1]["val_min_ade"] < rows[0]["val_min_ade"]
    assert model.cfg.context_dim == 16 and not model.training


def test_checkpoint_loads_through_load_bc_and_plans_the_top_mode(tmp_path: Path) -> None:
    from model_export.evaluate_planner import plans
    from model_export.train_cli import main
    from model_export.train_cost import BCPlanner, load_bc

    for split, seed in (("train", 0), ("val", 1)):
        np.savez(tmp_path / f"{split}.npz", **_arrays(40, seed=seed))
    cfg = tmp_path / "bc.json"
    cfg.write_text(json.dumps({"batch_size": 16, "model": {"hidden": 32, "route_dim": 16}}))
    out = tmp_path / "run"
    args = ["bc", "--config", str(cfg), "--data", str(tmp_path), "--out", str(out)]
    assert main([*args, "--epochs", "2", "--no-progress"]) == 0
    for name in ("bc.pt", "metrics.csv", "metrics.json", "summary.json", "curves.png"):
        assert (out / name).exists(), name
    assert len(json.loads((out / "metrics.json").read_text())) == 3
    model = load_bc(out / "bc.pt")
    assert isinstance(model, BCVec)
    data = _arrays(7, seed=2)
    p = plans("bc", data, str(out / "bc.pt"))
    assert p["xy"].shape == (7, 30, 2) and p["yaw"].shape == (7, 30) and p["accel"] is None
    with torch.no_grad():
        o = model(**model_inputs(data, model.cfg))
    top = o["logits"].argmax(-1)
    np.testing.assert_allclose(p["xy"], o["xy"][torch.arange(7), top].numpy(), atol=1e-5)
    # the tables' entry point trains the same model (its figure is not written there)
    from model_export.train_cost import train_bc

    conf = {**json.loads(cfg.read_text()), "figure": str(tmp_path / "fig.png")}
    summary = train_bc(str(tmp_path), str(tmp_path / "run2"), epochs=1, config=conf)
    assert np.isfinite(summary["best_val_ade"]) and not (tmp_path / "fig.png").exists()
    assert isinstance(load_bc(tmp_path / "run2" / "bc.pt"), BCVec)
    # a checkpoint of the old MLP still loads
    torch.save({"model": BCPlanner(16).state_dict()}, tmp_path / "old.pt")
    assert isinstance(load_bc(tmp_path / "old.pt"), BCPlanner)
    assert plans("bc", data, str(tmp_path / "old.pt"))["xy"].shape == (7, 30, 2)


def test_config_rejects_unknown_keys_and_a_state_without_speed() -> None:
    from model_export.bc_vec import bc_config_from_dict

    cfg = json.loads(Path("model_export/configs/bc_vec.json").read_text())
    assert bc_config_from_dict(cfg).model.modes >= 2
    with pytest.raises(ValueError, match="unknown"):
        bc_config_from_dict({"epoch": 3})
    with pytest.raises(ValueError, match="speed"):
        BCVecConfig(state_features=("accel", "speed_limit"))
    # without the acceleration the untrained plan is constant velocity
    cfg2 = BCVecConfig(context_dim=16, state_features=("speed", "speed_limit"), use_routes=False)
    a = _arrays(3)
    a["state"][:, 2] = 2.0
    with torch.no_grad():
        xy = BCVec(cfg2).eval()(**model_inputs(a, cfg2))["xy"]
    cv = torch.from_numpy(a["state"][:, :1] * T[None]).float()
    assert (xy[..., 0] - cv[:, None]).abs().max() < 0.5
