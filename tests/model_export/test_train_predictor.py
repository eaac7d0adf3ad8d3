"""``model_export.train_predictor`` / ``riskmap-train predictor``: a tiny synthetic dataset.

A small model trains a few steps on a fixed synthetic dataset (vehicles at constant speed on
two lanes): the files appear and the loss falls; a run stopped by ``--max-steps`` and resumed
reproduces the uninterrupted run's losses; bad configs are clear errors; a two-process
``torchrun`` run completes.
"""

from __future__ import annotations

import csv
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch", reason="torch is not installed (the 'train' extra)")
pytest.importorskip("matplotlib", reason="matplotlib is not installed (the 'train' extra)")
pytest.importorskip("tqdm", reason="tqdm is not installed (the 'train' extra)")

from model_export.train_cli import main as cli_main  # noqa: E402
from model_export.train_predictor import (  # noqa: E402
    ConfigError,
    config_from_dict,
    load_config,
    train,
)

REPO = Path(__file__).resolve().parents[2]
SMALL_MODEL = {"d_model": 32, "heads": 2, "layers": 1, "ffn_dim": 32, "type_dim": 4}


def _cfg_dict(root: Path, out: Path, **kw: object) -> dict[str, object]:
    base: dict[str, object] = {
        "data_root": str(root),
        "out_dir": str(out),
        "batch_size": 16,
        "lr": 3e-3,
        "warmup_steps": 0,
        "epochs": 2,
        "steps_per_epoch": 6,
        "val_batch_size": 32,
        "log_every": 1,
        "num_threads": 1,
        "progress": False,
        "seed": 3,
        "model": SMALL_MODEL,
    }
    base.update(kw)
    return base


def _train_rows(out: Path) -> dict[int, float]:
    with (out / "metrics.csv").open(newline="") as f:
        return {int(r["step"]): float(r["loss"]) for r in csv.DictReader(f) if r["kind"] == "train"}


