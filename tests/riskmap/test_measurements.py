"""Raw measurements: d_sdf, d_tl and red-light exclusion, d_ref, and P_col against Monte-Carlo."""

from __future__ import annotations

import math

import numpy as np
import pytest

import riskmap.measurements as meas
from riskmap.context import DrivingContext
from riskmap.lattice import Lattice, sample_lattice
from riskmap.measurements import (
    D_SDF_MAX,
    D_TL_NONE,
    STOP_LINE_OVERLAP_M,
    WEDGE_H_MAX,
    WEDGE_NH,
    WEDGE_NW,
    binding_stop_lines,
    braking_extrapolation,
    collision_octagon,
    collision_probability,
    ctx_agent_yaw,
    gaussian_mass_in_polygons,
    light_distance,
    measure,
    wedge_table,
)
from riskmap.metrics import boxes_overlap
from riskmap.planner import plan
from riskmap.prediction import Prediction, constant_velocity
from riskmap.synthetic import straight_road


def _measure(doc):  # type: ignore[no-untyped-def]
    ctx = DrivingContext.from_request(doc)
    lat = sample_lattice(ctx, 400)
    return ctx, lat, measure(ctx, lat, constant_velocity(ctx))


def test_sample_through_an_obstacle_gets_negative_sdf() -> None:
    _ctx, lat, m = _measure(
        straight_road(lanes=1, ego_speed=10.0, obstacles=[(25.0, 0.0, 4.5, 2.0)])
    )
    through = (np.abs(lat.d_end) < 0.3) & (lat.v_end > 9.0) & np.isnan(lat.stop_time)
    through &= lat.feasible  # infeasible samples are not measured (they read D_SDF_MAX)
    assert through.any()
    assert np.all(m.d_sdf[through].min(axis=1) < 0.0)
    # samples that stop well before the car stay clear of it
    stop_short = lat.stop_time == 1.0
    assert np.all(m.d_sdf[stop_short].min(axis=1) > 0.0)
    # the far end of the road has no obstacle within reach: clipped value
    assert m.d_sdf.max() == pytest.approx(D_SDF_MAX)


def test_sdf_is_the_footprint_distance() -> None:
    # obstacle 1.5 m to the left of a standing ego (ego half width 1 m): about 0.5 m minus the
    # circle model's excess over the box width
    doc = straight_road(lanes=1, ego_speed=0.0, obstacles=[(0.0, 3.0, 4.0, 1.0)])
    _ctx, lat, m = _measure(doc)
    still = np.isclose(lat.d_end, 0.0) & (lat.v_end == 0.0) & np.isnan(lat.stop_time)
    radius = np.hypot(4.8 / 6, 1.0)  # 3 circles of a 4.8 x 2.0 box
    np.testing.assert_allclose(m.d_sdf[still], 2.5 - radius, atol=1e-6)


@pytest.mark.parametrize("state", ["red", "yellow"])
def test_crossing_a_red_or_yellow_stop_line_is_flagged(state: str) -> None:
    _ctx, lat, m = _measure(straight_road(lanes=1, ego_speed=10.0, lights=[(30.0, state)]))
    front_end = lat.xy[:, -1, 0] + 2.4 * np.cos(lat.yaw[:, -1])
    crossing = front_end > 30.0 + 0.01
    assert crossing.any() and (~crossing).any()
    assert np.all(m.crosses_red[crossing])
    assert np.all(m.d_tl[crossing, -1] < 0.0)
    # before the line d_tl is the remaining distance of the front (feasible samples: the
    # infeasible ones include cars that turn across the lane while stopping)
    front_y = lat.xy[:, -1, 1] + 2.4 * np.sin(lat.yaw[:, -1])
    # the stop line spans the lane, extended by the ego's half width less the overlap
    beside = np.abs(front_y) <= 1.75 + (1.0 - STOP_LINE_OVERLAP_M)
    ahead = ~crossing & lat.feasible & beside
    assert ahead.sum() > 20
    assert np.all(m.d_tl[~crossing & ~beside, -1] == D_TL_NONE)
    np.testing.assert_allclose(m.d_tl[ahead, -1], 30.0 - front_end[ahead], atol=1e-6)


