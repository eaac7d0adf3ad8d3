"""Draw the risk map of a ``full`` plan response to a PNG (the paper's Fig. 1, from the wire).

matplotlib is an optional import made inside :func:`draw_risk_map` (it is not part of the
``client`` extra: install it beside it for ``riskmap-client plan --png``); the figure is rendered
with the Agg canvas directly, without pyplot, so no display is needed and the caller's backend is
left alone.

What is drawn comes from the request (map and agents) and the response (samples, their per-point
risk, the chosen trajectory). plan-v1 responses carry no predicted occupancy of the agents, so
none is drawn: agents are their boxes at their last row with the history behind them.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from clients.results import PlanAnswer
from riskmap.geometry.polygon import box_corners
from riskmap.types import NDArrayF64

TYPE_COLORS: dict[str, str] = {
    "vehicle": "tab:orange",
    "pedestrian": "tab:green",
    "cyclist": "tab:red",
    "unknown": "tab:olive",
}
LIGHT_COLORS: dict[str, str] = {
    "red": "red",
    "yellow": "gold",
    "green": "limegreen",
    "unknown": "grey",
}
EGO_COLOR = "purple"
ROUTE_COLOR = "royalblue"
MARGIN_M = 12.0  # m of view beyond the sampled points
AGENT_VIEW_M = 50.0  # m from the ego within which agents widen the view

__all__ = ["draw_plans", "draw_risk_map"]


class _Frame:
    """Maps request (map-frame) and response coordinates to the plot's axes.

    The plot is centred on the ego's position at t = 0: map-frame offsets (not rotated) where
    the response is in the map frame, the ego frame itself where it is in the ego frame.
    """

    def __init__(self, ego_row: list[float], response_frame: str) -> None:
        self.origin = np.asarray(ego_row[1:3], dtype=np.float64)
        self.yaw = float(ego_row[3])
        self.ego = response_frame == "ego"

    def request(self, pts: Any) -> NDArrayF64:
        """(..., 2) map-frame points to plot axes."""
        p = np.asarray(pts, dtype=np.float64) - self.origin
        if not self.ego:
            return p
        c, s = np.cos(self.yaw), np.sin(self.yaw)
        return np.stack([c * p[..., 0] + s * p[..., 1], -s * p[..., 0] + c * p[..., 1]], axis=-1)

    def request_yaw(self, yaw: Any) -> NDArrayF64:
        y = np.asarray(yaw, dtype=np.float64)
        return y - self.yaw if self.ego else y

    def response(self, pts: Any) -> NDArrayF64:
        """(..., 2) response points to plot axes."""
        p = np.asarray(pts, dtype=np.float64)
        return p if self.ego else p - self.origin


def _rows(states: Any) -> NDArrayF64:
    return np.asarray(states, dtype=np.float64).reshape(-1, 6)


def _draw_map(ax: Any, fr: _Frame, m: Mapping[str, Any]) -> None:
    """Lanes (grey), crosswalks (hatched), route lines (blue), stop lines by state, static
    obstacles (black) of a request's ``map`` onto ``ax`` (plot axes of ``fr``)."""
    from matplotlib.collections import LineCollection, PolyCollection
    from matplotlib.patches import Polygon

    lanes = [fr.request(ln["centerline"]) for ln in m.get("lanes") or []]
    if lanes:
        ax.add_collection(LineCollection(lanes, colors="0.65", linewidths=0.8, zorder=1))
    for cw in m.get("crosswalks") or []:
        ax.add_patch(
            Polygon(
                fr.request(cw["polygon"]),
                closed=True,
                fill=False,
                hatch="///",
                edgecolor="0.5",
                linewidth=0.6,
                zorder=1,
            )
        )
    for j, route in enumerate(m.get("route") or []):
        line = fr.request(route["centerline"])
        ax.plot(
            line[:, 0],
            line[:, 1],
            color=ROUTE_COLOR,
            lw=5.0 if j == 0 else 3.0,
            alpha=0.30 if j == 0 else 0.18,
            solid_capstyle="round",
            zorder=2,
            label="route" if j == 0 else None,
        )
    for tl in m.get("traffic_lights") or []:
        line = fr.request(tl["stop_line"])
        color = LIGHT_COLORS.get(str(tl.get("state", "unknown")), "grey")
        ax.plot(line[:, 0], line[:, 1], color=color, lw=3.0, zorder=3)
    obstacles = [fr.request(s["polygon"]) for s in m.get("static_obstacles") or []]
    if obstacles:
        ax.add_collection(
            PolyCollection(obstacles, facecolors="black", edgecolors="black", zorder=4)
        )
        ax.plot([], [], "s", color="black", label="static obstacle")