@pytest.fixture(scope="module")
def reference(root: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """An uninterrupted 12-step run (2 epochs x 6 steps)."""
    out = tmp_path_factory.mktemp("ref")
    train(config_from_dict(_cfg_dict(root, out)))
    return out


def test_tiny_run_writes_its_files_and_the_loss_falls(reference: Path) -> None:
    for name in ("metrics.csv", "last.pt", "best.pt", "curves.png", "summary.json"):
        assert (reference / name).is_file(), name
    assert (reference / "curves.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    with (reference / "metrics.csv").open(newline="") as f:
        rows = list(csv.DictReader(f))
    assert [r["step"] for r in rows if r["kind"] == "val"] == ["6", "12"]
    losses = _train_rows(reference)
    assert sorted(losses) == list(range(1, 13))
    first, last = (
        np.mean([losses[s] for s in (1, 2, 3)]),
        np.mean([losses[s] for s in (10, 11, 12)]),
    )
    # the CV-anchored decoder starts near the baseline, so 12 tiny steps cut the loss by ~30 %
    # (the old ego-frame offsets started far off and fell faster from there)
    assert last < 0.85 * first, (first, last)
    summary = json.loads((reference / "summary.json").read_text())
    assert summary["steps"] == 12 and summary["steps_per_epoch"] == 6
    fv = summary["final_val"]
    assert fv["val_agents"] > 0
    for key in ("val_loss", "val_nll", "val_min_ade", "val_min_fde", "val_miss_rate"):
        assert np.isfinite(fv[key]), key
    assert 0.0 <= fv["val_miss_rate"] <= 1.0
    ckpt = torch.load(reference / "last.pt", map_location="cpu", weights_only=False)
    assert ckpt["step"] == 12 and ckpt["epoch"] == 1
    assert {"model", "optimizer", "config", "rng", "best_min_ade"} <= set(ckpt)
    best = torch.load(reference / "best.pt", map_location="cpu", weights_only=False)
    assert best["val"]["val_min_ade"] == pytest.approx(summary["best_min_ade"])


def test_resume_continues_exactly(root: Path, reference: Path, tmp_path: Path) -> None:
    cfg = _cfg_dict(root, tmp_path)
    train(config_from_dict({**cfg, "max_steps": 4}))  # stops mid-epoch 0
    ckpt = torch.load(tmp_path / "last.pt", map_location="cpu", weights_only=False)
    assert ckpt["step"] == 4
    assert all(int(s["step"]) == 4 for s in ckpt["optimizer"]["state"].values())
    summary = train(config_from_dict(cfg), resume=True)
    assert summary["steps"] == 12 and summary["steps_this_run"] == 8
    ref, got = _train_rows(reference), _train_rows(tmp_path)
    assert sorted(got) == list(range(1, 13))
    for s in range(1, 13):
        assert got[s] == pytest.approx(ref[s], rel=1e-4, abs=1e-4), s
    a = torch.load(reference / "last.pt", map_location="cpu", weights_only=False)["model"]
    b = torch.load(tmp_path / "last.pt", map_location="cpu", weights_only=False)["model"]
    for k in a:
        torch.testing.assert_close(a[k], b[k], rtol=1e-4, atol=1e-5)


def test_bad_configs_are_clear_errors(root: Path, tmp_path: Path) -> None:
    good = _cfg_dict(root, tmp_path)
    with pytest.raises(ConfigError, match=r"unknown key.*'learning_rate'"):
        config_from_dict({**good, "learning_rate": 1e-3})
    with pytest.raises(ConfigError, match=r"batch_size: expected int, got str"):
        config_from_dict({**good, "batch_size": "128"})
    with pytest.raises(ConfigError, match=r"progress: expected bool"):
        config_from_dict({**good, "progress": 1})
    with pytest.raises(ConfigError, match=r"model: unknown key.*'width'"):
        config_from_dict({**good, "model": {"width": 3}})
    with pytest.raises(ConfigError, match=r"model.d_model: expected int, got float"):
        config_from_dict({**good, "model": {"d_model": 32.0}})
    with pytest.raises(ConfigError, match=r"multiple of heads"):
        config_from_dict({**good, "model": {"d_model": 30, "heads": 4}})
    with pytest.raises(ConfigError, match=r"epochs must be >= 1"):
        config_from_dict({**good, "epochs": 0})
    path = tmp_path / "bad.json"
    path.write_text(json.dumps({**good, "bogus": 1}))
    assert cli_main(["predictor", "--config", str(path)]) == 2
    path.write_text("{not json")
    with pytest.raises(ConfigError, match="not valid JSON"):
        load_config(path)


def test_default_config_is_valid() -> None:
    cfg = load_config(REPO / "model_export" / "configs" / "predictor.json")
    assert cfg.batch_size == 128 and cfg.out_dir == "runs/predictor"


def test_torchrun_two_processes(root: Path, tmp_path: Path) -> None:
    if shutil.which("torchrun") is None and not (Path(sys.executable).parent / "torchrun").exists():
        pytest.skip("torchrun is unavailable")
    cfg_path = tmp_path / "cfg.json"
    out = tmp_path / "run"
    cfg_path.write_text(json.dumps(_cfg_dict(root, out, epochs=1, steps_per_epoch=3)))
    env = {**os.environ, "OMP_NUM_THREADS": "1", "GLOO_SOCKET_IFNAME": "lo"}
    env["PYTHONPATH"] = os.pathsep.join([str(REPO), env.get("PYTHONPATH", "")])
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node=2"]
    cmd += ["-m", "model_export.train_cli", "predictor", "--config", str(cfg_path)]
    proc = subprocess.run(cmd, cwd=REPO, env=env, capture_output=True, text=True, timeout=150)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    summary = json.loads((out / "summary.json").read_text())
    assert summary["world_size"] == 2 and summary["steps"] == 3
    assert summary["final_val"]["val_agents"] > 0
    assert (out / "last.pt").is_file() and (out / "curves.png").is_file()