def test_a_plan_cannot_slip_past_the_end_of_a_red_line() -> None:
    """A one-lane red line 20 m ahead: a sample drifting to the lane edge crosses it with its
    front's centre 0.65 m beyond the line's end (the edge of the front still over the line)
    and is flagged like the one straight through; one in the next lane's centre is not."""
    ctx = DrivingContext.from_request(
        straight_road(lanes=1, ego_speed=8.0, lights=[(2.4 + 20.0, "red")])
    )
    t = np.arange(1, 31) * 0.1
    x = 8.0 * t  # 24 m in 3 s: the front crosses the line
    lateral = np.stack((np.zeros(30), -2.57 * t / 3.0, np.full(30, -3.5)))  # (3, 30)
    xy = np.stack((np.broadcast_to(x, (3, 30)), lateral), axis=-1)
    yaw = np.zeros((3, 30))
    yaw[1] = np.arctan2(-2.57 / 3.0, 8.0)
    _, crosses = light_distance(ctx, xy, yaw, np.full((3, 30), 8.0))
    assert crosses.tolist() == [True, True, False]


@pytest.mark.parametrize("neighbour", [None, "green"])
def test_a_red_lane_line_does_not_reach_over_the_green_lane_beside_it(
    neighbour: str | None,
) -> None:
    """Lane 0's red line ends at y = 1.75; a sample with its front's centre at y = 2.4 (0.65 m
    beyond the end) crosses it when nothing continues the bar there (an open end: the front's
    edge is still over the line), but not when lane 1's green line continues it: there it
    crosses on green (in a city network an ego 1 m off its lane's centre stood 19 s before the
    red line of the lane beside its own)."""
    doc = straight_road(lanes=2, ego_speed=8.0, lights=[(22.4, "red")])
    lights = [{"id": "R", "stop_line": [[22.4, -1.75], [22.4, 1.75]], "state": "red"}]
    if neighbour:
        lights.append({"id": "G", "stop_line": [[22.4, 1.75], [22.4, 5.25]], "state": neighbour})
    doc["map"]["traffic_lights"] = lights
    ctx = DrivingContext.from_request(doc)
    t = np.arange(1, 31) * 0.1
    xy = np.stack((8.0 * t, np.full(30, 2.4)), axis=-1)[None]  # (1, 30, 2)
    _, crosses = light_distance(ctx, xy, np.zeros((1, 30)), np.full((1, 30), 8.0))
    assert bool(crosses[0]) is (neighbour is None)


def test_green_and_unknown_lights_are_not_constraints() -> None:
    for state in ("green", "unknown"):
        _, _, m = _measure(straight_road(lanes=1, ego_speed=10.0, lights=[(30.0, state)]))
        assert not m.crosses_red.any()
        assert np.all(m.d_tl == D_TL_NONE)


def test_a_line_too_close_to_stop_for_does_not_bind() -> None:
    # 12 m/s with the line 6 m ahead of the front: stopping needs 12 m at 6 m/s^2
    _, _, m = _measure(straight_road(lanes=1, ego_speed=12.0, lights=[(2.4 + 6.0, "red")]))
    assert not m.crosses_red.any()
    assert np.any(m.d_tl < 0)  # still measured, and costly through the risk channel


def test_d_ref_is_the_distance_to_the_closest_route_line() -> None:
    _ctx, lat, m = _measure(straight_road(lanes=2, ego_speed=10.0))
    y = lat.xy[:, 1:, 1]
    expected = np.minimum(np.abs(y), np.abs(y - 3.5))
    np.testing.assert_allclose(m.d_ref, expected, atol=1e-6)


# ------------------------------------------------------------------------------ collisions
def _pose_lattice(xy: np.ndarray, yaw: np.ndarray) -> Lattice:
    """A Lattice holding given poses (S, 30) at t = 0.1..3 (row 0 = t 0 is a copy)."""
    S = xy.shape[0]
    full_xy = np.concatenate((xy[:, :1], xy), axis=1)
    full_yaw = np.concatenate((yaw[:, :1], yaw), axis=1)
    z = np.zeros((S, 31))
    return Lattice(
        xy=full_xy,
        yaw=full_yaw,
        v=z,
        a=z,
        curvature=z,
        jerk=z,
        s=z,
        d=z,
        route_index=np.zeros(S, dtype=np.int64),
        d_end=np.zeros(S),
        v_end=np.zeros(S),
        stop_time=np.full(S, np.nan),
        feasible=np.ones(S, dtype=bool),
        excess=np.zeros(S),
        grid=(S, 1),
    )


