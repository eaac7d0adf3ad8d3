"""Statistics of a dataset's splits (what the manifest records)."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

from riskmap.dataset.reader import (
    DatasetReader,
)
from riskmap.dataset.schema import (
    SPLITS,
)


# ---------------------------------------------------------------------------------------------
# Statistics
# ---------------------------------------------------------------------------------------------
def _percentiles(x: np.ndarray, qs: Sequence[float]) -> dict[str, float]:
    if x.size == 0:
        return {}
    out = {"mean": round(float(x.mean()), 4)}
    vals = np.percentile(x.astype(np.float64), qs)
    out.update({f"p{q:g}": round(float(v), 4) for q, v in zip(qs, vals, strict=True)})
    out["max"] = round(float(x.max()), 4)
    return out


def split_statistics(arrays: dict[str, np.ndarray]) -> dict[str, Any]:
    """Statistics of a set of windows from their meta arrays (each (N,))."""
    n = int(arrays["frame"].shape[0])
    if n == 0:
        return {"windows": 0}
    return {
        "windows": n,
        "ego_speed_mps": _percentiles(arrays["ego_speed"], (5, 25, 50, 75, 95)),
        "ego_accel_mps2": _percentiles(arrays["ego_accel"], (1, 5, 25, 50, 75, 95, 99)),
        "agents_per_window": _percentiles(arrays["num_agents"], (5, 25, 50, 75, 95)),
        "share_red_light_ahead_40m": round(float(arrays["red_light_ahead"].mean()), 4),
        "share_static_obstacle_30m": round(float(arrays["obstacle_near"].mean()), 4),
        "share_lane_change": round(float(arrays["lane_change"].mean()), 4),
        "share_stationary_lt_0p5mps": round(float((arrays["ego_speed"] < 0.5).mean()), 4),
    }


STAT_KEYS = (
    "frame",
    "ego_speed",
    "ego_accel",
    "num_agents",
    "red_light_ahead",
    "obstacle_near",
    "lane_change",
)


def compute_statistics(reader: DatasetReader) -> dict[str, Any]:
    """Per split and overall statistics of a dataset (see :func:`split_statistics`)."""
    per: dict[str, dict[str, np.ndarray]] = {}
    for split in SPLITS:
        per[split] = {k: reader.column(split, k) for k in STAT_KEYS}
    out = {s: split_statistics(per[s]) for s in SPLITS}
    out["all"] = split_statistics(
        {k: np.concatenate([per[s][k] for s in SPLITS]) for k in STAT_KEYS}
    )
    return out