def _draw_agents(
    ax: Any, fr: _Frame, request: Mapping[str, Any], highlight: Sequence[str] = ()
) -> tuple[list[NDArrayF64], NDArrayF64]:
    """Agents (boxes at their last row coloured by type, their history behind; ``highlight``
    ids outlined in light blue) and the ego (purple, its history) of ``request`` onto ``ax``.
    Returns the plot positions of the agents within AGENT_VIEW_M of the ego and the ego's
    history (H, 2) in plot axes."""
    from matplotlib.collections import LineCollection, PolyCollection
    from matplotlib.patches import Polygon

    ego_rows = _rows(request["ego"]["states"])
    type_seen: set[str] = set()
    boxes, colors, edges, widths, tails, tail_colors, near = [], [], [], [], [], [], []
    for agent in request.get("agents") or []:
        rows = _rows(agent["states"])
        kind = str(agent.get("type", "unknown"))
        color = TYPE_COLORS.get(kind, "tab:olive")
        type_seen.add(kind)
        xy = fr.request(rows[:, 1:3])
        yaw = fr.request_yaw(rows[-1, 3])
        boxes.append(
            box_corners(
                xy[-1:], np.array([yaw]), np.array([agent["length"]]), np.array([agent["width"]])
            )[0]
        )
        colors.append(color)
        hit = str(agent.get("id")) in highlight
        edges.append("deepskyblue" if hit else "black")
        widths.append(3.0 if hit else 0.5)
        if np.hypot(*xy[-1]) <= AGENT_VIEW_M:
            near.append(xy[-1])
        if len(xy) > 1:
            tails.append(xy)
            tail_colors.append(color)
    if boxes:
        ax.add_collection(
            PolyCollection(
                boxes, facecolors=colors, edgecolors=edges, linewidths=widths, alpha=0.85, zorder=7
            )
        )
    if tails:
        ax.add_collection(LineCollection(tails, colors=tail_colors, linewidths=1.2, zorder=7))
    for kind in TYPE_COLORS:
        if kind in type_seen:
            ax.plot([], [], "s", color=TYPE_COLORS[kind], label=kind)

    ego_xy = fr.request(ego_rows[:, 1:3])
    ego_box = box_corners(
        ego_xy[-1:],
        np.array([fr.request_yaw(ego_rows[-1, 3])]),
        np.array([request["ego"]["length"]]),
        np.array([request["ego"]["width"]]),
    )[0]
    ax.add_patch(
        Polygon(ego_box, closed=True, facecolor=EGO_COLOR, edgecolor="black", alpha=0.9, zorder=8)
    )
    ax.plot(ego_xy[:, 0], ego_xy[:, 1], color=EGO_COLOR, lw=1.2, zorder=8)
    ax.plot([], [], "s", color=EGO_COLOR, label="ego")
    return near, ego_xy


def _draw_trajectory(ax: Any, traj: NDArrayF64, label: str = "chosen trajectory") -> None:
    """A trajectory (P, 2) in plot axes: black on white, a dot every second (10 points)."""
    ax.plot(traj[:, 0], traj[:, 1], color="white", lw=4.0, zorder=9, solid_capstyle="round")
    ax.plot(traj[:, 0], traj[:, 1], color="black", lw=2.0, zorder=10, label=label)
    every_s = traj[10::10]
    ax.plot(every_s[:, 0], every_s[:, 1], "o", color="black", ms=4, zorder=10)