def _ctx_with_agents(sizes: np.ndarray, yaws: np.ndarray) -> DrivingContext:
    agents = [
        {
            "id": f"a{i}",
            "x": 50.0 + 10 * i,
            "y": 20.0,
            "vx": 0.0,
            "yaw": float(yaws[i]),
            "length": float(sizes[i, 0]),
            "width": float(sizes[i, 1]),
        }
        for i in range(len(sizes))
    ]
    return DrivingContext.from_request(straight_road(lanes=1, agents=agents))


def test_p_col_centred_on_the_ego_is_one_and_far_away_is_zero() -> None:
    ctx = _ctx_with_agents(np.array([[4.5, 1.9]]), np.array([0.0]))
    mu = np.zeros((1, 1, 30, 2))
    mu[0, 0, :, 0] = np.linspace(0, 60, 30)  # the agent's mean rides on the ego's points
    pred = Prediction(
        mu=mu, sigma=np.full((1, 1, 30, 2), 0.3), rho=np.zeros((1, 1, 30)), probs=np.ones((1, 1))
    )
    on = _pose_lattice(mu[0, 0][None], np.zeros((1, 30)))
    far = _pose_lattice(mu[0, 0][None] + np.array([0.0, 40.0]), np.zeros((1, 30)))
    assert np.all(collision_probability(ctx, pred, on) > 0.99)
    assert np.all(collision_probability(ctx, pred, far) < 1e-6)


def test_p_col_matches_monte_carlo_on_random_configurations() -> None:
    rng = np.random.default_rng(42)
    N, M, S, T = 3, 2, 6, 30
    sizes = np.column_stack((rng.uniform(0.6, 5.0, N), rng.uniform(0.6, 2.2, N)))
    ctx = _ctx_with_agents(sizes, rng.uniform(-np.pi, np.pi, N))
    ego_xy = rng.uniform(-7, 7, (S, T, 2))
    ego_yaw = rng.uniform(-np.pi, np.pi, (S, T))
    mu = rng.uniform(-7, 7, (N, M, T, 2))
    sigma = rng.uniform(0.15, 2.5, (N, M, T, 2))
    rho = rng.uniform(-0.9, 0.9, (N, M, T))
    probs = rng.dirichlet(np.ones(M), N)
    pred = Prediction(mu=mu, sigma=sigma, rho=rho, probs=probs)
    lat = _pose_lattice(ego_xy, ego_yaw)
    p = collision_probability(ctx, pred, lat)  # (S, T)

    # Monte-Carlo of the same event: oriented boxes overlap (separating axes), agents drawn
    # from their mixtures independently, headings as the planner takes them
    K = 4000
    headings = pred.headings(ctx_agent_yaw(ctx))  # (N, M, T)
    free = np.ones((S, T, K), dtype=bool)
    for n in range(N):
        mode = rng.choice(M, size=(T, K), p=probs[n])
        z = rng.standard_normal((T, K, 2))
        m_mu = mu[n, mode, np.arange(T)[:, None]]  # (T, K, 2)
        sx = sigma[n, mode, np.arange(T)[:, None], 0]
        sy = sigma[n, mode, np.arange(T)[:, None], 1]
        r = rho[n, mode, np.arange(T)[:, None]]
        x = m_mu[..., 0] + sx * z[..., 0]
        y = m_mu[..., 1] + sy * (r * z[..., 0] + np.sqrt(1 - r**2) * z[..., 1])
        hd = headings[n, mode, np.arange(T)[:, None]]
        agent = np.stack((x, y, hd, np.full_like(x, sizes[n, 0]), np.full_like(x, sizes[n, 1])), -1)
        ego = np.concatenate(
            (ego_xy, ego_yaw[..., None], np.full((S, T, 1), 4.8), np.full((S, T, 1), 2.0)), -1
        )
        free &= ~boxes_overlap(ego[:, :, None, :], agent[None])
    mc = 1.0 - free.mean(axis=-1)
    # 4000 draws: standard error <= 0.008; the integration itself is within ~0.012
    assert np.max(np.abs(p - mc)) < 0.02 + 3 * 0.008
    assert np.mean(np.abs(p - mc)) < 0.008  # about the Monte-Carlo noise itself
    assert p.max() > 0.3 and p.min() < 0.01  # the configurations are not all trivial


