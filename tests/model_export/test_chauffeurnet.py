"""ChauffeurNet (raster) (model_export/chauffeurnet.py): the rasteriser draws boxes, lines and
stop lines in the right pixels, channels and frame; the cache; the network's shapes; a few
training steps lower the loss; riskmap-train chauffeurnet and the planner evaluation's row."""

from __future__ import annotations

import json
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
import torch

from model_export.chauffeurnet import (
    CHANNELS,
    ChauffeurNet,
    ChauffeurNetConfig,
    ChauffeurNetTrainConfig,
    RasterSpec,
    chauffeurnet_config_from_dict,
    fit,
    split_rasters,
    unpack,
)
from model_export.raster import densify, pack, pixel_centre, pixel_of, rasterize
from riskmap.context import DrivingContext

SPEC = RasterSpec()


@pytest.fixture(autouse=True)
def _one_thread() -> Iterator[None]:
    """One torch thread (the tiny convolutions are slower on two when the cores are shared)."""
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


X0, Y0, YAW0 = 100.0, 50.0, np.pi / 2  # the ego's map pose: heading north (+y of the map)


def _to_map(x: float, y: float) -> tuple[float, float]:
    """Map coordinates of ego-frame (x, y) for the ego at (X0, Y0) heading north."""
    return X0 - y, Y0 + x


def _rows(x: float, y: float, yaw: float, v: float = 0.0) -> list[list[float]]:
    """16 history rows of a box standing at map (x, y) with map heading yaw."""
    return [[round(-0.1 * (15 - i), 1), x, y, yaw, 0.0, v] for i in range(16)]


def _request() -> dict:
    """The ego at (X0, Y0) heading north; in its frame: a car 10 m ahead (same heading), a
    truck 10 m to the left crossing (heading east in the map = -90 deg in the ego frame), a red
    stop line 20 m ahead across the lane, a green one 40 m ahead, a static obstacle 30 m ahead
    right, a route line straight ahead (60 m, past the 30 m the raster reads) and a lane
    parallel 3.5 m right reaching 45 m ahead (drawn within 20 m only)."""
    p = _to_map
    return {
        "ego": {"length": 4.0, "width": 2.0, "states": _rows(X0, Y0, YAW0)},
        "agents": [
            {"id": "car", "type": "vehicle", "length": 4.0, "width": 2.0,
             "states": _rows(*p(10.0, 0.0), YAW0)},
            {"id": "truck", "type": "vehicle", "length": 8.0, "width": 2.0,
             "states": _rows(*p(0.0, 10.0), 0.0)},
            {"id": "walker", "type": "pedestrian", "length": 0.4, "width": 0.4,
             "states": _rows(*p(5.1, -6.1), 0.0)},
        ],
        "map": {
            "route": [{"id": "r0", "centerline": [p(-20.0, 0.0), p(60.0, 0.0)]}],
            "lanes": [{"id": "l1", "centerline": [p(-20.0, -3.5), p(45.0, -3.5)]}],
            "traffic_lights": [
                {"id": "red", "stop_line": [p(20.0, -2.9), p(20.0, 2.9)], "state": "red"},
                {"id": "green", "stop_line": [p(40.0, -2.9), p(40.0, 2.9)], "state": "green"},
            ],
            "static_obstacles": [{"id": "box", "polygon": [
                p(29.1, -8.9), p(31.1, -8.9), p(31.1, -6.9), p(29.1, -6.9)]}],
        },
    }  # fmt: skip


def _channel(img: np.ndarray, name: str) -> np.ndarray:
    return img[CHANNELS.index(name)]


def _pixels(x: float, y: float) -> tuple[int, int]:
    r, c = pixel_of(np.array([x, y]), SPEC)
    return int(r), int(c)


def test_pixel_convention_round_trips() -> None:
    assert SPEC.shape == (len(CHANNELS), 128, 96)
    assert _pixels(51.9, 23.9) == (0, 0) and _pixels(-11.9, -23.9) == (127, 95)
    r, c = np.meshgrid(np.arange(128), np.arange(96), indexing="ij")
    back = pixel_of(pixel_centre(r, c, SPEC), SPEC)
    assert (back[0] == r).all() and (back[1] == c).all()
    pts = densify([np.array([[0.0, 0.0], [1.0, 0.0]]), np.array([[5.0, 5.0]])], 0.25)
    assert len(pts) == 6 and np.allclose(pts[:5, 0], [0, 0.25, 0.5, 0.75, 1.0])


