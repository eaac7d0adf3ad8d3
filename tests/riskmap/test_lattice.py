"""Frenet lattice: closed forms, boundary conditions, density, Cartesian conversion."""

from __future__ import annotations

import numpy as np
import pytest

from riskmap.context import DrivingContext
from riskmap.lattice import (
    HORIZON_S,
    T_GRID,
    LatticeConfig,
    poly_eval,
    quartic_coefficients,
    quintic_coefficients,
    sample_lattice,
)
from riskmap.synthetic import straight_road


def test_quintic_meets_both_ends() -> None:
    rng = np.random.default_rng(0)
    for _ in range(20):
        x0, v0, a0, T = rng.normal(0, 2), rng.normal(0, 1), rng.normal(0, 1), rng.uniform(1, 4)
        ends = rng.normal(0, 3, 5)
        c = quintic_coefficients(x0, v0, a0, ends, T)
        x, v, a = poly_eval(c, np.array([0.0, T]))
        np.testing.assert_allclose(x[:, 0], x0)
        np.testing.assert_allclose(v[:, 0], v0)
        np.testing.assert_allclose(a[:, 0], a0)
        np.testing.assert_allclose(x[:, 1], ends, atol=1e-9)
        np.testing.assert_allclose(v[:, 1], 0.0, atol=1e-9)
        np.testing.assert_allclose(a[:, 1], 0.0, atol=1e-9)


def test_quartic_meets_both_ends() -> None:
    rng = np.random.default_rng(1)
    v_end = rng.uniform(0, 20, 7)
    T = rng.uniform(1, 3, 7)
    c = quartic_coefficients(2.0, 8.0, -1.5, v_end, T)
    for i in range(7):
        x, v, a = poly_eval(c[i : i + 1], np.array([0.0, T[i]]))
        assert x[0, 0] == pytest.approx(2.0) and v[0, 0] == pytest.approx(8.0)
        assert a[0, 0] == pytest.approx(-1.5)
        assert v[0, 1] == pytest.approx(v_end[i], abs=1e-9)
        assert a[0, 1] == pytest.approx(0.0, abs=1e-9)


def test_quintic_is_jerk_optimal_rest_to_rest() -> None:
    # the minimum-jerk rest-to-rest profile is 10 tau^3 - 15 tau^4 + 6 tau^5
    c = quintic_coefficients(0.0, 0.0, 0.0, np.array([1.0]), 2.0)
    tau = np.linspace(0, 1, 11)
    x, _, _ = poly_eval(c, tau * 2.0)
    np.testing.assert_allclose(x[0], 10 * tau**3 - 15 * tau**4 + 6 * tau**5, atol=1e-12)


@pytest.fixture(scope="module")
def straight() -> tuple[DrivingContext, object]:
    ctx = DrivingContext.from_request(straight_road(lanes=3, ego_lane=1, ego_speed=10.0))
    return ctx, sample_lattice(ctx, 400)


def test_start_state_matched(straight) -> None:  # type: ignore[no-untyped-def]
    _, lat = straight
    np.testing.assert_allclose(lat.xy[:, 0], 0.0, atol=1e-9)
    np.testing.assert_allclose(lat.yaw[:, 0], 0.0, atol=1e-9)
    np.testing.assert_allclose(lat.v[:, 0], 10.0, atol=1e-9)


def test_end_offsets_and_speeds_reached(straight) -> None:  # type: ignore[no-untyped-def]
    _ctx, lat = straight
    np.testing.assert_allclose(lat.d[:, -1], lat.d_end, atol=1e-9)
    speed = np.isnan(lat.stop_time)
    np.testing.assert_allclose(lat.v[speed, -1], lat.v_end[speed], atol=1e-9)
    np.testing.assert_allclose(lat.a[speed, -1], 0.0, atol=1e-9)
    # stopping profiles reach standstill at their stop time and stay there
    for ts in np.unique(lat.stop_time[~speed]):
        rows = lat.stop_time == ts
        after = ts - 1e-9 <= T_GRID
        np.testing.assert_allclose(lat.v[np.ix_(rows, after)], 0.0, atol=1e-9)
    # the routes are lanes at y = 3.5 (current), 0 and 7: positions follow the Frenet offsets
    lane_y = np.array([3.5, 0.0, 7.0])[lat.route_index]
    np.testing.assert_allclose(lat.xy[:, -1, 1], lane_y - 3.5 + lat.d[:, -1], atol=1e-9)