def test_polygon_mass_of_a_large_polygon_and_of_a_half_plane_like_box() -> None:
    cov = np.array([[[1.0, 0.3], [0.3, 0.5]]])
    big = collision_octagon((50.0, 50.0), np.array([[1.0, 1.0]]), np.array([0.3]))
    assert gaussian_mass_in_polygons(np.zeros((1, 2)), cov, big)[0] == pytest.approx(1.0, abs=1e-6)
    # a box whose edge passes through the mean holds half the mass (x >= 0 half)
    box = np.array([[[0.0, -40.0], [40.0, -40.0], [40.0, 40.0], [0.0, 40.0]]])
    assert gaussian_mass_in_polygons(np.zeros((1, 2)), cov, box)[0] == pytest.approx(0.5, abs=1e-3)


def test_the_owen_t_table_matches_its_closed_forms() -> None:
    # T(h, infinity) = Phi(-h) / 2 and T(0, u) = arctan(u) / 2 pi; T(h, 1) = Phi(h) Phi(-h) / 2
    table = wedge_table().astype(np.float64)
    h = np.linspace(0.0, WEDGE_H_MAX, WEDGE_NH)
    phi = 0.5 * np.array([math.erfc(x / math.sqrt(2.0)) for x in h])  # Phi(-h)
    np.testing.assert_allclose(table[:, -1], 0.5 * phi, atol=2e-6)
    w = np.linspace(0.0, 1.0, WEDGE_NW)
    np.testing.assert_allclose(table[0], np.arctan2(w, 1.0 - w) / (2 * np.pi), atol=2e-6)
    j = (WEDGE_NW - 1) // 2  # w = 1/2: u = 1
    np.testing.assert_allclose(table[:, j], 0.5 * phi * (1.0 - phi), atol=2e-6)


def test_polygon_mass_matches_monte_carlo_across_scales() -> None:
    # tiny, comparable and huge Gaussians against random octagons, means inside, on the edge
    # and outside
    rng = np.random.default_rng(3)
    K, draws = 60, 200_000
    half = np.column_stack((rng.uniform(0.3, 2.5, K), rng.uniform(0.3, 1.1, K)))
    octagons = collision_octagon((2.4, 1.0), half, rng.uniform(-np.pi, np.pi, K))
    mean = rng.uniform(-5.0, 5.0, (K, 2))
    scale = np.exp(rng.uniform(np.log(0.05), np.log(4.0), (K, 2)))
    rho = rng.uniform(-0.95, 0.95, K)
    cov = np.empty((K, 2, 2))
    cov[:, 0, 0], cov[:, 1, 1] = scale[:, 0] ** 2, scale[:, 1] ** 2
    cov[:, 0, 1] = cov[:, 1, 0] = rho * scale[:, 0] * scale[:, 1]
    p = gaussian_mass_in_polygons(mean, cov, octagons)
    for k in range(K):
        x = rng.standard_normal((draws, 2)) @ np.linalg.cholesky(cov[k]).T + mean[k]
        v = octagons[k]
        e = np.roll(v, -1, axis=0) - v
        left = e[None, :, 0] * (x[:, None, 1] - v[None, :, 1]) - e[None, :, 1] * (
            x[:, None, 0] - v[None, :, 0]
        )
        mc = np.all(left >= 0.0, axis=1).mean()
        assert abs(p[k] - mc) < 0.004, (k, p[k], mc)  # MC standard error <= 0.0011
    assert p.min() < 0.01 and p.max() > 0.99 and np.any((p > 0.2) & (p < 0.8))


