"""Network inputs from a driving context: the one featurisation used by training and serving.

Everything is in the ego frame at t = 0 (metres, m/s), float32, padded to fixed sizes with
boolean masks. The dataset writer stores exactly these arrays and the service feeds exactly
these arrays to the ONNX encoder, so training and serving cannot drift.

Arrays of one context (shapes with the default :class:`FeatureSpec`):

- ``ego``: (16, 6) [x, y, cos yaw, sin yaw, vx, vy] on the history grid; ``ego_mask`` (16,).
- ``agents``: (A, 16, 6) the same for the A nearest agents; ``agents_mask`` (A, 16);
  ``agent_type`` (A,) int64 codes of ``AGENT_TYPES``; ``agent_size`` (A, 2) [length, width].
- ``map``: (P, 20, 2) polylines resampled to 20 points equally spaced in arc length;
  ``map_mask`` (P,) (a polyline is valid or padding); ``map_type`` (P,) int64 codes of
  ``MAP_TYPES``; ``map_attr`` (P, 5): one-hot light state (red, yellow, green, unknown) for stop
  lines and the speed limit / 20 m/s for route lines.

Map elements are kept nearest first (routes always first) up to P; agents nearest first up to
A. Positions are scaled by nothing: the network normalises them with ``POSITION_SCALE`` and
``SPEED_SCALE`` recorded in the model manifest.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from riskmap.context import DrivingContext
from riskmap.geometry.polyline import resample_polylines
from riskmap.types import NDArrayBool, NDArrayF64

MAP_TYPES: tuple[str, ...] = ("route", "lane", "crosswalk", "stop_line", "obstacle")
POSITION_SCALE = 50.0  # m
SPEED_SCALE = 15.0  # m/s
SPEED_LIMIT_SCALE = 20.0  # m/s


@dataclass(frozen=True)
class FeatureSpec:
    """Padded sizes: agents, map polylines, points per polyline, history steps."""

    max_agents: int = 32
    max_polylines: int = 128
    points: int = 20
    history: int = 16


def _state_features(states: NDArrayF64, mask: NDArrayBool) -> NDArrayF64:
    """(..., 16, 5) [x, y, yaw, vx, vy] -> (..., 16, 6) [x, y, cos, sin, vx, vy], 0 where masked."""
    out = np.stack(
        (
            states[..., 0],
            states[..., 1],
            np.cos(states[..., 2]),
            np.sin(states[..., 2]),
            states[..., 3],
            states[..., 4],
        ),
        axis=-1,
    )
    return np.where(mask[..., None], out, 0.0)


def agent_order(ctx: DrivingContext) -> npt.NDArray[np.intp]:
    """Indices (N,) of the context's agents, nearest to the ego first (last valid position)."""
    if ctx.num_agents == 0:
        return np.zeros(0, dtype=np.int64)
    xy = ctx.agent_current[:, :2]
    dist = np.where(ctx.agent_mask.any(axis=1), np.hypot(xy[:, 0], xy[:, 1]), np.inf)
    return np.argsort(dist, kind="stable")


def featurize(ctx: DrivingContext, spec: FeatureSpec | None = None) -> dict[str, np.ndarray]:
    """The network input arrays of one context (see the module docstring for shapes)."""
    spec = spec or FeatureSpec()
    A, P, K = spec.max_agents, spec.max_polylines, spec.points
    out: dict[str, np.ndarray] = {
        "ego": _state_features(ctx.ego_states, ctx.ego_mask).astype(np.float32),
        "ego_mask": ctx.ego_mask.copy(),
    }
    order = agent_order(ctx)[:A]
    n = len(order)
    agents = np.zeros((A, spec.history, 6), np.float32)
    agents_mask = np.zeros((A, spec.history), bool)
    agents[:n] = _state_features(ctx.agent_states[order], ctx.agent_mask[order])
    agents_mask[:n] = ctx.agent_mask[order]
    agent_type = np.zeros(A, np.int64)
    agent_type[:n] = ctx.agent_types[order]
    agent_size = np.zeros((A, 2), np.float32)
    agent_size[:n] = ctx.agent_sizes[order]
    out.update(
        agents=agents,
        agents_mask=agents_mask,
        agent_type=agent_type,
        agent_size=agent_size,
        agent_index=np.concatenate((order, np.full(A - n, -1))),
    )

    # map polylines: routes first, then the rest nearest first
    items: list[tuple[int, NDArrayF64, NDArrayF64]] = []
    attr_route = np.zeros(5)
    for pts, limit in zip(ctx.route_points, ctx.route_speed_limits, strict=True):
        a = attr_route.copy()
        a[4] = limit / SPEED_LIMIT_SCALE
        items.append((0, pts, a))
    rest: list[tuple[int, NDArrayF64, NDArrayF64]] = []
    for pts in ctx.lanes:
        rest.append((1, pts, np.zeros(5)))
    for pts in ctx.crosswalks:
        rest.append((2, np.vstack((pts, pts[:1])), np.zeros(5)))
    for line, state in zip(ctx.stop_lines, ctx.light_states, strict=True):
        a = np.zeros(5)
        a[int(state)] = 1.0
        rest.append((3, line, a))
    for pts in ctx.obstacles:
        rest.append((4, np.vstack((pts, pts[:1])), np.zeros(5)))
    if rest:
        dist = [float(np.min(np.hypot(p[:, 0], p[:, 1]))) for _, p, _ in rest]
        rest = [rest[i] for i in np.argsort(dist, kind="stable")]
    items = (items + rest)[:P]
    m = len(items)
    map_pts = np.zeros((P, K, 2), np.float32)
    map_mask = np.zeros(P, bool)
    map_type = np.zeros(P, np.int64)
    map_attr = np.zeros((P, 5), np.float32)
    if m:
        map_pts[:m] = resample_polylines([pts for _, pts, _ in items], K)
    for i, (kind, _, attr) in enumerate(items):
        map_type[i], map_attr[i] = kind, attr
    map_mask[:m] = True
    out.update(map=map_pts, map_mask=map_mask, map_type=map_type, map_attr=map_attr)
    return out


def stack_features(items: list[dict[str, np.ndarray]]) -> dict[str, np.ndarray]:
    """Stack per-context feature dicts into a batch (leading axis B)."""
    return {k: np.stack([it[k] for it in items]) for k in items[0]}