def test_boxes_lines_and_stop_lines_land_in_their_pixels_in_the_ego_frame() -> None:
    img = rasterize(DrivingContext.from_request(_request()), SPEC)
    assert img.shape == SPEC.shape and img.dtype == bool
    ego, agents = _channel(img, "ego"), _channel(img, "agents_0.0")
    # the ego's box 4 x 2 m at the origin: 8 rows x 4 columns around (row 104, column 48)
    rows, cols = np.nonzero(ego)
    assert (rows.min(), rows.max(), cols.min(), cols.max()) == (100, 107, 46, 49)
    # the car 10 m ahead: rows 80-87 (x 8..12 m), columns 46-49 (y -1..1 m)
    car = agents[76:92, 40:56]
    rows, cols = np.nonzero(car)
    assert (rows.min() + 76, rows.max() + 76, cols.min() + 40, cols.max() + 40) == (80, 87, 46, 49)
    # the truck 10 m to the left, heading across the ego's lane: 4 rows x 16 columns
    rows, cols = np.nonzero(agents[:, :40])
    assert (rows.min(), rows.max(), cols.min(), cols.max()) == (102, 105, 20, 35)
    # history slices: standing agents are in every one, and the walker is a VRU (one pixel)
    for t in ("-0.5", "-1.0", "-1.5"):
        assert (_channel(img, f"agents_{t}") == agents).all()
    assert np.nonzero(_channel(img, "vru")) == (np.array([93]), np.array([60]))
    # the red stop line 20 m ahead, 6 m across: row 64, columns 42-53; nothing in green there
    red = _channel(img, "stop_red")
    assert red[64, 42:54].all() and red.sum() == 12
    assert not _channel(img, "stop_green")[64].any() and _channel(img, "stop_green")[24].sum() == 12
    assert not _channel(img, "stop_yellow").any()
    # the route from 10 m behind to 30 m ahead along the ego's column, the lane within 20 m
    route = _channel(img, "route_main")
    rows = np.nonzero(route[:, 47] | route[:, 48])[0]
    assert rows.min() == _pixels(30.0, 0.0)[0] and rows.max() == _pixels(-10.0, 0.0)[0]
    lane = np.nonzero(_channel(img, "lanes"))
    assert set(lane[1]) == {55} and _pixels(19.9, 0)[0] <= lane[0].min() <= _pixels(19.0, 0)[0]
    assert not _channel(img, "route_other").any()
    # the obstacle's 2 x 2 m square 30 m ahead, 8 m right: filled (rows 42-45, columns 62-65)
    # and outlined (the pixels its edges pass through: rows 41-45, columns 61-65)
    obstacle = _channel(img, "obstacles")
    rows, cols = np.nonzero(obstacle)
    assert (rows.min(), rows.max(), cols.min(), cols.max()) == (41, 45, 61, 65)
    assert obstacle[42:46, 62:66].all() and obstacle.sum() == 25


def test_a_rotated_ego_sees_the_same_raster() -> None:
    """Rotating and shifting the whole request in the map leaves the ego-frame raster alone."""
    req = _request()
    a = rasterize(DrivingContext.from_request(req), SPEC)
    th, dx, dy = 1.1, -37.0, 12.5
    c, s = np.cos(th), np.sin(th)

    def move(p: list[float]) -> list[float]:
        return [c * p[0] - s * p[1] + dx, s * p[0] + c * p[1] + dy]

    def rows(states: list[list[float]]) -> list[list[float]]:
        return [[r[0], *move(r[1:3]), r[3] + th, c * r[4] - s * r[5], s * r[4] + c * r[5]]
                for r in states]  # fmt: skip

    moved = json.loads(json.dumps(req))
    moved["ego"]["states"] = rows(req["ego"]["states"])
    for ag in moved["agents"]:
        ag["states"] = rows(ag["states"])
    groups = (("route", "centerline"), ("lanes", "centerline"), ("traffic_lights", "stop_line"),
              ("static_obstacles", "polygon"))  # fmt: skip
    for group, key in groups:
        for item in moved["map"][group]:
            item[key] = [move(p) for p in item[key]]
    b = rasterize(DrivingContext.from_request(moved), SPEC)
    # the route stretch ends 30 m ahead, on a pixel edge, and the lanes' 20 m reach cuts a
    # sampled line: rounding flips a few pixels there, nothing else moves
    assert (a != b).sum() <= 8 and a.sum() > 200
    for name in CHANNELS:
        if name not in ("route_main", "lanes"):
            assert (_channel(a, name) == _channel(b, name)).all(), name


