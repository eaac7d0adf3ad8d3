"""``model_export.networks``: shapes, padding invariance, output ranges, NaN safety, ONNX export."""

from __future__ import annotations

import dataclasses
import importlib.util
import time
from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch", reason="torch is not installed (the 'train' extra)")

from model_export.networks import (  # noqa: E402
    INPUT_KEYS,
    OUTPUT_KEYS,
    ContextEncoder,
    EncoderConfig,
    OnnxPredictor,
    Predictor,
    count_parameters,
    encoder_config_from_dict,
    last_observed_state,
)
from riskmap.context import HISTORY_T, DrivingContext  # noqa: E402
from riskmap.features import featurize, stack_features  # noqa: E402
from riskmap.prediction import constant_velocity_from_states  # noqa: E402
from riskmap.synthetic import straight_road  # noqa: E402

SMALL = EncoderConfig(d_model=32, heads=4, layers=2, ffn_dim=32, modes=3, steps=30)


def make_batch(B: int, A: int, P: int, seed: int = 0, T: int = 16, K: int = 20) -> dict:
    """Random feature batch; each context has some padded agents/polylines and left-padded
    agent histories."""
    g = torch.Generator().manual_seed(seed)

    def states(*shape: int) -> torch.Tensor:
        x = torch.randn(*shape, T, 6, generator=g)
        x[..., :2] *= 30.0
        yaw = torch.rand(*shape, T, generator=g) * 6.28
        x[..., 2], x[..., 3] = torch.cos(yaw), torch.sin(yaw)
        x[..., 4:] *= 8.0
        return x

    ego = states(B)
    ego_mask = torch.ones(B, T, dtype=torch.bool)
    ego_mask[0, :3] = False
    agents = states(B, A)
    first = torch.randint(0, T, (B, A), generator=g)  # first observed step
    agents_mask = torch.arange(T)[None, None, :] >= first[..., None]
    agents_mask[:, A // 2 + 1 :] = False  # trailing padded agents
    agents = agents * agents_mask[..., None]
    map_mask = torch.zeros(B, P, dtype=torch.bool)
    map_mask[:, : P // 2 + 1] = True
    pts = torch.cumsum(torch.randn(B, P, K, 2, generator=g), dim=2) * 2.0
    return {
        "ego": ego * ego_mask[..., None],
        "ego_mask": ego_mask,
        "agents": agents,
        "agents_mask": agents_mask,
        "agent_type": torch.randint(0, 4, (B, A), generator=g),
        "agent_size": torch.rand(B, A, 2, generator=g) * 4 + 1,
        "map": pts * map_mask[..., None, None],
        "map_mask": map_mask,
        "map_type": torch.randint(0, 5, (B, P), generator=g),
        "map_attr": torch.rand(B, P, 5, generator=g),
    }


def pad_batch(batch: dict, extra_a: int, extra_p: int) -> dict:
    """Append ``extra_a`` padded agents and ``extra_p`` padded polylines (garbage-free zeros,
    except random-looking type codes)."""
    out = dict(batch)
    for k in ("agents", "agents_mask", "agent_type", "agent_size"):
        x = batch[k]
        pad = torch.zeros((x.shape[0], extra_a, *x.shape[2:]), dtype=x.dtype)
        if k == "agent_type":
            pad += 2
        out[k] = torch.cat((x, pad), dim=1)
    for k in ("map", "map_mask", "map_type", "map_attr"):
        x = batch[k]
        pad = torch.zeros((x.shape[0], extra_p, *x.shape[2:]), dtype=x.dtype)
        if k == "map_type":
            pad += 3
        if k == "map":
            pad += 7.0  # padded polylines with non-zero points must not matter either
        out[k] = torch.cat((x, pad), dim=1)
    return out


@pytest.fixture(scope="module")
def model() -> Predictor:
    torch.manual_seed(0)
    return Predictor(SMALL).eval()


def test_default_size_is_cpu_trainable() -> None:
    n = count_parameters(Predictor())
    assert 5e5 < n < 1.1e6


@pytest.mark.parametrize(("B", "A", "P"), [(1, 1, 1), (1, 4, 9), (3, 7, 5), (3, 32, 128)])
def test_output_shapes(model: Predictor, B: int, A: int, P: int) -> None:
    with torch.no_grad():
        out = model(make_batch(B, A, P))
    M, T, d = SMALL.modes, SMALL.steps, SMALL.d_model
    assert out["mu"].shape == (B, A, M, T, 2)
    assert out["sigma"].shape == (B, A, M, T, 2)
    assert out["rho"].shape == (B, A, M, T)
    assert out["logits"].shape == (B, A, M)
    assert out["probs"].shape == (B, A, M)
    assert out["context"].shape == (B, d)
    torch.testing.assert_close(out["probs"].sum(-1), torch.ones(B, A))
    tokens, ctx, valid = model.encoder(make_batch(B, A, P))
    assert tokens.shape == (B, 1 + A + P, d)
    assert valid[:, 0].all()
    torch.testing.assert_close(ctx, tokens[:, 0])


def test_default_config_on_featurized_contexts() -> None:
    ctxs = [
        DrivingContext.from_request(
            straight_road(agents=[{"x": 20.0, "y": 0.0, "vx": 8.0, "vy": 0.0}])
        ),
        DrivingContext.from_request(
            straight_road(
                lanes=3,
                agents=[
                    {"x": -15.0, "y": 3.5, "vx": 12.0, "vy": 0.0},
                    {"x": 30.0, "y": 7.0, "vx": 5.0, "vy": 0.0},
                ],
                lights=[(40.0, "red")],
            )
        ),
    ]
    feats = stack_features([featurize(c) for c in ctxs])
    batch = {k: torch.from_numpy(v) for k, v in feats.items()}
    model = Predictor().eval()
    with torch.no_grad():
        out = model(batch)
    assert out["mu"].shape == (2, 32, 6, 30, 2)
    assert out["context"].shape == (2, 192)
    assert all(torch.isfinite(v).all() for v in out.values())


def test_mu_is_offset_from_last_observed_position_with_the_last_anchor() -> None:
    batch = make_batch(2, 5, 4, seed=3)
    last = last_observed_state(batch["agents"], batch["agents_mask"])[0][..., :2]
    # reference with plain python loops
    for b in range(2):
        for a in range(5):
            idx = np.flatnonzero(batch["agents_mask"][b, a].numpy())
            want = batch["agents"][b, a, idx[-1], :2] if idx.size else torch.zeros(2)
            torch.testing.assert_close(last[b, a], want)
    model = Predictor(dataclasses.replace(SMALL, anchor="last")).eval()
    for p in model.decoder.traj_head.parameters():
        torch.nn.init.zeros_(p)
    with torch.no_grad():
        mu = model(batch)["mu"]
    torch.testing.assert_close(mu, last[:, :, None, None, :].expand_as(mu))


def test_cv_anchor_starts_at_the_constant_velocity_baseline() -> None:
    """Zero residuals give riskmap's constant-velocity mean (horizon from the last observed
    step, which may be before t = 0); a residual is taken in the agent's heading frame."""
    batch = make_batch(2, 5, 4, seed=4)
    model = Predictor(SMALL).eval()
    assert model.cfg.anchor == "cv"
    for p in model.decoder.traj_head.parameters():
        torch.nn.init.zeros_(p)
    with torch.no_grad():
        mu = model(batch)["mu"]
    for b in range(2):
        for a in range(5):
            idx = np.flatnonzero(batch["agents_mask"][b, a].numpy())
            if not idx.size:
                continue
            st = batch["agents"][b, a, idx[-1]].numpy().astype(np.float64)
            current = np.array([[st[0], st[1], np.arctan2(st[3], st[2]), st[4], st[5]]])
            cv = constant_velocity_from_states(current, HISTORY_T[idx[-1:]], np.array([True]))
            for m in range(3):
                np.testing.assert_allclose(mu[b, a, m].numpy(), cv.mu[0, 0], atol=1e-4)
    # a forward residual of 1 unit moves every step offset_scale metres along the heading
    with torch.no_grad():
        model.decoder.traj_head.bias.view(30, 5)[:, 0] = 1.0
        moved = model(batch)["mu"]
    heading = batch["agents"][:, :, None, None, -1, 2:4]  # (B, A, 1, 1, 2) at t = 0
    at_now = batch["agents_mask"][:, :, -1]  # agents whose last valid step is t = 0
    assert at_now.sum() >= 2
    torch.testing.assert_close(
        (moved - mu)[at_now],
        (heading * SMALL.offset_scale).expand_as(mu)[at_now],
        atol=1e-4,
        rtol=0,
    )


def test_checkpoints_without_anchor_load_as_last() -> None:
    assert encoder_config_from_dict({"d_model": 32, "heads": 4}).anchor == "last"
    assert encoder_config_from_dict({"anchor": "cv"}).anchor == "cv"
    with pytest.raises(ValueError, match="anchor"):
        EncoderConfig(anchor="agent")


def test_padding_does_not_change_real_outputs(model: Predictor) -> None:
    batch = make_batch(3, 6, 5, seed=1)
    padded = pad_batch(batch, extra_a=4, extra_p=9)
    with torch.no_grad():
        a = model(batch)
        b = model(padded)
    for k in ("mu", "sigma", "rho", "logits", "probs"):
        torch.testing.assert_close(b[k][:, :6], a[k], atol=1e-5, rtol=0)
    torch.testing.assert_close(b["context"], a["context"], atol=1e-5, rtol=0)


def test_padding_invariance_fails_if_masks_ignored(model: Predictor) -> None:
    """Sanity check of the test above: marking the padding valid does change the outputs."""
    batch = make_batch(2, 4, 4, seed=2)
    padded = pad_batch(batch, extra_a=0, extra_p=3)
    padded["map_mask"] = torch.ones_like(padded["map_mask"])
    with torch.no_grad():
        a = model(batch)["mu"]
        b = model(padded)["mu"]
    assert (b - a).abs().max() > 1e-4


def test_sigma_positive_rho_bounded_with_extreme_weights() -> None:
    torch.manual_seed(5)
    model = Predictor(SMALL).eval()
    with torch.no_grad():
        for p in model.parameters():
            p.mul_(50.0)
        out = model(make_batch(2, 5, 6, seed=4))
    assert torch.isfinite(out["sigma"]).all() and (out["sigma"] > 0).all()
    assert torch.isfinite(out["rho"]).all() and (out["rho"].abs() < 1).all()
    assert torch.isfinite(out["probs"]).all()


def test_no_nan_when_everything_is_padded(model: Predictor) -> None:
    batch = make_batch(2, 5, 6)
    batch["agents_mask"] = torch.zeros_like(batch["agents_mask"])
    batch["agents"] = torch.zeros_like(batch["agents"])
    batch["map_mask"] = torch.zeros_like(batch["map_mask"])
    batch["ego_mask"][1] = False  # even an ego without history
    model.train()
    out = model(batch)
    model.eval()
    for k, v in out.items():
        assert torch.isfinite(v).all(), k
    out["mu"].sum().backward()
    assert all(p.grad is None or torch.isfinite(p.grad).all() for p in model.parameters())
    model.zero_grad()


def test_encoder_default_heads_six() -> None:
    enc = ContextEncoder(EncoderConfig(heads=6))
    tokens, ctx, _ = enc(make_batch(2, 3, 4))
    assert tokens.shape == (2, 8, 192) and ctx.shape == (2, 192)
    with pytest.raises(ValueError, match="multiple"):
        EncoderConfig(d_model=100, heads=6)


@pytest.mark.slow
@pytest.mark.filterwarnings("ignore::UserWarning", "ignore::FutureWarning")
def test_onnx_export_matches_torch(tmp_path: Path) -> None:
    if importlib.util.find_spec("onnxscript") is None or importlib.util.find_spec("onnx") is None:
        pytest.skip("the dynamo ONNX exporter needs onnx + onnxscript, which are not installed")
    ort = pytest.importorskip("onnxruntime", reason="onnxruntime is not installed")
    t0 = time.perf_counter()
    torch.manual_seed(0)
    model = OnnxPredictor(Predictor(EncoderConfig(d_model=64, heads=4, ffn_dim=64)).eval())
    example = make_batch(2, 5, 7, seed=0)
    B, A, P = (torch.export.Dim(n, min=1, max=1024) for n in ("B", "A", "P"))
    axes = {
        "ego": {0: B},
        "ego_mask": {0: B},
        "agents": {0: B, 1: A},
        "agents_mask": {0: B, 1: A},
        "agent_type": {0: B, 1: A},
        "agent_size": {0: B, 1: A},
        "map": {0: B, 1: P},
        "map_mask": {0: B, 1: P},
        "map_type": {0: B, 1: P},
        "map_attr": {0: B, 1: P},
    }
    path = tmp_path / "predictor.onnx"
    torch.onnx.export(
        model,
        tuple(example[k] for k in INPUT_KEYS),
        str(path),
        dynamo=True,
        opset_version=18,
        external_data=False,
        input_names=list(INPUT_KEYS),
        output_names=list(OUTPUT_KEYS),
        dynamic_shapes=axes,
    )
    sess = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    for sizes, seed in (((3, 9, 11), 1), ((1, 1, 1), 2)):
        batch = make_batch(*sizes, seed=seed)
        got = sess.run(list(OUTPUT_KEYS), {k: batch[k].numpy() for k in INPUT_KEYS})
        with torch.no_grad():
            want = model(*(batch[k] for k in INPUT_KEYS))
        for name, g, w in zip(OUTPUT_KEYS, got, want, strict=True):
            assert g.shape == tuple(w.shape), name
            np.testing.assert_allclose(g, w.numpy(), atol=1e-4, rtol=1e-4, err_msg=name)
    assert time.perf_counter() - t0 < 60