def test_sample_density_changes_but_ranges_do_not() -> None:
    ctx = DrivingContext.from_request(straight_road(lanes=1, ego_speed=10.0))
    cfg = LatticeConfig()
    lats = {n: sample_lattice(ctx, n, cfg) for n in (100, 400, 900)}
    counts = {n: lat.count for n, lat in lats.items()}
    for n, c in counts.items():
        assert abs(c - n) / n < 0.15, counts
    for lat in lats.values():
        assert lat.d_end.min() == pytest.approx(-cfg.lateral_range)
        assert lat.d_end.max() == pytest.approx(cfg.lateral_range)
        assert lat.v_end.max() == pytest.approx(10.0 + cfg.speed_up)
        speeds = lat.v_end[np.isnan(lat.stop_time)]
        assert speeds.min() == pytest.approx(10.0 - cfg.speed_down)
    assert len(np.unique(lats[900].d_end)) > len(np.unique(lats[100].d_end))


def test_current_offset_is_always_sampled() -> None:
    doc = straight_road(lanes=1, ego_speed=0.0)
    for row in doc["ego"]["states"]:
        row[2] += 0.37  # the ego sits 0.37 m left of the centreline, stopped
    ctx = DrivingContext.from_request(doc)
    lat = sample_lattice(ctx, 400)
    keep = np.isclose(lat.d_end, 0.37)
    assert keep.any()
    # standing still and keeping the offset is feasible
    assert np.any(lat.feasible & keep & (lat.v_end == 0.0))
    # a stopped car cannot slide sideways: every feasible sample moves along its heading
    step = np.diff(lat.xy, axis=1)  # (S, 30, 2)
    dist = np.linalg.norm(step, axis=-1)
    mid = 0.5 * (lat.yaw[:, 1:] + lat.yaw[:, :-1])
    across = -step[..., 0] * np.sin(mid) + step[..., 1] * np.cos(mid)
    ok = lat.feasible
    assert np.all(np.abs(across[ok]) <= 0.05 * dist[ok] + 1e-6)


def test_curved_reference_line_cartesian_state() -> None:
    """On a circular route the d = 0, constant-speed sample follows the circle."""
    radius, v = 40.0, 8.0
    ang = np.linspace(-0.5, 2.5, 200)
    circle = np.column_stack((radius * np.sin(ang), radius * (1 - np.cos(ang))))
    doc = straight_road(lanes=1, ego_speed=v)
    doc["map"]["route"][0]["centerline"] = circle.tolist()
    # the ego's history moves along the circle with yaw = travelled angle
    t = np.round(np.arange(-15, 1) * 0.1, 10)
    a = v * t / radius
    doc["ego"]["states"] = [
        [
            float(ti),
            radius * np.sin(ai),
            radius * (1 - np.cos(ai)),
            float(ai),
            v * np.cos(ai),
            v * np.sin(ai),
        ]
        for ti, ai in zip(t, a, strict=True)
    ]
    ctx = DrivingContext.from_request(doc)
    lat = sample_lattice(ctx, 400)
    i = np.flatnonzero(np.isclose(lat.d_end, 0.0, atol=0.05) & np.isclose(lat.v_end, v, atol=0.3))[
        0
    ]
    r = np.hypot(lat.xy[i, :, 0], lat.xy[i, :, 1] - radius)
    np.testing.assert_allclose(r, radius, atol=0.05)
    np.testing.assert_allclose(lat.curvature[i, 5:-5], 1 / radius, rtol=0.1)
    assert lat.feasible[i]
    assert pytest.approx(T_GRID[-1]) == HORIZON_S


def test_round_corners_fillets_a_coarse_corner_and_keeps_straights() -> None:
    from riskmap.geometry.polyline import ReferenceLine, round_corners

    corner = np.array([[0.0, 0.0], [50.0, 0.0], [50.0, 50.0]])
    out = round_corners(corner)
    assert np.allclose(out[0], corner[0]) and np.allclose(out[-1], corner[-1])
    # the arc of radius 10 m starts 10 m before the corner: the straight before it is unchanged
    straight = out[out[:, 0] <= 40.0 + 1e-9]
    assert np.allclose(straight[:, 1], 0.0)
    # every arc point lies 10 m from the fillet's centre (40, 10)
    arc = out[(out[:, 0] > 40.0) & (out[:, 1] < 10.0)]
    assert np.allclose(np.hypot(arc[:, 0] - 40.0, arc[:, 1] - 10.0), 10.0, atol=1e-9)
    ref = ReferenceLine.from_points(corner)
    assert np.abs(ref.curvature).max() == pytest.approx(0.1, abs=0.01)
    # a dense circle (many small deflections) stays where it is (< 1 cm)
    th = np.linspace(0.0, np.pi / 2, 80)
    circle = np.stack((20 * np.cos(th), 20 * np.sin(th)), axis=-1)
    rc = round_corners(circle)
    assert np.abs(np.hypot(rc[:, 0], rc[:, 1]) - 20.0).max() < 0.01
    # short segments limit the radius: tangent points never pass a segment's midpoint
    zig = np.array([[0.0, 0.0], [2.0, 0.0], [2.0, 2.0], [4.0, 2.0]])
    rz = round_corners(zig)
    assert np.all(np.diff(rz[:, 0]) >= -1e-9) and np.all(np.diff(rz[:, 1]) >= -1e-9)


