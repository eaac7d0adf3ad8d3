"""Tests for riskmap.metrics: hand-computed values and brute-force cross-checks."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from riskmap.metrics import (
    PlanningMetrics,
    ade,
    box_gap,
    boxes_overlap,
    collision_rate_at,
    collision_rates,
    distance_to_polylines,
    fde,
    fde_lat_lon,
    jerk_from_positions,
    mean_abs_jerk,
    off_route,
    summarize,
)

DT = 0.1
T = 30
TIMES = DT * np.arange(1, T + 1)

# --------------------------------------------------------------------------- ADE / FDE


def test_ade_fde_hand_computed() -> None:
    true = np.zeros((3, 2))
    pred = np.array([[3.0, 4.0], [6.0, 8.0], [0.0, 0.0]])  # distances 5, 10, 0
    assert ade(pred, true) == pytest.approx(5.0)
    assert fde(pred, true) == pytest.approx(0.0)
    pred2 = np.array([[0.0, 1.0], [0.0, 2.0], [-3.0, 4.0]])  # distances 1, 2, 5
    assert ade(pred2, true) == pytest.approx(8.0 / 3.0)
    assert fde(pred2, true) == pytest.approx(5.0)


def test_ade_mask_and_all_masked_is_nan() -> None:
    true = np.zeros((2, 3, 2))
    pred = np.broadcast_to(np.array([[3.0, 4.0], [6.0, 8.0], [0.0, 0.0]]), (2, 3, 2))
    mask = np.array([[True, False, True], [False, False, False]])
    out = ade(pred, true, mask)
    assert out.shape == (2,)
    assert out[0] == pytest.approx(2.5)
    assert np.isnan(out[1])


def test_ade_fde_batch_shapes() -> None:
    rng = np.random.default_rng(0)
    pred = rng.normal(size=(4, 5, T, 2))
    true = rng.normal(size=(4, 5, T, 2))
    a, f = ade(pred, true), fde(pred, true)
    assert a.shape == f.shape == (4, 5)
    np.testing.assert_allclose(a[2, 3], np.mean(np.hypot(*(pred[2, 3] - true[2, 3]).T)))
    np.testing.assert_allclose(f[1, 4], np.hypot(*(pred[1, 4, -1] - true[1, 4, -1])))


@settings(max_examples=50, deadline=None)
@given(
    angle=st.floats(-math.pi, math.pi),
    shift=st.tuples(st.floats(-100, 100), st.floats(-100, 100)),
    seed=st.integers(0, 2**16),
)
def test_ade_fde_rigid_motion_invariant(
    angle: float, shift: tuple[float, float], seed: int
) -> None:
    rng = np.random.default_rng(seed)
    pred, true = rng.normal(size=(2, 8, 2)) * 5
    R = np.array([[math.cos(angle), -math.sin(angle)], [math.sin(angle), math.cos(angle)]])

    def move(x: np.ndarray) -> np.ndarray:
        return x @ R.T + np.array(shift)

    assert ade(move(pred), move(true)) == pytest.approx(ade(pred, true), abs=1e-9)
    assert fde(move(pred), move(true)) == pytest.approx(fde(pred, true), abs=1e-9)


# --------------------------------------------------------------------------- lat / lon


def _final_only(err: tuple[float, float]) -> tuple[np.ndarray, np.ndarray]:
    true = np.zeros((2, 2))
    true[-1] = [10.0, -7.0]
    pred = true.copy()
    pred[-1] += err
    return pred, true


@pytest.mark.parametrize(
    ("err", "yaw", "lat", "lon"),
    [
        ((3.0, -4.0), 0.0, 4.0, 3.0),
        ((1.0, 0.0), math.pi / 2, 1.0, 0.0),  # heading +y: x error is lateral
        ((0.0, -2.0), math.pi / 2, 0.0, 2.0),  # heading +y: y error is longitudinal
        ((1.0, 1.0), math.pi / 4, 0.0, math.sqrt(2)),
        ((1.0, -1.0), math.pi / 4, math.sqrt(2), 0.0),
        ((2.0, 0.0), math.pi, 0.0, 2.0),
    ],
)
def test_fde_lat_lon_known_heading(
    err: tuple[float, float], yaw: float, lat: float, lon: float
) -> None:
    pred, true = _final_only(err)
    got_lat, got_lon = fde_lat_lon(pred, true, yaw)
    assert got_lat == pytest.approx(lat, abs=1e-12)
    assert got_lon == pytest.approx(lon, abs=1e-12)


def test_fde_lat_lon_batched_consistent_with_fde() -> None:
    rng = np.random.default_rng(1)
    pred, true = rng.normal(size=(6, T, 2)), rng.normal(size=(6, T, 2))
    yaw = rng.uniform(-math.pi, math.pi, size=6)
    lat, lon = fde_lat_lon(pred, true, yaw)
    assert lat.shape == lon.shape == (6,)
    np.testing.assert_allclose(np.hypot(lat, lon), fde(pred, true))


# --------------------------------------------------------------------------- boxes


def _box(x: float, y: float, yaw: float, length: float, width: float) -> np.ndarray:
    return np.array([x, y, yaw, length, width])


def test_boxes_overlap_hand_cases() -> None:
    a = _box(0, 0, 0, 2, 2)
    assert boxes_overlap(a, _box(1.5, 0.5, 0, 2, 2))  # overlapping
    assert boxes_overlap(a, _box(0.2, -0.1, 0.3, 0.5, 0.5))  # contained
    assert not boxes_overlap(a, _box(5, 0, 0, 2, 2))  # separated along x
    assert not boxes_overlap(a, _box(0, -3, 0, 2, 2))  # separated along y
    assert not boxes_overlap(a, _box(2, 0, 0, 2, 2))  # touching edge
    assert not boxes_overlap(a, _box(2, 2, 0, 2, 2))  # touching corner
    assert boxes_overlap(a, _box(1.999, 0, 0, 2, 2))
    # Long thin crossing boxes: no corner inside the other, still overlap.
    assert boxes_overlap(_box(0, 0, 0, 10, 0.5), _box(0, 0, math.pi / 2, 10, 0.5))


def test_boxes_overlap_rotated_aabb_trap() -> None:
    a = _box(0, 0, 0, 2, 2)
    b = _box(2.3, 2.3, math.pi / 4, 2, 2)
    # A naive axis-aligned test of the two boxes' AABBs says "overlap".
    ca, cb = _corners(a), _corners(b)
    assert np.all(cb.min(axis=0) < ca.max(axis=0)) and np.all(ca.min(axis=0) < cb.max(axis=0))
    assert not boxes_overlap(a, b)
    assert not boxes_overlap(b, a)
    # Slide it closer along the diagonal until it really overlaps.
    assert boxes_overlap(a, _box(1.6, 1.6, math.pi / 4, 2, 2))


def test_boxes_overlap_broadcasting() -> None:
    a = np.stack([_box(0, 0, 0, 2, 2), _box(10, 0, 0, 2, 2)])[:, None]  # (2, 1, 5)
    b = np.stack([_box(0.5, 0, 0, 1, 1), _box(10.5, 0, 1, 1, 1), _box(50, 0, 0, 1, 1)])[None]
    out = boxes_overlap(a, b)
    assert out.shape == (2, 3)
    np.testing.assert_array_equal(out, [[True, False, False], [False, True, False]])


def _corners(box: np.ndarray) -> np.ndarray:
    x, y, yaw, length, width = box
    u = np.array([math.cos(yaw), math.sin(yaw)]) * length / 2
    v = np.array([-math.sin(yaw), math.cos(yaw)]) * width / 2
    c = np.array([x, y])
    return np.array([c + u + v, c - u + v, c - u - v, c + u - v])  # CCW


def _cross(o: np.ndarray, a: np.ndarray, b: np.ndarray) -> float:
    return float((a[0] - o[0]) * (b[1] - o[1]) - (a[1] - o[1]) * (b[0] - o[0]))


def _segments_cross(p1: np.ndarray, p2: np.ndarray, q1: np.ndarray, q2: np.ndarray) -> bool:
    d1, d2 = _cross(q1, q2, p1), _cross(q1, q2, p2)
    d3, d4 = _cross(p1, p2, q1), _cross(p1, p2, q2)
    return d1 * d2 < 0 and d3 * d4 < 0


def _inside(pt: np.ndarray, poly: np.ndarray) -> bool:
    return all(_cross(poly[i], poly[(i + 1) % 4], pt) > 0 for i in range(4))


def _brute_force_overlap(a: np.ndarray, b: np.ndarray) -> bool:
    pa, pb = _corners(a), _corners(b)
    for i in range(4):
        for j in range(4):
            if _segments_cross(pa[i], pa[(i + 1) % 4], pb[j], pb[(j + 1) % 4]):
                return True
    return _inside(pa.mean(axis=0), pb) or _inside(pb.mean(axis=0), pa)


def test_boxes_overlap_matches_brute_force() -> None:
    rng = np.random.default_rng(42)
    n = 600
    boxes = np.stack(
        [
            rng.uniform(-4, 4, size=(2, n)),
            rng.uniform(-4, 4, size=(2, n)),
            rng.uniform(-math.pi, math.pi, size=(2, n)),
            rng.uniform(0.5, 6.0, size=(2, n)),
            rng.uniform(0.2, 3.0, size=(2, n)),
        ],
        axis=-1,
    )  # (2, n, 5)
    got = boxes_overlap(boxes[0], boxes[1])
    want = np.array([_brute_force_overlap(boxes[0, i], boxes[1, i]) for i in range(n)])
    assert 0.2 < want.mean() < 0.8  # both outcomes well represented
    np.testing.assert_array_equal(got, want)
    np.testing.assert_array_equal(boxes_overlap(boxes[1], boxes[0]), want)


# --------------------------------------------------------------------------- collisions


def _collision_scene(hit_steps: list[int | None]) -> dict[str, np.ndarray]:
    """Stationary ego at the origin; one agent far away except at ``hit_steps[b]``."""
    B, N = len(hit_steps), 2
    agent_xy = np.full((B, N, T, 2), 100.0)
    for b, k in enumerate(hit_steps):
        if k is not None:
            agent_xy[b, 1, k] = [1.0, 0.5]
    return {
        "ego_xy": np.zeros((B, T, 2)),
        "ego_yaw": np.zeros((B, T)),
        "ego_size": np.tile([4.5, 2.0], (B, 1)),
        "agent_xy": agent_xy,
        "agent_yaw": np.full((B, N, T), 0.3),
        "agent_size": np.tile([4.0, 1.8], (B, N, 1)),
        "agent_mask": np.ones((B, N, T), dtype=bool),
    }


def test_collision_rates_cumulative() -> None:
    # steps are 0-based: step k is at t = (k + 1) * 0.1 s
    scene = _collision_scene([14, 9, 10, 29, None, 0])  # t = 1.5, 1.0, 1.1, 3.0, -, 0.1
    out = collision_rates(**scene)
    assert set(out) == {1.0, 2.0, 3.0}
    np.testing.assert_array_equal(out[1.0], [False, True, False, False, False, True])
    np.testing.assert_array_equal(out[2.0], [True, True, True, False, False, True])
    np.testing.assert_array_equal(out[3.0], [True, True, True, True, False, True])
    assert collision_rate_at(**scene, horizon_s=2.0) == pytest.approx(4 / 6)
    assert collision_rate_at(**scene, horizon_s=0.3) == pytest.approx(1 / 6)


def test_collision_masked_agent_steps_never_collide() -> None:
    scene = _collision_scene([14, 14])
    scene["agent_mask"][0, 1, 14] = False
    scene["agent_mask"][1, 1, :] = False
    scene["agent_mask"][1, 1, 14] = True
    out = collision_rates(**scene)
    np.testing.assert_array_equal(out[3.0], [False, True])


def test_collision_uses_oriented_boxes() -> None:
    # Ego heading 45 deg; agent sits in the ego AABB corner but not in the ego box.
    scene = _collision_scene([None])
    scene["ego_yaw"][:] = math.pi / 4
    scene["ego_size"][:] = [2.0, 2.0]
    scene["agent_size"][:] = [0.4, 0.4]
    scene["agent_yaw"][:] = 0.0
    scene["agent_xy"][0, 0, 5] = [1.2, 1.2]
    assert not collision_rates(**scene)[3.0][0]
    scene["agent_xy"][0, 0, 5] = [0.6, 0.6]
    assert collision_rates(**scene)[3.0][0]


# --------------------------------------------------------------------------- route


def test_distance_to_polylines_hand_values() -> None:
    poly = np.array([[[[0.0, 0.0], [10.0, 0.0], [99.0, 99.0]]]])  # (1, 1, 3, 2)
    mask = np.array([[[True, True, False]]])
    pts = np.array([[[5.0, 3.0], [-3.0, 4.0], [13.0, -4.0], [10.0, 0.0]]])
    np.testing.assert_allclose(distance_to_polylines(pts, poly, mask), [[3.0, 5.0, 5.0, 0.0]])


def test_distance_to_polylines_interior_gap_and_degenerate() -> None:
    poly = np.array(
        [
            [[0.0, 0.0], [5.0, 50.0], [10.0, 0.0]],  # middle point masked -> one segment
            [[3.0, 1.0], [3.0, 1.0], [7.0, 7.0]],  # repeated point, then masked
        ]
    )[None]
    mask = np.array([[[True, False, True], [True, True, False]]])
    pts = np.array([[[5.0, 0.5], [3.0, 4.0]]])
    np.testing.assert_allclose(distance_to_polylines(pts, poly, mask), [[0.5, 3.0]])


def test_distance_to_polylines_no_valid_route_is_inf() -> None:
    poly = np.zeros((2, 2, 3, 2))
    mask = np.zeros((2, 2, 3), dtype=bool)
    mask[0, 0, 1] = True  # a single valid point is not a polyline
    mask[1, 1, :2] = True
    poly[1, 1, 1] = [4.0, 0.0]
    d = distance_to_polylines(np.array([[[1.0, 1.0]], [[1.0, 1.0]]]), poly, mask)
    assert np.isinf(d[0, 0])
    assert d[1, 0] == pytest.approx(1.0)
    assert off_route(np.zeros((2, T, 2)), poly, mask).tolist() == [True, False]


def _straight(y: float, n: int = 3) -> np.ndarray:
    return np.stack([np.linspace(-10, 40, n), np.full(n, y)], axis=-1)


def test_off_route_one_and_two_routes_with_padding() -> None:
    traj_x = np.linspace(0.5, 30.0, T)
    trajs = np.stack(
        [
            np.stack([traj_x, np.full(T, 1.0)], -1),  # 1 m from route 0: on
            np.stack([traj_x, np.full(T, 3.5)], -1),  # 1.5 m from route 1 only
            np.stack([traj_x, np.full(T, 3.5)], -1),  # same, but route 1 is padding
            np.stack([traj_x, np.where(traj_x > 20, 2.5, 0.0)], -1),  # leaves route 0
        ]
    )
    B, R, P = 4, 3, 5
    routes = np.zeros((B, R, P, 2))
    mask = np.zeros((B, R, P), dtype=bool)
    routes[:, 0, :3] = _straight(0.0)
    mask[:, 0, :3] = True
    routes[:, 0, 3:] = [[25.0, 3.5], [0.0, 3.5]]  # padding that would cover y = 3.5
    routes[:2, 1, :4] = _straight(5.0, 4)
    mask[:2, 1, :4] = True
    routes[2, 1, :4] = _straight(5.0, 4)  # same geometry, masked out
    got = off_route(trajs, routes, mask)
    np.testing.assert_array_equal(got, [False, False, True, True])
    np.testing.assert_array_equal(off_route(trajs, routes, mask, threshold_m=4.0), [False] * 4)


# --------------------------------------------------------------------------- jerk


def test_jerk_constant_acceleration_is_zero() -> None:
    xy = np.stack([5.0 * TIMES + 0.5 * 2.0 * TIMES**2, -1.0 * TIMES**2], axis=-1)
    j = jerk_from_positions(xy, DT)
    assert j.shape == (T - 3,)
    np.testing.assert_allclose(j, 0.0, atol=1e-6)
    assert mean_abs_jerk(np.full((3, T), 2.0), DT) == pytest.approx([0.0, 0.0, 0.0])


def test_jerk_known_cubic() -> None:
    c = np.array([0.7, -0.2])  # x = 0.7 t^3, y = -0.2 t^3 -> jerk (4.2, -1.2)
    xy = np.broadcast_to(TIMES[:, None] ** 3 * c, (2, T, 2))
    j = jerk_from_positions(xy, DT)
    assert j.shape == (2, T - 3)
    np.testing.assert_allclose(j, math.hypot(4.2, 1.2), rtol=1e-6)


def test_mean_abs_jerk_values() -> None:
    accel = np.stack([2.0 + 3.0 * TIMES, 2.0 - 3.0 * TIMES])
    np.testing.assert_allclose(mean_abs_jerk(accel, DT), [3.0, 3.0])
    zigzag = np.array([0.0, 1.0, 0.0, 1.0])  # |da/dt| = 10 each step
    assert mean_abs_jerk(zigzag, DT) == pytest.approx(10.0)
    with pytest.raises(ValueError):
        mean_abs_jerk(np.zeros((2, 1)))


# --------------------------------------------------------------------------- summary


def test_summarize_end_to_end() -> None:
    B = 2
    true_xy = np.broadcast_to(np.stack([10.0 * TIMES, np.zeros(T)], -1), (B, T, 2)).copy()
    pred_xy = true_xy.copy()
    pred_xy[0] += [0.0, 1.0]  # 1 m lateral everywhere
    pred_xy[1, :, 0] += 2.0  # 2 m longitudinal everywhere
    scene = _collision_scene([14, None])  # sample 0 hits at t = 1.5 s
    scene["agent_xy"][0, 1, 14] = pred_xy[0, 14] + [0.5, 0.0]
    routes = np.zeros((B, 1, 2, 2))
    routes[:, 0] = [[0.0, 0.0], [30.0, 0.0]]
    accel = np.stack([np.zeros(T), 1.0 * TIMES])
    m = summarize(
        pred_xy=pred_xy,
        pred_yaw=np.zeros((B, T)),
        true_xy=true_xy,
        true_yaw=np.zeros((B, T)),
        ego_size=scene["ego_size"],
        agent_xy=scene["agent_xy"],
        agent_yaw=scene["agent_yaw"],
        agent_size=scene["agent_size"],
        agent_mask=scene["agent_mask"],
        route_polylines=routes,
        route_mask=np.ones((B, 1, 2), dtype=bool),
        pred_accel=accel,
        off_route_threshold_m=1.5,
    )
    assert isinstance(m, PlanningMetrics)
    assert m.ade == pytest.approx(1.5)
    assert m.fde == pytest.approx(1.5)
    assert m.fde_lat == pytest.approx(0.5)
    assert m.fde_lon == pytest.approx(1.0)
    assert (m.collision_1s, m.collision_2s, m.collision_3s) == (0.0, 0.5, 0.5)
    assert m.off_route == pytest.approx(0.5)  # sample 1 ends at x = 32 m, 2 m past the route
    assert m.jerk == pytest.approx(0.5)
    d = m.as_dict()
    assert list(d) == [
        "ade",
        "fde",
        "fde_lat",
        "fde_lon",
        "collision_1s",
        "collision_2s",
        "collision_3s",
        "off_route",
        "jerk",
    ]
    assert all(isinstance(v, float) for v in d.values())


def test_box_gap_closed_forms_and_against_dense_boundaries() -> None:
    """Gap 2 m end to end, 1 m side by side, 0 touching or overlapping; random pairs agree with
    the least distance between densely sampled boundaries (and are 0 exactly where they
    overlap)."""
    ego = np.array([0.0, 0.0, 0.0, 4.0, 2.0])
    others = np.array(
        [[6.0, 0.0, 0.0, 4.0, 2.0], [0.0, 3.0, 0.0, 4.0, 2.0], [4.0, 0.0, 0.0, 4.0, 2.0],
         [0.5, 0.5, 1.0, 4.0, 2.0]]
    )  # fmt: skip
    assert np.allclose(box_gap(ego, others), [2.0, 1.0, 0.0, 0.0])
    rng = np.random.default_rng(3)
    a = np.column_stack((rng.uniform(-6, 6, (200, 2)), rng.uniform(-np.pi, np.pi, 200),
                         rng.uniform(1, 5, (200, 2))))  # fmt: skip
    b = np.column_stack((rng.uniform(-6, 6, (200, 2)), rng.uniform(-np.pi, np.pi, 200),
                         rng.uniform(1, 5, (200, 2))))  # fmt: skip
    gap = box_gap(a, b)
    assert gap.shape == (200,)
    u = np.linspace(0.0, 1.0, 200, endpoint=False)

    def boundary(box: np.ndarray) -> np.ndarray:
        c, s = np.cos(box[2]), np.sin(box[2])
        hl, hw = box[3] / 2, box[4] / 2
        corners = np.array([[hl, -hw], [hl, hw], [-hl, hw], [-hl, -hw]])
        pts = np.concatenate([p + u[:, None] * (q - p) for p, q in
                              zip(corners, np.roll(corners, -1, axis=0), strict=True)])  # fmt: skip
        return box[:2] + pts @ np.array([[c, s], [-s, c]])

    over = boxes_overlap(a, b)
    assert np.all(gap[over] == 0.0)
    for i in np.flatnonzero(~over)[:30]:
        pa, pb = boundary(a[i]), boundary(b[i])
        dense = np.sqrt(((pa[:, None] - pb[None]) ** 2).sum(-1)).min()
        assert dense - 0.05 <= gap[i] <= dense + 1e-9
