"""The frames figure of riskmap-eval planner: windows spread evenly, a PNG written."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from model_export.frames_figure import frame_windows, plot_frames


def test_frame_windows_are_spread_evenly_and_never_out_of_range() -> None:
    assert frame_windows(4, 65) == [0, 21, 43, 64]
    assert frame_windows(4, 2) == [0, 1]
    assert frame_windows(4, 0) == []


def test_plot_frames_draws_every_method(tmp_path: Path) -> None:
    rng = np.random.default_rng(0)
    W, A = 5, 3
    t = np.arange(1, 31) * 0.1
    boxes = np.zeros((W, A, 30, 5), dtype=np.float32)
    boxes[..., 0] = 8.0 + 5.0 * t
    boxes[..., 1] = rng.uniform(-4, 4, (W, A, 1))
    boxes[..., 3], boxes[..., 4] = 4.5, 1.9
    data = {
        "index": np.arange(W),
        "routes": np.stack((np.linspace(-5, 40, 64), np.zeros(64)), -1)[None, None]
        .repeat(W, 0)
        .repeat(2, 1)
        .astype(np.float32),
        "route_mask": np.array([[True, False]] * W),
        "truth_boxes": boxes,
        "truth_valid": np.ones((W, A, 30), dtype=bool),
        "demo_xy": np.stack((8.0 * t, np.zeros(30)), -1)[None].repeat(W, 0).astype(np.float32),
        "ego_size": np.tile(np.float32([4.7, 1.8]), (W, 1)),
    }
    plans = {"handset": data["demo_xy"] * 0.9, "riskmap": data["demo_xy"] * 1.1}
    out = tmp_path / "frames.png"
    drawn = plot_frames(data, plans, {"handset": "Hand-set"}, str(out), "test", count=4)
    assert drawn == [0, 1, 3, 4]
    assert out.stat().st_size > 10_000 and out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