def test_the_collision_octagon_is_the_minkowski_sum_of_the_boxes() -> None:
    rng = np.random.default_rng(4)
    K = 500
    half = np.column_stack((rng.uniform(0.3, 2.5, K), rng.uniform(0.3, 1.1, K)))
    yaw = np.concatenate((rng.uniform(-4.0, 4.0, K - 9), np.arange(-4, 5) * np.pi / 2))
    octagons = collision_octagon((2.4, 1.0), half, yaw)
    # support function of the sum = sum of the boxes' support functions, in every direction
    th = np.linspace(0.0, 2 * np.pi, 90, endpoint=False)
    d = np.stack((np.cos(th), np.sin(th)), axis=-1)  # (D, 2)
    ego = 2.4 * np.abs(d[:, 0]) + 1.0 * np.abs(d[:, 1])
    c, s = np.cos(yaw)[:, None], np.sin(yaw)[:, None]
    along = d[None, :, 0] * c + d[None, :, 1] * s  # directions in the agent's axes
    across = -d[None, :, 0] * s + d[None, :, 1] * c
    agent = half[:, :1] * np.abs(along) + half[:, 1:] * np.abs(across)
    np.testing.assert_allclose((octagons @ d.T).max(axis=1), ego[None] + agent, atol=1e-9)
    # counter-clockwise: non-negative turn at every vertex
    e = np.roll(octagons, -1, axis=1) - octagons
    turn = e[..., 0] * np.roll(e, -1, axis=1)[..., 1] - e[..., 1] * np.roll(e, -1, axis=1)[..., 0]
    assert np.all(turn >= -1e-9)


@pytest.mark.parametrize("behind", [1.0, 10.0])
def test_a_red_line_behind_the_ego_is_ignored(behind: float) -> None:
    # the ego's front (x = 2.4) is already past a red stop line
    _, _, m = _measure(straight_road(lanes=1, ego_speed=0.0, lights=[(2.4 - behind, "red")]))
    assert not m.crosses_red.any()
    assert np.all(m.d_tl == D_TL_NONE)


def test_a_stop_line_along_the_ego_heading_is_ignored() -> None:
    doc = straight_road(lanes=1, ego_speed=10.0)
    doc["map"]["traffic_lights"] = [
        {"id": "side", "stop_line": [[5.0, 3.0], [20.0, 3.0]], "state": "red"}
    ]
    _, _, m = _measure(doc)
    assert not m.crosses_red.any() and np.all(m.d_tl == D_TL_NONE)


def test_braking_extrapolation_stops_a_braking_agent_where_its_deceleration_takes_it() -> None:
    agents = [
        {"id": "brakes", "x": 30.0, "y": 0.0, "vx": 6.0},
        {"id": "steady", "x": 30.0, "y": 3.5, "vx": 6.0},
        {"id": "lost", "x": 30.0, "y": 7.0, "vx": 6.0},
    ]
    doc = straight_road(lanes=3, agents=agents)
    for a in doc["agents"]:
        if a["id"] != "steady":  # 3 m/s^2 of braking in the history
            for row in a["states"]:
                row[1] = 30.0 + 6.0 * row[0] - 1.5 * row[0] ** 2
                row[4] = 6.0 - 3.0 * row[0]
        if a["id"] == "lost":
            a["states"] = a["states"][:10]  # last seen 0.6 s ago
    ctx = DrivingContext.from_request(doc)
    end, vel, braking = braking_extrapolation(ctx)
    order = [ctx.agent_ids.index(i) for i in ("brakes", "steady", "lost")]
    assert braking[order].tolist() == [True, False, False]
    b = order[0]
    np.testing.assert_allclose(end[b], [30.0 + 6.0**2 / (2 * 3.0), 0.0], atol=0.05)
    np.testing.assert_allclose(vel[b], [0.0, 0.0], atol=1e-9)


