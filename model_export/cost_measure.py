"""The per-window work of the stage-2 data (numpy only, so that worker processes load no torch).

:func:`measure_window` rebuilds a stored window's :class:`~riskmap.context.DrivingContext` from
its plan-v1 request, reads the stage-1 prediction for it through
:func:`riskmap.model_io.prediction_from_outputs`, samples the lattice and measures every sample
and the logged demonstration with :func:`riskmap.measurements.measure` — the code the service
runs — and returns the arrays the cost training and the planner evaluation need (all in the ego
frame at t = 0: metres, radians, m/s).
"""

from __future__ import annotations

import os
from typing import Any

import numpy as np

from riskmap.context import DrivingContext
from riskmap.geometry.polyline import resample_polyline
from riskmap.lattice import sample_lattice, trajectory_lattice
from riskmap.measurements import Measurements, measure
from riskmap.model_io import prediction_from_outputs, risk_head_state
from riskmap.planner import hard_constraints, target_speeds

MEAS_KEYS: tuple[str, ...] = ("d_ref", "d_sdf", "d_tl", "p_col", "accel", "yaw_rate", "speed")
_READER: dict[str, Any] = {}


def stack_measurements(m: Measurements) -> np.ndarray:
    """(S, 30, 7) float32 of :data:`MEAS_KEYS` (distances m, P_col, m/s^2, rad/s, m/s)."""
    return np.stack([getattr(m, k) for k in MEAS_KEYS], axis=-1).astype(np.float32)


def _reader(root: str) -> Any:
    from riskmap.dataset import DatasetReader

    if root not in _READER:
        os.environ.setdefault("OMP_NUM_THREADS", "1")
        _READER.clear()
        _READER[root] = DatasetReader(root)
    return _READER[root]


def measure_window(job: dict[str, Any]) -> dict[str, Any]:
    """Lattice, measurements and truth of one window.

    Args:
        job: ``root``, ``split``, ``index`` (global window), ``outputs`` (the stage-1 ``mu`` /
            ``sigma`` (A, M, 30, 2), ``rho`` (A, M, 30), ``probs`` (A, M) of the window),
            ``agent_index`` (A,), ``ego_future`` (30, 5) [x, y, yaw, vx, vy] ego frame,
            ``num_samples``, ``max_truth_agents``, ``route_points``, ``max_routes``.

    Returns:
        ``meas`` (S, 30, 7), ``valid`` / ``feasible`` (S,) bool, ``xy`` (S, 30, 2), ``yaw``,
        ``jerk`` (S, 30), ``v_limit`` (S,) m/s, ``v_target`` (S, 30) m/s (the hand-set
        cost's target, :func:`riskmap.planner.target_speeds`); ``demo_meas`` (30, 7),
        ``demo_crosses_red``;
        ``truth_boxes`` (Mt, 30, 5) [x, y, yaw, length, width] + ``truth_valid`` (Mt, 30);
        ``routes`` (R, P, 2) + ``route_mask`` (R,); ``ego_size`` (2,); ``state`` (2,)
        [ego speed, route 0 speed limit] m/s.
    """
    reader = _reader(job["root"])
    stored = reader.request(job["split"], int(job["index"]))
    ctx = DrivingContext.from_request(stored.request)
    outputs = {k: np.asarray(v)[None] for k, v in job["outputs"].items()}
    pred = prediction_from_outputs(outputs, np.asarray(job["agent_index"]), ctx)
    lat = sample_lattice(ctx, int(job["num_samples"]))
    m = measure(ctx, lat, pred)
    valid, _ = hard_constraints(lat, m)
    demo = trajectory_lattice(ctx, np.asarray(job["ego_future"], dtype=np.float64))
    dm = measure(ctx, demo, pred)

    # true agent futures (map frame in the truth) -> ego frame, nearest first
    truth = stored.truth
    boxes = np.asarray(truth.agent_boxes, dtype=np.float64)[:, :30]
    tvalid = np.asarray(truth.agent_valid, dtype=bool)[:, :30]
    Mt = int(job["max_truth_agents"])
    out_boxes = np.zeros((Mt, 30, 5), np.float32)
    out_valid = np.zeros((Mt, 30), bool)
    if len(boxes):
        xy = ctx.pose.inverse_transform_points(boxes[..., :2].reshape(-1, 2)).reshape(-1, 30, 2)
        yaw = boxes[..., 2] - ctx.pose.yaw
        dist = np.where(tvalid, np.hypot(xy[..., 0], xy[..., 1]), np.inf).min(axis=1)
        order = np.argsort(dist, kind="stable")[:Mt]
        n = len(order)
        out_boxes[:n] = np.concatenate(
            (xy[order], yaw[order][..., None], boxes[order][..., 3:5]), axis=-1
        )
        out_valid[:n] = tvalid[order]
    R, P = int(job["max_routes"]), int(job["route_points"])
    routes = np.zeros((R, P, 2), np.float32)
    route_mask = np.zeros(R, bool)
    for i, pts in enumerate(ctx.route_points[:R]):
        routes[i] = resample_polyline(pts, P)
        route_mask[i] = True
    return {
        "index": int(job["index"]),
        "meas": stack_measurements(m),
        "valid": valid,
        "feasible": lat.feasible.copy(),
        "xy": lat.xy[:, 1:].astype(np.float32),
        "yaw": lat.yaw[:, 1:].astype(np.float32),
        "jerk": lat.jerk[:, 1:].astype(np.float32),
        "v_limit": ctx.route_speed_limits[lat.route_index].astype(np.float32),
        "v_target": target_speeds(ctx, lat).astype(np.float32),
        "demo_meas": stack_measurements(dm)[0],
        "demo_crosses_red": bool(dm.crosses_red[0]),
        "truth_boxes": out_boxes,
        "truth_valid": out_valid,
        "routes": routes,
        "route_mask": route_mask,
        "ego_size": np.asarray(ctx.ego_size, np.float32),
        "state": risk_head_state(ctx)[0],
    }


def measurements_from_array(
    meas: np.ndarray, crosses_red: np.ndarray | None = None
) -> Measurements:
    """The :class:`~riskmap.measurements.Measurements` of stacked arrays (S, 30, 7)."""
    m = np.asarray(meas, dtype=np.float64)
    fields = {k: m[..., i] for i, k in enumerate(MEAS_KEYS)}
    red = np.zeros(m.shape[0], bool) if crosses_red is None else np.asarray(crosses_red, bool)
    return Measurements(**fields, crosses_red=red)