def test_a_fast_turn_keeps_feasible_samples() -> None:
    """An ego already turning beyond the comfort limit of lateral acceleration (7 m/s^2 at
    10 m/s on a 14 m radius) keeps samples that continue or ease the turn."""
    R, v = 14.0, 10.0
    th = np.linspace(-0.6, 1.4, 60)
    centre = np.array([0.0, R])
    arc = centre + R * np.stack((np.sin(th), -np.cos(th)), axis=-1)
    t = np.round(np.arange(-15, 1) * 0.1, 10)
    ang = v * t / R
    rows = [[float(tt), R * np.sin(a), R - R * np.cos(a), a, v * np.cos(a), v * np.sin(a)]
            for tt, a in zip(t, ang, strict=True)]  # fmt: skip
    doc = {
        "ego": {"length": 4.8, "width": 2.0, "states": rows},
        "agents": [],
        "map": {"route": [{"id": "r", "centerline": arc.tolist(), "speed_limit": 13.9}]},
    }
    ctx = DrivingContext.from_request(doc)
    assert abs(ctx.ego_speed * ctx.ego_yaw_rate) > LatticeConfig().max_lateral_accel
    lat = sample_lattice(ctx, 100)
    assert lat.feasible.any()
    assert np.all(lat.feasible == (lat.excess <= 0))


def test_a_lane_change_from_standstill_merges_gently() -> None:
    """Standing two lanes (7 m) from its only route line, along it: the low-speed paths merge
    over at least four times the lateral distance, never more than ~26 degrees off the line
    (over the 10 m minimum reach they turned 66 degrees and a closed-loop ego stood across a
    queue; ``random`` seed 8)."""
    doc = straight_road(lanes=3, ego_lane=2, ego_speed=0.0)
    doc["map"]["route"] = [dict(doc["map"]["lanes"][0], speed_limit=13.9)]
    ctx = DrivingContext.from_request(doc)
    lat = sample_lattice(ctx, 400)
    far = np.abs(lat.d_end - ctx.routes[0].origin_frenet[1]) > 5.0
    assert far.sum() > 50 and lat.feasible[far].any()
    assert np.abs(lat.yaw[far]).max() < np.arctan(1.875 / 4.0) + 0.02


def _standing_in_a_tight_right_turn(behind: float) -> DrivingContext:
    """A car standing on the line of a right turn of radius 6.7 m (0.15 1/m), its heading
    ``behind`` rad to the left of the line's there; no agents."""
    radius = 6.7
    approach = np.stack((np.linspace(-30.0, 0.0, 16), np.zeros(16)), axis=-1)
    phi = np.linspace(0.0, np.pi / 2, 24)[1:]
    arc = np.stack((radius * np.sin(phi), radius * (np.cos(phi) - 1.0)), axis=-1)
    down = np.stack((np.full(30, radius), -radius - np.linspace(1.0, 80.0, 30)), axis=-1)
    line = np.concatenate((approach, arc, down)).tolist()
    x0, y0 = radius * np.sin(behind), radius * (np.cos(behind) - 1.0)
    states = [[-0.1 * k, x0, y0, 0.0, 0.0, 0.0] for k in range(10, -1, -1)]
    doc = {
        "request_id": "tight-turn",
        "ego": {"length": 4.7, "width": 1.8, "states": states},
        "agents": [],
        "map": {"route": [{"id": "turn", "centerline": line, "speed_limit": 13.9}]},
    }
    return DrivingContext.from_request(doc)


@pytest.mark.parametrize("num_samples", [100, 400])
def test_standing_behind_the_heading_of_a_tight_turn_leaves_moving_samples(
    num_samples: int,
) -> None:
    """0.67 rad behind the line's heading in a 0.15 1/m turn (closed loop, ``grid`` seed 29
    with lag: the car stood 13 s there once the crosswalk ahead cleared). With the shortest
    merge alone every moving path turned at 0.35-0.8 1/m: none was within the 0.25 limit at
    100 samples. Longer reaches, and wheels steered before the car moves, leave moving samples
    within every limit, which start along the current heading."""
    ctx = _standing_in_a_tight_right_turn(0.67)
    assert abs(ctx.routes[0].origin_state[2] + 0.67) < 0.01
    lat = sample_lattice(ctx, num_samples)
    moving = lat.feasible & (lat.v_end > 0)
    assert moving.sum() >= 0.1 * (lat.v_end > 0).sum()
    cfg = LatticeConfig()
    assert np.abs(lat.curvature[moving]).max() <= cfg.max_curvature + 1e-9
    assert np.allclose(lat.yaw[moving, 0], 0.0, atol=1e-6)
    # and the faster of them are through most of the turn (the exit leg heads -pi/2) in 3 s
    assert lat.yaw[moving, -1].min() < -1.2