def test_blocked_evaluation_equals_one_pass(monkeypatch: pytest.MonkeyPatch) -> None:
    """P_col and d_sdf bound their temporaries by evaluating blocks of samples and of pairs;
    with blocks of a few elements (dozens of blocks) the result is the one-block result."""
    rng = np.random.default_rng(5)
    agents = [
        {"id": f"a{j}", "x": float(rng.uniform(-10, 60)), "y": float(rng.uniform(-1, 5)),
         "vx": float(rng.uniform(0, 12))}
        for j in range(12)
    ]  # fmt: skip
    doc = straight_road(
        lanes=2, ego_speed=9.0, agents=agents, obstacles=[(30.0, 3.5, 4.5, 2.0), (45, 0, 3, 2)]
    )
    ctx = DrivingContext.from_request(doc)
    lat = sample_lattice(ctx, 400)
    pred = constant_velocity(ctx)
    xy, yaw = lat.xy[:, 1:], lat.yaw[:, 1:]
    p_one = collision_probability(ctx, pred, lat)
    sdf_one = meas.obstacle_distance(ctx, xy, yaw)
    assert p_one.max() > 0.5 and sdf_one.min() < 0.0  # both measurements have work to do
    monkeypatch.setattr(meas.blocks, "BLOCK_ELEMENTS", 4000)
    monkeypatch.setattr(meas.collision, "PAIR_BLOCK", 50)
    assert len(meas.row_blocks(lat.count, 30 * 12)) > 20
    np.testing.assert_allclose(collision_probability(ctx, pred, lat), p_one, rtol=0, atol=1e-12)
    np.testing.assert_array_equal(meas.obstacle_distance(ctx, xy, yaw), sdf_one)


def test_row_blocks_cover_every_row_once_within_the_budget() -> None:
    blocks = meas.row_blocks(1000, 7, 100)
    assert [b.start for b in blocks] == list(range(0, 1000, 14)) and blocks[-1].stop == 1000
    assert meas.row_blocks(3, 10**9, 100) == [slice(0, 1), slice(1, 2), slice(2, 3)]  # a row each
    assert meas.row_blocks(0, 5) == []


@pytest.mark.parametrize(("y_end", "binds"), [(0.55, False), (-0.3, True)])
def test_a_red_line_no_route_line_crosses_does_not_bind(y_end: float, binds: bool) -> None:
    """A red line beside the ego's lane, its near end 0.55 m from the route line (the line of
    an oncoming lane next to the ego's exit): extended by the ego's half width it would reach
    the straight sample's path, but no route line crosses it, so it is another lane's line and
    never binds (an ego turning out of a junction stood there until it was hit; closed loop,
    ``generated`` seed 89). Moved to cross the route line, the same line binds."""
    doc = straight_road(lanes=1, ego_speed=8.0)
    doc["map"]["traffic_lights"] = [
        {"id": "R", "stop_line": [[22.4, y_end], [22.4, y_end + 3.0]], "state": "red"}
    ]
    ctx = DrivingContext.from_request(doc)
    t = np.arange(1, 31) * 0.1
    xy = np.stack((8.0 * t, np.zeros(30)), axis=-1)[None]  # (1, 30, 2) straight through
    _, crosses = light_distance(ctx, xy, np.zeros((1, 30)), np.full((1, 30), 8.0))
    assert bool(crosses[0]) is binds


def test_the_red_line_of_the_lane_the_ego_is_in_binds_off_its_route_line() -> None:
    """The ego in lane 2, its only route line lane 0 (a lane change pending), a red line across
    lane 2 alone: no route line crosses it, but the ego's own lane (a map lane) does, so it
    binds (with the route lines alone the ego ran it; closed loop, ``random`` seed 8)."""
    doc = straight_road(lanes=3, ego_lane=2, ego_speed=8.0)
    lanes = {r["id"]: r for r in doc["map"]["route"]} | {r["id"]: r for r in doc["map"]["lanes"]}
    doc["map"]["route"] = [dict(lanes["lane0"], speed_limit=13.9)]
    doc["map"]["lanes"] = [
        {"id": k, "centerline": lanes[k]["centerline"]} for k in ("lane1", "lane2")
    ]
    y2 = 2 * 3.5
    doc["map"]["traffic_lights"] = [
        {"id": "R", "stop_line": [[22.4, y2 - 1.75], [22.4, y2 + 1.75]], "state": "red"}
    ]
    ctx = DrivingContext.from_request(doc)
    t = np.arange(1, 31) * 0.1
    xy = np.stack((8.0 * t, np.zeros(30)), axis=-1)[None]  # straight on in its own lane
    _, crosses = light_distance(ctx, xy, np.zeros((1, 30)), np.full((1, 30), 8.0))
    assert bool(crosses[0])


