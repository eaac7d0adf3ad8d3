"""Synthetic plan-v1 requests: straight multi-lane roads with agents, obstacles and lights.

Used by the tests, the benchmarks and the examples; every scene can be placed anywhere in a map
frame (``origin``, ``heading``) so that frame invariance can be checked with city-sized
coordinates.
"""

from __future__ import annotations

from typing import Any, Required, TypedDict, cast

import numpy as np

LANE_WIDTH = 3.5


class SyntheticAgent(TypedDict, total=False):
    """An agent of :func:`straight_road`: road frame, at t = 0 (m, m/s, rad); x and y required."""

    id: str
    type: str
    x: Required[float]
    y: Required[float]
    vx: float
    vy: float
    yaw: float
    length: float
    width: float


def _to_map(pts: np.ndarray, origin: tuple[float, float], heading: float) -> list[list[float]]:
    c, s = np.cos(heading), np.sin(heading)
    x = origin[0] + c * pts[..., 0] - s * pts[..., 1]
    y = origin[1] + s * pts[..., 0] + c * pts[..., 1]
    return cast(list[list[float]], np.stack((x, y), axis=-1).tolist())


def _rows(
    x0: float,
    y0: float,
    yaw: float,
    vx: float,
    vy: float,
    steps: int,
    origin: tuple[float, float],
    heading: float,
) -> list[list[float]]:
    """Constant-velocity history rows ending at (x0, y0) at t = 0, in road coordinates."""
    t = np.round(np.arange(-(steps - 1), 1) * 0.1, 10)
    xy = np.stack((x0 + vx * t, y0 + vy * t), axis=-1)
    mxy = np.asarray(_to_map(xy, origin, heading))
    c, s = np.cos(heading), np.sin(heading)
    mvx, mvy = c * vx - s * vy, s * vx + c * vy
    return [
        [float(ti), float(px), float(py), float(yaw + heading), float(mvx), float(mvy)]
        for ti, (px, py) in zip(t, mxy, strict=True)
    ]


def straight_road(
    *,
    lanes: int = 2,
    ego_lane: int = 0,
    ego_speed: float = 10.0,
    speed_limit: float = 13.9,
    length: float = 200.0,
    agents: list[SyntheticAgent] | None = None,
    obstacles: list[tuple[float, float, float, float]] | None = None,
    lights: list[tuple[float, str]] | None = None,
    origin: tuple[float, float] = (0.0, 0.0),
    heading: float = 0.0,
    num_samples: int = 400,
    history: int = 16,
    options: dict[str, Any] | None = None,
) -> dict[str, Any]:
    """A plan-v1 request on a straight road along +x (road frame), lanes to the left (+y).

    Lane i's centreline is y = i * LANE_WIDTH from x = -50 to ``length``. The ego drives in
    ``ego_lane`` at ``ego_speed`` and is at x = 0 at t = 0. The route lists the ego lane first,
    then its neighbours.

    Args:
        agents: dicts with keys x, y, vx, vy (road frame, at t = 0), optional length, width, type.
        obstacles: (x, y, length, width) axis-aligned boxes (parked cars).
        lights: (x, state) stop lines across all lanes at x.
        origin, heading: where the road frame lies in the map frame.
    """
    ys = np.arange(lanes) * LANE_WIDTH
    xs = np.linspace(-50.0, length, 51)
    order = [ego_lane] + [i for i in (ego_lane - 1, ego_lane + 1) if 0 <= i < lanes]
    route = [
        {
            "id": f"lane{i}",
            "centerline": _to_map(np.stack((xs, np.full_like(xs, ys[i])), -1), origin, heading),
            "speed_limit": speed_limit,
        }
        for i in order
    ]
    others = [i for i in range(lanes) if i not in order]
    lane_items = [
        {
            "id": f"lane{i}",
            "centerline": _to_map(np.stack((xs, np.full_like(xs, ys[i])), -1), origin, heading),
        }
        for i in others
    ]
    doc_agents = []
    for k, a in enumerate(agents or []):
        vx, vy = float(a.get("vx", 0.0)), float(a.get("vy", 0.0))
        yaw = float(np.arctan2(vy, vx)) if np.hypot(vx, vy) > 0.1 else float(a.get("yaw", 0.0))
        doc_agents.append(
            {
                "id": str(a.get("id", k)),
                "type": a.get("type", "vehicle"),
                "length": float(a.get("length", 4.5)),
                "width": float(a.get("width", 1.9)),
                "states": _rows(
                    float(a["x"]), float(a["y"]), yaw, vx, vy, history, origin, heading
                ),
            }
        )
    obs = []
    for k, (x, y, ln, wd) in enumerate(obstacles or []):
        box = np.array(
            [
                [x - ln / 2, y - wd / 2],
                [x + ln / 2, y - wd / 2],
                [x + ln / 2, y + wd / 2],
                [x - ln / 2, y + wd / 2],
            ]
        )
        obs.append({"id": f"S{k}", "polygon": _to_map(box, origin, heading)})
    tls = []
    for k, (x, state) in enumerate(lights or []):
        line = np.array([[x, -LANE_WIDTH / 2], [x, ys[-1] + LANE_WIDTH / 2]])
        tls.append({"id": f"T{k}", "stop_line": _to_map(line, origin, heading), "state": state})
    opts = {"num_samples": num_samples}
    opts.update(options or {})
    return {
        "request_id": "synthetic",
        "ego": {
            "length": 4.8,
            "width": 2.0,
            "states": _rows(
                0.0, float(ys[ego_lane]), 0.0, ego_speed, 0.0, history, origin, heading
            ),
        },
        "agents": doc_agents,
        "map": {
            "route": route,
            "lanes": lane_items,
            "crosswalks": [],
            "traffic_lights": tls,
            "static_obstacles": obs,
        },
        "options": opts,
    }


def random_traffic(
    rng: np.random.Generator, n: int, lanes: int = 3, spread: float = 60.0
) -> list[SyntheticAgent]:
    """``n`` vehicles on the lanes of :func:`straight_road`, x in [-spread/2, spread], moving +x."""
    out: list[SyntheticAgent] = []
    for k in range(n):
        lane = int(rng.integers(0, lanes))
        out.append(
            {
                "id": f"a{k}",
                "x": float(rng.uniform(-spread / 2, spread)),
                "y": lane * LANE_WIDTH + float(rng.normal(0, 0.2)),
                "vx": float(rng.uniform(4.0, 14.0)),
                "vy": 0.0,
            }
        )
    return out