def draw_risk_map(
    request: Mapping[str, Any],
    result: PlanAnswer,
    path: str | Path,
    *,
    title: str | None = None,
    dpi: int = 110,
) -> Path:
    """Draw the risk map of ``result`` (a ``return`` = ``full`` answer to ``request``) to the PNG
    ``path`` and return the path.

    Drawn: lane centerlines (grey), the route lines (blue; ``route[0]`` thickest), crosswalks
    (hatched), stop lines coloured by their light state, static obstacles (black), agents as
    oriented boxes at their last row coloured by type with their history, the ego box (purple)
    with its history; every sample's 30 points coloured by their per-point risk (log colour
    scale, clipped at the 99th percentile of the valid samples; samples excluded by feasibility
    or a hard constraint in light grey), and the chosen trajectory (black, a dot every second).

    Args:
        request: the plan-v1 request document that was sent (map frame).
        result: its answer with ``samples.points`` (S, 30, 2) and ``samples.point_risk`` (S, 30).
        path: the PNG to write (folders are created).
        title: the figure title (a summary of the answer where None).

    Raises:
        ValueError: ``result`` has no per-point arrays (not a ``full`` answer).
        ImportError: matplotlib is not installed.
    """
    samples = result.samples
    if samples is None or samples.points is None or samples.point_risk is None:
        raise ValueError("drawing the risk map needs a return='full' answer (points, point_risk)")
    try:
        from matplotlib.backends.backend_agg import FigureCanvasAgg
        from matplotlib.colors import LogNorm
        from matplotlib.figure import Figure
    except ImportError as exc:  # pragma: no cover - matplotlib is in the dev extra
        raise ImportError(f"--png needs matplotlib (pip install matplotlib): {exc}") from None

    ego_rows = _rows(request["ego"]["states"])
    fr = _Frame(ego_rows[-1].tolist(), result.frame)
    m = request.get("map") or {}

    fig = Figure(figsize=(11.0, 8.5), dpi=dpi)
    FigureCanvasAgg(fig)
    ax = fig.add_subplot(1, 1, 1)

    _draw_map(ax, fr, m)

    # ---- samples coloured by per-point risk -------------------------------------------------
    pts = fr.response(samples.points)  # (S, 30, 2)
    risk = samples.point_risk  # (S, 30)
    valid = samples.valid
    if (~valid).any():
        bad = pts[~valid].reshape(-1, 2)
        ax.scatter(bad[:, 0], bad[:, 1], s=1.5, c="0.82", lw=0, zorder=5, label="excluded sample")
    good_pts, good_risk = pts[valid].reshape(-1, 2), risk[valid].reshape(-1)
    if good_risk.size:
        positive = good_risk[good_risk > 0]
        lo = float(positive.min()) if positive.size else 1e-6
        hi = max(float(np.percentile(positive, 99.0)) if positive.size else 1.0, lo * 1.01)
        order = np.argsort(good_risk, kind="stable")  # the riskiest points on top
        sc = ax.scatter(
            good_pts[order, 0],
            good_pts[order, 1],
            c=np.clip(good_risk[order], lo, hi),
            s=5.0,
            cmap="turbo",
            norm=LogNorm(vmin=lo, vmax=hi),
            lw=0,
            zorder=6,
        )
        cbar = fig.colorbar(sc, ax=ax, shrink=0.8, pad=0.02)
        cbar.set_label("point risk (sum of the 4 channels; log scale, clipped at p99)")

    # ---- agents and ego ---------------------------------------------------------------------
    near, ego_xy = _draw_agents(ax, fr, request)

    # ---- the chosen trajectory --------------------------------------------------------------
    traj = np.concatenate([ego_xy[-1:], fr.response(result.xy)])
    _draw_trajectory(ax, traj)

    # ---- view ----------------------------------------------------------------------------------
    extent = np.concatenate([pts.reshape(-1, 2), traj, ego_xy[-1:], *[p[None] for p in near]])
    lo_xy, hi_xy = extent.min(axis=0) - MARGIN_M, extent.max(axis=0) + MARGIN_M
    centre, half = (lo_xy + hi_xy) / 2.0, float((hi_xy - lo_xy).max()) / 2.0
    ax.set_xlim(centre[0] - half, centre[0] + half)
    ax.set_ylim(centre[1] - half, centre[1] + half)
    ax.set_aspect("equal")
    if fr.ego:
        ax.set_xlabel("ego frame x (forward) [m]")
        ax.set_ylabel("ego frame y (left) [m]")
    else:
        ax.set_xlabel("map x - ego x [m]")
        ax.set_ylabel("map y - ego y [m]")
    if title is None:
        cost = result.selected_cost
        title = (
            f"{result.request_id or 'plan'}: {result.status}, sample {result.selected_index} of "
            f"{samples.count}" + ("" if cost is None else f", cost {cost:.3f}")
        )
    ax.set_title(title + f"\nmodel {result.model.name} {result.model.version}", fontsize=10)
    ax.legend(loc="upper left", fontsize=8, framealpha=0.85)
    ax.grid(True, lw=0.3, alpha=0.5)
    ax.text(
        0.99,
        0.01,
        "agents: boxes at their last row, history behind; "
        "plan-v1 answers carry no predicted occupancy",
        transform=ax.transAxes,
        ha="right",
        va="bottom",
        fontsize=7,
        color="0.35",
    )
    out = Path(path)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.tight_layout()
    fig.savefig(out, format="png")
    return out