def test_pack_round_trips_and_the_spec_refuses_a_leaky_reach() -> None:
    img = rasterize(DrivingContext.from_request(_request()), SPEC)
    assert pack(img).shape == (len(CHANNELS), 128, 12)
    assert (unpack(pack(img), 96).astype(bool) == img).all()
    with pytest.raises(ValueError, match="ROUTE_REACH_M"):
        RasterSpec(route_ahead_m=40.0)
    with pytest.raises(ValueError, match="multiple of 8"):
        RasterSpec(side_m=23.0)
    with pytest.raises(ValueError, match="unknown"):
        chauffeurnet_config_from_dict({"raster": {"pixels": 3}})
    cfg = chauffeurnet_config_from_dict(
        json.loads(Path("model_export/configs/chauffeurnet.json").read_text())
    )
    assert (cfg.model.in_channels, cfg.model.height, cfg.model.width) == SPEC.shape


def _small_cfg(**kw: object) -> ChauffeurNetConfig:
    return ChauffeurNetConfig(in_channels=len(CHANNELS), height=32, width=24, conv=(8, 16),
                              hidden=32, modes=3, **kw)  # type: ignore[arg-type]  # fmt: skip


def test_forward_shapes_and_the_untrained_model_is_the_constant_acceleration_plan() -> None:
    torch.manual_seed(0)
    model = ChauffeurNet(_small_cfg()).eval()
    raster = (torch.rand(5, len(CHANNELS), 32, 24) < 0.05).float()
    state = torch.tensor([[v, 13.9, 0.5] for v in (0.0, 3.0, 6.0, 9.0, 12.0)])
    with torch.no_grad():
        out = model(raster, state)
    assert out["xy"].shape == (5, 3, 30, 2) and out["logits"].shape == (5, 3)
    assert out["coef"].shape == (5, 3, 2, 4)
    t = torch.arange(1, 31) * 0.1
    prior = state[:, :1] * t + 0.25 * t**2
    assert (out["xy"][..., 0] - prior[:, None]).abs().max() < 0.5
    assert out["xy"][..., 1].abs().max() < 0.5


def _toy(n: int, seed: int = 0) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    """Packed rasters whose ``ego`` channel is lit left or right; the demo drifts 1.5 m to
    that side over 3 s at speed v0 (only the raster says which way)."""
    rng = np.random.default_rng(seed)
    img = np.zeros((n, len(CHANNELS), 32, 24), bool)
    side = rng.integers(0, 2, n)
    img[side == 0, 0, :, :4] = True
    img[side == 1, 0, :, -4:] = True
    state = np.zeros((n, 7), np.float32)
    state[:, 0] = rng.uniform(2.0, 10.0, n)
    state[:, 1] = 13.9
    t = np.arange(1, 31) * 0.1
    y = np.where(side == 0, 1.5, -1.5)[:, None] * (t / 3.0) ** 2
    demo = np.stack((state[:, :1] * t, y), -1).astype(np.float32)
    return pack(img), {"index": np.arange(n), "state": state, "demo_xy": demo}


def test_a_few_epochs_on_a_tiny_batch_lower_the_loss() -> None:
    train = _toy(64)
    cfg = ChauffeurNetTrainConfig(epochs=3, batch_size=16, lr=3e-3, warmup_epochs=0,
                                  progress=False, model=_small_cfg())  # fmt: skip
    model, rows = fit(cfg, train, train)
    assert [r["epoch"] for r in rows] == [0, 1, 2, 3]
    assert rows[-1]["val_loss"] < rows[0]["val_loss"]
    assert rows[-1]["val_min_ade"] < rows[0]["val_min_ade"]
    assert not model.training


