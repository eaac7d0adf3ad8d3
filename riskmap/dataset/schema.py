"""The dataset's schema: names, versions, array dtypes and shapes, the window configuration,
the split rule of SUMO networks and the float16 storage of the features."""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, cast

import numpy as np

from riskmap.features import FeatureSpec
from riskmap.scene import Scene

SCHEMA = "riskmap-dataset"
SCHEMA_VERSION = 1
SPLITS: tuple[str, ...] = ("train", "val", "test")
DEFAULT_SHARD_SIZE = 8192
DEFAULT_REQUEST_EVERY: dict[str, int] = {"train": 10, "val": 1, "test": 1}
F16_MAX = 65504.0
RED_LIGHT_AHEAD_M = 40.0
RED_LIGHT_TOUCH_M = 0.5  # a route point this close to a stop line means the route crosses it
OBSTACLE_NEAR_M = 30.0
LANE_CHANGE_M = 1.75
LANE_CROP_M = 150.0  # m: lanes kept around the ego by crop_scene (when provably exact)
ROUTE_AHEAD_S = 3.0  # s: extract_request's default route_ahead_s
ROUTE_MARGIN_M = 30.0  # m: extract_request's default route_margin_m
SUMO_SPLIT_RULE = "SUMO network seed s: train if s % 10 < 8, val if s % 10 == 8, test if 9"

FEATURE_DTYPES: dict[str, np.dtype[Any]] = {
    "ego": np.dtype(np.float16),
    "ego_mask": np.dtype(np.bool_),
    "agents": np.dtype(np.float16),
    "agents_mask": np.dtype(np.bool_),
    "agent_type": np.dtype(np.int8),
    "agent_size": np.dtype(np.float16),
    "agent_index": np.dtype(np.int16),
    "map": np.dtype(np.float16),
    "map_mask": np.dtype(np.bool_),
    "map_type": np.dtype(np.int8),
    "map_attr": np.dtype(np.float16),
}
TARGET_DTYPES: dict[str, np.dtype[Any]] = {
    "agent_future": np.dtype(np.float32),
    "agent_future_mask": np.dtype(np.bool_),
    "ego_future": np.dtype(np.float32),
    "ego_future_mask": np.dtype(np.bool_),
}
META_DTYPES: dict[str, np.dtype[Any]] = {
    "source_id": np.dtype(np.int32),
    "frame": np.dtype(np.int32),
    "ego_track": np.dtype(np.int32),
    "window": np.dtype(np.int32),
    "ego_speed": np.dtype(np.float32),
    "ego_accel": np.dtype(np.float32),
    "num_agents": np.dtype(np.int16),
    "red_light_ahead": np.dtype(np.bool_),
    "obstacle_near": np.dtype(np.bool_),
    "lane_change": np.dtype(np.bool_),
}
ARRAY_DTYPES: dict[str, np.dtype[Any]] = {**FEATURE_DTYPES, **TARGET_DTYPES, **META_DTYPES}
FLOAT_FEATURES: tuple[str, ...] = tuple(k for k, d in FEATURE_DTYPES.items() if d.kind == "f")

RetargetFn = Callable[[Scene, int], Scene]


class DatasetError(ValueError):
    """A dataset directory is missing, incomplete or of another schema; the message says why."""


# ---------------------------------------------------------------------------------------------
# Configuration and shapes
# ---------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class WindowConfig:
    """How windows are cut from scenes and featurised.

    Attributes:
        spec: the padded feature sizes (``spec.history`` history frames per window).
        horizon: future frames of the targets (30 = 3 s at 10 Hz).
        stride: windows at frames k with ``k % stride == 0``.
        radius: m around the ego for the request's agents and map (``extract_request``).
        truth_radius: m; stored truths keep the agents whose future comes this close to the
            ego's position at t = 0.
    """

    spec: FeatureSpec = field(default_factory=FeatureSpec)
    horizon: int = 30
    stride: int = 5
    radius: float = 80.0
    truth_radius: float = 100.0

    def __post_init__(self) -> None:
        if self.stride < 1 or self.horizon < 1 or self.spec.history < 1:
            raise ValueError(f"stride, horizon and history must be >= 1: {self}")

    def as_dict(self) -> dict[str, Any]:
        return {
            "spec": dataclasses.asdict(self.spec),
            "history": self.spec.history,
            "horizon": self.horizon,
            "stride": self.stride,
            "radius_m": self.radius,
            "truth_radius_m": self.truth_radius,
        }


def array_shapes(cfg: WindowConfig) -> dict[str, tuple[int, ...]]:
    """Per-window shape of every stored array (without the leading window axis)."""
    s = cfg.spec
    A, H, F, P, K = s.max_agents, s.history, cfg.horizon, s.max_polylines, s.points
    shapes: dict[str, tuple[int, ...]] = {
        "ego": (H, 6),
        "ego_mask": (H,),
        "agents": (A, H, 6),
        "agents_mask": (A, H),
        "agent_type": (A,),
        "agent_size": (A, 2),
        "agent_index": (A,),
        "map": (P, K, 2),
        "map_mask": (P,),
        "map_type": (P,),
        "map_attr": (P, 5),
        "agent_future": (A, F, 2),
        "agent_future_mask": (A, F),
        "ego_future": (F, 5),
        "ego_future_mask": (F,),
    }
    shapes.update({k: () for k in META_DTYPES})
    return shapes


def sumo_split(seed: int) -> str:
    """The split of SUMO network ``seed``: train if seed % 10 < 8, val if 8, test if 9."""
    r = seed % 10
    return "train" if r < 8 else ("val" if r == 8 else "test")


def _to_f16(a: np.ndarray) -> np.ndarray:
    return cast(np.ndarray, np.clip(a, -F16_MAX, F16_MAX).astype(np.float16))


def store_features(features: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """``featurize`` output cast to the storage dtypes (float16 values clipped to +-65504)."""
    if set(features) != set(FEATURE_DTYPES):
        raise DatasetError(
            f"featurize() keys {sorted(features)} differ from the dataset schema "
            f"{sorted(FEATURE_DTYPES)}: bump SCHEMA_VERSION and update riskmap.dataset"
        )
    out = {}
    for key, dtype in FEATURE_DTYPES.items():
        a = features[key]
        out[key] = _to_f16(a) if dtype == np.float16 else a.astype(dtype)
    return out
