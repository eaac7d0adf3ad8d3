"""A figure of a few frames of a cost-data split with the trajectory each method chose.

Used by ``riskmap-eval planner --figure PATH``: the frames are spread evenly over the split (not
picked), each drawn in the ego frame at t = 0 (x forward, y left, metres): the route lines, the
other agents' boxes now and their logged paths over the 3 s horizon, the ego's box, the logged
demonstration, and one line per method.
"""

from __future__ import annotations

import numpy as np

from riskmap.geometry.polygon import box_corners

COLOURS = {
    "constant_velocity": "#8c8c8c",
    "handset": "#1f77b4",
    "bc": "#ff7f0e",
    "chauffeurnet": "#9467bd",
    "riskmap": "#d62728",
}


def frame_windows(count: int, windows: int) -> list[int]:
    """``count`` window indices spread evenly over ``windows`` (first and last included)."""
    if windows <= 0:
        return []
    return sorted({round(float(i)) for i in np.linspace(0, windows - 1, min(count, windows))})


def plot_frames(
    data: dict[str, np.ndarray],
    plans: dict[str, np.ndarray],
    labels: dict[str, str],
    path: str,
    title: str,
    count: int = 4,
) -> list[int]:
    """Draw ``count`` frames of a split and write the figure to ``path`` (PNG).

    Args:
        data: the split (``riskmap.dataset`` cost-data arrays: ``routes`` (W, R, P, 2),
            ``route_mask`` (W, R), ``truth_boxes`` (W, A, 30, 5) [x, y, yaw, length, width],
            ``truth_valid`` (W, A, 30), ``demo_xy`` (W, 30, 2), ``ego_size`` (W, 2); ego frame at
            t = 0, m).
        plans: per method, its chosen trajectories ``xy`` (W, 30, 2), same frame.
        labels: the legend's name per method.
        title: the figure's title.

    Returns:
        the window indices drawn.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    ws = frame_windows(count, len(data["demo_xy"]))
    fig, axes = plt.subplots(1, len(ws), figsize=(4.2 * len(ws), 4.6), squeeze=False)
    for ax, w in zip(axes[0], ws, strict=True):
        demo = data["demo_xy"][w].astype(np.float64)
        ends = [demo, *(np.asarray(p[w], dtype=np.float64) for p in plans.values())]
        reach = max(12.0, float(np.abs(np.concatenate(ends)).max()) + 6.0)
        for r in np.flatnonzero(data["route_mask"][w]):
            line = data["routes"][w, r].astype(np.float64)
            ax.plot(line[:, 0], line[:, 1], color="#c7d3f2", lw=5, zorder=1,
                    label="route" if r == 0 else None)  # fmt: skip
        boxes = data["truth_boxes"][w].astype(np.float64)  # (A, 30, 5)
        valid = data["truth_valid"][w]
        for a in np.flatnonzero(valid[:, 0]):
            c = box_corners(boxes[a, 0, :2], boxes[a, 0, 2], boxes[a, 0, 3], boxes[a, 0, 4])
            ax.fill(c[:, 0], c[:, 1], color="#f2a65a", alpha=0.8, zorder=2)
            track = boxes[a, valid[a], :2]
            ax.plot(track[:, 0], track[:, 1], color="#f2a65a", lw=0.8, zorder=2)
        length, width = data["ego_size"][w].astype(np.float64)
        ego = box_corners(np.zeros(2), np.float64(0.0), np.float64(length), np.float64(width))
        ax.fill(ego[:, 0], ego[:, 1], color="#7b2d8e", zorder=3, label="ego")
        ax.plot(demo[:, 0], demo[:, 1], color="black", lw=2.2, ls="--", zorder=4, label="logged")
        for name, xy in plans.items():
            p = np.asarray(xy[w], dtype=np.float64)
            ax.plot(p[:, 0], p[:, 1], color=COLOURS.get(name), lw=1.6, zorder=5,
                    label=labels.get(name, name))  # fmt: skip
        ax.set_xlim(-0.3 * reach, reach)
        ax.set_ylim(-0.65 * reach, 0.65 * reach)
        ax.set_aspect("equal")
        ax.set_title(f"window {int(data['index'][w])}", fontsize=9)
        ax.set_xlabel("x forward [m]")
        ax.grid(alpha=0.2)
    axes[0][0].set_ylabel("y left [m]")
    handles, names = axes[0][0].get_legend_handles_labels()
    fig.legend(handles, names, loc="lower center", ncol=min(len(names), 8), fontsize=8)
    fig.suptitle(title, fontsize=10)
    fig.tight_layout(rect=(0, 0.08, 1, 0.95))
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return ws