def _cost_split(root: Path, out: Path, split: str, n: int) -> dict[str, np.ndarray]:
    """A stand-in cost-data split of the tiny dataset's windows (what the planner evaluation and
    ChauffeurNet read: index, state, demo, routes, no agents in the truth)."""
    from model_export.cost_data import select_windows
    from model_export.raster import contexts_of
    from riskmap.dataset import DatasetReader
    from riskmap.geometry.polyline import resample_polyline
    from riskmap.model_io import risk_head_state

    index = select_windows(root, split, n, 0)
    ctxs = contexts_of(root, split, index)
    fut = DatasetReader(root).column(split, "ego_future")[index]
    routes = np.zeros((len(index), 4, 64, 2), np.float32)
    mask = np.zeros((len(index), 4), bool)
    for i, ctx in enumerate(ctxs):
        for j, pts in enumerate(ctx.route_points[:4]):
            routes[i, j], mask[i, j] = resample_polyline(pts, 64), True
    arrays = {
        "index": index, "state": np.concatenate([risk_head_state(c) for c in ctxs]),
        "demo_xy": fut[..., :2].astype(np.float32), "demo_yaw": fut[..., 2].astype(np.float32),
        "truth_boxes": np.zeros((len(index), 2, 30, 5), np.float32),
        "truth_valid": np.zeros((len(index), 2, 30), bool), "routes": routes, "route_mask": mask,
        "ego_size": np.stack([c.ego_size for c in ctxs]).astype(np.float32),
    }  # fmt: skip
    out.mkdir(parents=True, exist_ok=True)
    np.savez(out / f"{split}.npz", **arrays)
    (out / "manifest.json").write_text(json.dumps({"config": {"data_root": str(root)}}))
    return arrays


def test_train_command_cache_and_the_planner_row(root: Path, tmp_path: Path) -> None:
    from model_export.eval_cli import _parser
    from model_export.evaluate_planner import METHOD_LABELS, evaluate_methods
    from model_export.train_cli import main

    cost = tmp_path / "cost"
    train = _cost_split(root, cost, "train", 24)
    val = _cost_split(root, cost, "val", 8)
    cfg = tmp_path / "cn.json"
    cfg.write_text(json.dumps({
        "raster_cache": str(tmp_path / "cache"), "batch_size": 8, "threads": 1,
        "raster": {"ahead_m": 20.0, "behind_m": 4.0, "side_m": 8.0},
        "model": {"conv": [8, 16], "hidden": 32, "modes": 3},
    }))  # fmt: skip
    out = tmp_path / "run"
    args = ["chauffeurnet", "--config", str(cfg), "--data", str(cost), "--out", str(out)]
    assert main([*args, "--epochs", "2", "--no-progress"]) == 0
    for name in ("chauffeurnet.pt", "metrics.csv", "metrics.json", "summary.json", "curves.png"):
        assert (out / name).exists(), name
    summary = json.loads((out / "summary.json").read_text())
    assert (
        summary["train_windows"] == len(train["index"]) > 8
        and not summary["rasters"]["train"]["cached"]
    )
    assert len(json.loads((out / "metrics.json").read_text())) == 3
    # the val rasters were cached: the evaluation reads them back, the same
    spec = RasterSpec(ahead_m=20.0, behind_m=4.0, side_m=8.0)
    packed, info = split_rasters(cost, "val", val["index"], spec, tmp_path / "cache")
    assert info["cached"] and packed.shape == (8, len(CHANNELS), 48, 4)
    drawn, again = split_rasters(cost, "val", val["index"][2:5], spec, None)
    assert not again["cached"] and (drawn == packed[2:5]).all()
    sub, hit = split_rasters(cost, "val", val["index"][2:5], spec, tmp_path / "cache")
    assert hit["cached"] and (sub == drawn).all()
    # the planner evaluation's row, beside constant velocity
    res = evaluate_methods(str(cost), "val", {
        "constant_velocity": ("constant_velocity", None),
        "chauffeurnet": ("chauffeurnet", str(out / "chauffeurnet.pt")),
    })  # fmt: skip
    m = res["chauffeurnet"]
    assert m["windows"] == 8 and np.isfinite(m["ade"]) and np.isfinite(m["jerk"])
    assert METHOD_LABELS["chauffeurnet"] == "ChauffeurNet (raster)"
    args = _parser().parse_args(["planner", "--chauffeurnet", "cn.pt", "--bc", "bc.pt"])
    assert args.chauffeurnet == "cn.pt"