@pytest.mark.parametrize(("lane1_state", "binds"), [("red", True), ("green", False)])
def test_a_lane_change_across_another_lanes_red_line_is_held_at_it(
    lane1_state: str, binds: bool
) -> None:
    """The ego in lane 0, its route line lane 2 (the turn lane two lanes over), lights per lane:
    its own and the route's green, lane 1's red. A sample merging across lane 1 at the line
    crosses lane 1's red line within its span: it binds there although neither a route line nor
    the ego's lane crosses it (the ego crossed a straight lane's red line merging into the turn
    pocket at the line; closed loop, ``turns`` seed 11). Green, the same sample may go; and a
    sample staying in lane 0 never meets lane 1's line (no extension over the lane beside)."""
    doc = straight_road(lanes=3, ego_lane=0, ego_speed=6.0)
    lanes = {r["id"]: r for r in doc["map"]["route"]} | {r["id"]: r for r in doc["map"]["lanes"]}
    doc["map"]["route"] = [dict(lanes["lane2"], speed_limit=13.9)]
    doc["map"]["lanes"] = [{"id": k, "centerline": lanes[k]["centerline"]} for k in ("lane1",)]
    x_line, w = 14.4, 3.5
    doc["map"]["traffic_lights"] = [
        {"id": f"L{i}", "stop_line": [[x_line, i * w - w / 2], [x_line, i * w + w / 2]],
         "state": state}
        for i, state in enumerate(("green", lane1_state, "green"))
    ]  # fmt: skip
    ctx = DrivingContext.from_request(doc)
    t = np.arange(1, 31) * 0.1
    x = 6.0 * t
    y = 2 * w * np.clip((x - 2.0) / 20.0, 0.0, 1.0)  # (30,) from lane 0 to lane 2 over 20 m
    merge = np.stack((x, y), axis=-1)[None]  # front at the line: y about 3.5 (lane 1)
    yaw = np.full((1, 30), np.arctan2(2 * w, 20.0))
    stay = np.stack((x, np.zeros(30)), axis=-1)[None]
    speed = np.full((1, 30), 6.0)
    _, crosses = light_distance(ctx, np.concatenate((merge, stay)),
                                np.concatenate((yaw, np.zeros((1, 30)))),
                                np.concatenate((speed, speed)))  # fmt: skip
    assert bool(crosses[0]) is binds
    assert not bool(crosses[1])
    # not a stop ahead of the ego (the risk heads' stop gap): only where a sample crosses it
    assert binding_stop_lines(ctx) == []


@pytest.mark.parametrize("past", [0.05, 0.3])
def test_a_slow_ego_just_past_a_red_line_holds(past: float) -> None:
    """Creeping at 0.3 m/s with its front ``past`` m over a red line (a creep, or position
    noise that put it there): the line still binds, so samples that move on, speed up or end
    moving are excluded and the plan holds (the line counted as behind the front and a
    replanned creep crossed on red; closed loop, turns seed 3 under lag)."""
    x_line = 2.4 - past  # the front is at x = 2.4
    doc = straight_road(lanes=1, ego_speed=0.3, lights=[(x_line, "red")])
    ctx = DrivingContext.from_request(doc)
    result = plan(ctx, num_samples=100)
    front = result.trajectory[:, 1] + 2.4
    assert front.max() <= 2.4 + 0.05 and result.trajectory[-1, 4] <= 0.05
    # a fast ego past the line is through it: the line no longer binds
    fast = DrivingContext.from_request(
        straight_road(lanes=1, ego_speed=8.0, lights=[(x_line, "red")])
    )
    assert (
        not plan(fast, num_samples=100).warnings
        and plan(fast, num_samples=100).trajectory[-1, 4] > 5.0
    )