@dataclass
class PlanPanel:
    """One panel of :func:`draw_plans`: a request as sent and the plan that answered it.

    Attributes:
        request: the plan-v1 request document (map frame).
        trajectory: the plan's rows (T, 6) ``[t, x, y, yaw, v, a]`` (map frame; None: none).
        subtitle: the panel's title.
        highlight: agent ids to outline in light blue (e.g. what the ego hit).
        truth: the ego's true box ``[x, y, yaw, length, width]`` (m, rad; map frame) where the
            request's ego rows are an estimate (drawn as a dashed outline; None: not drawn).
    """

    request: Mapping[str, Any]
    trajectory: NDArrayF64 | None = None
    subtitle: str = ""
    highlight: Sequence[str] = field(default_factory=tuple)
    truth: NDArrayF64 | None = None


def draw_plans(
    panels: Sequence[PlanPanel],
    path: str | Path,
    *,
    title: str = "",
    view_m: float = 45.0,
    dpi: int = 90,
) -> Path:
    """Draw requests and their plans side by side (one panel each) to the PNG ``path``.

    Each panel is centred on the ego's last row (map-frame offsets, not rotated, ``view_m`` m
    each way) and shows what :func:`draw_risk_map` shows of the request (lanes, route lines,
    crosswalks, stop lines by state, static obstacles, agents with their history, the ego) and
    the plan's trajectory; no samples (a ``trajectory`` answer has none). Returns the path.

    Raises:
        ImportError: matplotlib is not installed.
    """
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure
    from matplotlib.patches import Polygon

    n = max(len(panels), 1)
    fig = Figure(figsize=(7.0 * n, 7.4), dpi=dpi)
    FigureCanvasAgg(fig)
    for i, panel in enumerate(panels):
        ax = fig.add_subplot(1, n, i + 1)
        req = panel.request
        fr = _Frame(_rows(req["ego"]["states"])[-1].tolist(), "map")
        _draw_map(ax, fr, req.get("map") or {})
        _, ego_xy = _draw_agents(ax, fr, req, panel.highlight)
        if panel.truth is not None:
            x, y, yaw, length, width = (float(v) for v in panel.truth)
            corners = box_corners(
                fr.request(np.array([[x, y]])), np.array([yaw]), np.array([length]),
                np.array([width]),
            )[0]  # fmt: skip
            ax.add_patch(
                Polygon(
                    corners, closed=True, fill=False, edgecolor=EGO_COLOR, ls="--", lw=1.5,
                    zorder=9, label="ego (true)",
                )
            )  # fmt: skip
        if panel.trajectory is not None and len(panel.trajectory):
            rows = np.asarray(panel.trajectory, dtype=np.float64).reshape(-1, 6)
            _draw_trajectory(ax, np.concatenate([ego_xy[-1:], fr.request(rows[:, 1:3])]), "plan")
        ax.set_xlim(-view_m, view_m)
        ax.set_ylim(-view_m, view_m)
        ax.set_aspect("equal")
        ax.set_xlabel("map x - ego x [m]")
        ax.set_ylabel("map y - ego y [m]")
        ax.set_title(panel.subtitle, fontsize=9)
        ax.grid(True, lw=0.3, alpha=0.5)
        if i == 0:
            ax.legend(loc="upper left", fontsize=7, framealpha=0.85)
    if title:
        fig.suptitle(title, fontsize=10)
    out = Path(path)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.tight_layout()
    fig.savefig(out, format="png")
    return out
