"""Stage-2 data: lattice samples and their raw measurements for a subset of dataset windows.

``riskmap-train cost-data --config FILE`` (:func:`build_cost_data`). For every split it takes
``windows[split]`` windows that have a stored request and a complete logged future (a seeded
random subset), runs the frozen stage-1 predictor on their stored features (torch, batches of
``chunk``), and has worker processes (:func:`model_export.cost_measure.measure_window`, numpy
only) rebuild each context from its request, sample ``num_samples`` lattice trajectories and
measure them and the demonstration with ``riskmap`` — the code the service runs, so training and
serving cannot drift. It also stores the predictor's context feature (the input of the risk
heads) and the same feature under a perturbed ego history (the behaviour-cloning baseline's
augmentation: ego history positions +- ``perturb_xy_m``, velocities +- ``perturb_v_mps``).

Output ``out_dir/<split>.npz`` (S = the split's largest lattice, padded; ``sample_mask`` marks
real samples) and ``out_dir/manifest.json`` (config, counts, timings, the data manifest's and
predictor's sha256). Keys and shapes: see :data:`SHAPES`.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import multiprocessing as mp
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from model_export.cost_measure import MEAS_KEYS, measure_window
from model_export.data import WindowDataset, collate
from model_export.export import load_checkpoint
from model_export.networks import INPUT_KEYS

SHAPES: dict[str, str] = {
    "index": "(W,) global window index in the split",
    "meas": f"(W, S, 30, 7) float32 {list(MEAS_KEYS)}",
    "sample_mask": "(W, S) bool, a real sample (not padding)",
    "valid": "(W, S) bool, passes feasibility and the hard constraints",
    "xy": "(W, S, 30, 2) sample positions, m",
    "yaw": "(W, S, 30) rad",
    "jerk": "(W, S, 30) m/s^3",
    "v_limit": "(W, S) the sample's route speed limit, m/s",
    "v_target": "(W, S, 30) the hand-set cost's target speed (riskmap.planner.target_speeds), m/s",
    "demo_meas": "(W, 30, 7) the demonstration's measurements",
    "demo_xy": "(W, 30, 2)",
    "demo_yaw": "(W, 30)",
    "demo_speed": "(W, 30) m/s",
    "demo_crosses_red": "(W,) bool",
    "truth_boxes": "(W, Mt, 30, 5) true agent boxes [x, y, yaw, length, width]",
    "truth_valid": "(W, Mt, 30) bool",
    "routes": "(W, R, P, 2) route centrelines resampled",
    "route_mask": "(W, R) bool",
    "ego_size": "(W, 2) [length, width] m",
    "state": "(W, 2) [ego speed, route 0 speed limit] m/s",
    "context": "(W, D) stage-1 context feature",
    "context_perturbed": "(W, D) the same under a perturbed ego history",
}


@dataclass(frozen=True)
class CostDataConfig:
    data_root: str = "data/sumo"
    predictor: str = "models/default/predictor.pt"
    out_dir: str = "data/cost"
    windows: dict[str, int] = field(
        default_factory=lambda: {"train": 8000, "val": 1000, "test": 2000}
    )
    num_samples: int = 100
    processes: int = 2
    chunk: int = 128
    seed: int = 0
    max_truth_agents: int = 48
    route_points: int = 64
    max_routes: int = 4
    perturb_xy_m: float = 0.5
    perturb_v_mps: float = 1.0
    progress: bool = True


def _sha(path: Path) -> str | None:
    if not path.is_file():
        return None
    return hashlib.sha256(path.read_bytes()).hexdigest()


def select_windows(root: Path, split: str, count: int, seed: int) -> np.ndarray:
    """Up to ``count`` sorted global indices with a stored request and a full ego future."""
    from riskmap.dataset import DatasetReader

    reader = DatasetReader(root)
    idx = reader.request_indices(split)
    full = reader.column(split, "ego_future_mask").all(axis=1)
    idx = idx[full[idx]]
    rng = np.random.default_rng([seed, ("train", "val", "test").index(split)])
    if len(idx) > count:
        idx = rng.choice(idx, count, replace=False)
    return np.sort(idx)


def perturb_ego(batch: dict[str, torch.Tensor], cfg: CostDataConfig, gen: torch.Generator) -> dict:
    """A copy of the batch whose ego history (B, T, 6) is shifted and its velocities jittered."""
    out = dict(batch)
    ego = batch["ego"].clone()
    B = ego.shape[0]
    shift = (torch.rand(B, 1, 2, generator=gen) * 2 - 1) * cfg.perturb_xy_m
    ramp = torch.linspace(1.0, 0.0, ego.shape[1])[None, :, None]  # the present stays at 0
    ego[..., 0:2] += shift * ramp
    ego[..., 4:6] += (torch.rand(B, 1, 2, generator=gen) * 2 - 1) * cfg.perturb_v_mps
    out["ego"] = ego * batch["ego_mask"][..., None]
    return out


def build_split(
    cfg: CostDataConfig, split: str, model: torch.nn.Module, pool: Any
) -> dict[str, np.ndarray]:
    """All arrays of :data:`SHAPES` for one split."""
    from tqdm import tqdm

    root = Path(cfg.data_root)
    indices = select_windows(root, split, cfg.windows[split], cfg.seed)
    keys = (*INPUT_KEYS, "agent_index", "ego_future")
    ds = WindowDataset(root, split, keys)
    gen = torch.Generator().manual_seed(cfg.seed)
    rows: list[dict[str, Any]] = []
    contexts, perturbed, futures = [], [], []
    bar = tqdm(total=len(indices), desc=f"cost-data {split}", disable=not cfg.progress)
    for c in range(0, len(indices), cfg.chunk):
        chunk = indices[c : c + cfg.chunk]
        batch = collate(ds.__getitems__(chunk.tolist()))
        with torch.inference_mode():
            out = model(batch)
            ctx_p = model(perturb_ego(batch, cfg, gen))["context"]
        contexts.append(out["context"].numpy())
        perturbed.append(ctx_p.numpy())
        futures.append(batch["ego_future"].numpy())
        jobs = [
            {
                "root": str(root),
                "split": split,
                "index": int(w),
                "outputs": {k: out[k][i].numpy() for k in ("mu", "sigma", "rho", "probs")},
                "agent_index": batch["agent_index"][i].numpy(),
                "ego_future": batch["ego_future"][i].numpy(),
                "num_samples": cfg.num_samples,
                "max_truth_agents": cfg.max_truth_agents,
                "route_points": cfg.route_points,
                "max_routes": cfg.max_routes,
            }
            for i, w in enumerate(chunk.tolist())
        ]
        for r in pool.imap(measure_window, jobs, chunksize=4):
            rows.append(r)
            bar.update(1)
    bar.close()
    S = max(len(r["valid"]) for r in rows)

    def padded(key: str, fill: Any = 0) -> np.ndarray:
        first = rows[0][key]
        arr = np.full((len(rows), S, *first.shape[1:]), fill, dtype=first.dtype)
        for i, r in enumerate(rows):
            arr[i, : len(r[key])] = r[key]
        return arr

    fut = np.concatenate(futures)
    sample_mask = np.zeros((len(rows), S), bool)
    for i, r in enumerate(rows):
        sample_mask[i, : len(r["valid"])] = True
    arrays = {
        "index": np.array([r["index"] for r in rows], np.int64),
        "meas": padded("meas"),
        "sample_mask": sample_mask,
        "valid": padded("valid", False),
        "xy": padded("xy"),
        "yaw": padded("yaw"),
        "jerk": padded("jerk"),
        "v_limit": padded("v_limit"),
        "v_target": padded("v_target"),
        "demo_meas": np.stack([r["demo_meas"] for r in rows]),
        "demo_xy": fut[..., :2].astype(np.float32),
        "demo_yaw": fut[..., 2].astype(np.float32),
        "demo_speed": np.hypot(fut[..., 3], fut[..., 4]).astype(np.float32),
        "demo_crosses_red": np.array([r["demo_crosses_red"] for r in rows]),
        "context": np.concatenate(contexts).astype(np.float32),
        "context_perturbed": np.concatenate(perturbed).astype(np.float32),
    }
    for key in ("truth_boxes", "truth_valid", "routes", "route_mask", "ego_size", "state"):
        arrays[key] = np.stack([r[key] for r in rows])
    if not np.array_equal(arrays["index"], indices):
        raise RuntimeError("windows came back out of order")
    return arrays


def build_cost_data(cfg: CostDataConfig) -> dict[str, Any]:
    """Write every split of the stage-2 data (module docstring); returns the manifest."""
    t0 = time.perf_counter()
    out = Path(cfg.out_dir)
    out.mkdir(parents=True, exist_ok=True)
    torch.set_num_threads(max(1, cfg.processes))
    model, _ = load_checkpoint(cfg.predictor)
    counts: dict[str, Any] = {}
    with mp.get_context("spawn").Pool(cfg.processes) as pool:
        for split in cfg.windows:
            t = time.perf_counter()
            arrays = build_split(cfg, split, model, pool)
            np.savez(out / f"{split}.npz", **arrays)
            m = arrays["sample_mask"]
            counts[split] = {
                "windows": len(arrays["index"]),
                "samples_per_window": int(m.shape[1]),
                "valid_share": float(arrays["valid"][m].mean()),
                "no_valid_sample_share": float((~arrays["valid"].any(axis=1)).mean()),
                "seconds": round(time.perf_counter() - t, 1),
            }
    manifest = {
        "config": dataclasses.asdict(cfg),
        "shapes": SHAPES,
        "meas_keys": list(MEAS_KEYS),
        "splits": counts,
        "data_manifest_sha256": _sha(Path(cfg.data_root) / "manifest.json"),
        "predictor_sha256": _sha(Path(cfg.predictor)),
        "wall_time_s": round(time.perf_counter() - t0, 1),
    }
    (out / "manifest.json").write_text(json.dumps(manifest, indent=2) + "\n")
    return manifest


def load_split(root: Path | str, split: str) -> dict[str, np.ndarray]:
    """The arrays of one split (:data:`SHAPES`)."""
    with np.load(Path(root) / f"{split}.npz") as z:
        return {k: z[k] for k in z.files}
