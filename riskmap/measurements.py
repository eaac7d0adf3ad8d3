"""Raw measurements at every sample point (paper III-D), ego frame, t = 0.1 ... 3.0 s.

For S lattice samples and T = 30 steps:

- ``d_ref`` (S, T) m: distance from the ego box centre to the closest route centreline (each
  line extended straight beyond its ends).
- ``d_sdf`` (S, T) m: signed distance from the ego's multi-circle footprint to the closest static
  obstacle polygon, negative when a circle penetrates it; clipped at ``D_SDF_MAX`` (farther
  obstacles are reported as ``D_SDF_MAX``).
- ``d_tl`` (S, T) m: signed distance from the ego's front to the stop line of a red or yellow
  light on the sample's way, positive before the line and negative once crossed; ``D_TL_NONE``
  where no such line is on the way. "On the way": the front point's projection falls within the
  stop line (extended by ``STOP_LINE_MARGIN`` each side) and the sample has not passed beside it.
- ``p_col`` (S, T): probability that the ego box overlaps any agent's box at that step, under
  the agents' predicted SeqMVN mixtures (both footprints counted exactly: the set of agent
  centres that collide is the Minkowski sum of the two boxes, an octagon, and the Gaussian mass
  in it is integrated numerically). Agents combine as independent: 1 - prod(1 - P_agent).
- ``accel`` (S, T) m/s^2, ``yaw_rate`` (S, T) rad/s, ``speed`` (S, T) m/s: smoothness and speed.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from riskmap.context import DrivingContext
from riskmap.geometry.footprint import CircleFootprint
from riskmap.geometry.polygon import pad_polygons, signed_distance
from riskmap.lattice import Lattice
from riskmap.prediction import Prediction
from riskmap.types import NDArrayBool, NDArrayF64

D_SDF_MAX = 3.0  # m (the hand-set risk there is 2 * exp(-6) = 0.005)
D_TL_NONE = 100.0  # m
STOP_LINE_MARGIN = 0.5  # m
STOP_LINE_MIN_FACING = 0.5  # cos of the largest angle between the ego heading and a line normal
GATE_SIGMAS = 3.5  # agent Gaussians are ignored beyond this many sigmas from the footprint
RED, YELLOW = 0, 1  # LIGHT_STATES codes
STOP_DECEL = {RED: 6.0, YELLOW: 3.0}  # m/s^2: a line is binding when the ego can stop before it
# a binding line excludes samples whose front comes nearer than this (or, for an ego already
# nearer, that move its front on by more than STOP_LINE_CREEP_M): a stopped ego waits short of
# the line instead of creeping onto it cycle after cycle
STOP_LINE_BUFFER_M = 0.3
STOP_LINE_CREEP_M = 0.02
_GL_X, _GL_W = np.polynomial.legendre.leggauss(6)  # 6 nodes: ~0.006 from 8 nodes
PRUNE_Z = 3.3  # a polygon farther than this many sigmas (whitened) holds < 5e-4
FAR_EDGE_Z = 6.0  # beyond this the radial integrand is 1 to within 1.5e-8


@dataclass
class Measurements:
    """Raw measurements of S samples over T = 30 steps (see the module docstring)."""

    d_ref: NDArrayF64
    d_sdf: NDArrayF64
    d_tl: NDArrayF64
    p_col: NDArrayF64
    accel: NDArrayF64
    yaw_rate: NDArrayF64
    speed: NDArrayF64
    crosses_red: NDArrayBool  # (S,) crosses a binding red/yellow stop line


# --------------------------------------------------------------------------------------------
def reference_distance(ctx: DrivingContext, lat: Lattice) -> NDArrayF64:
    """d_ref (S, T): distance of each sample point to the closest route centreline, m.

    On its own line a sample's distance is its Frenet offset |d|. For every other line the point
    is projected by Newton steps starting from the arc length it would have if the lines were
    parallel (the other line's start arc length plus the distance travelled), which is exact
    for the usual neighbouring lanes and a local projection otherwise.
    """
    xy = lat.xy[:, 1:]
    best = np.abs(lat.d[:, 1:])
    if len(ctx.routes) == 1:
        return best
    travelled = lat.s[:, 1:] - lat.s[:, :1]
    for q, ref in enumerate(ctx.routes):
        rows = np.flatnonzero(lat.route_index != q)
        s0_q, _ = ref.project_brute(np.zeros((1, 2)))
        _, d_q = ref.refine(xy[rows], s0_q[0] + travelled[rows], iterations=2)
        best[rows] = np.minimum(best[rows], np.abs(d_q))
    return best


def obstacle_distance(
    ctx: DrivingContext, xy: NDArrayF64, yaw: NDArrayF64, skip: NDArrayBool | None = None
) -> NDArrayF64:
    """d_sdf (S, T): signed distance of the ego's circles to static obstacles, clipped.

    Args:
        xy: (S, T, 2) ego centres; yaw: (S, T) rad (ego frame).
        skip: (S,) samples not to evaluate (they read ``D_SDF_MAX``), e.g. infeasible ones.
    """
    S, T = yaw.shape
    out = np.full((S, T), D_SDF_MAX)
    if not ctx.obstacles:
        return out
    fp = CircleFootprint.for_box(float(ctx.ego_size[0]), float(ctx.ego_size[1]))
    polys, _ = pad_polygons(ctx.obstacles)  # (O, V, 2)
    centre = polys.mean(axis=1)  # (O, 2)
    radius = np.max(np.linalg.norm(polys - centre[:, None], axis=-1), axis=1)  # (O,)
    reach = radius + float(ctx.ego_size[0]) / 2 + fp.radius + D_SDF_MAX
    dist = np.linalg.norm(xy[:, :, None, :] - centre[None, None], axis=-1)  # (S, T, O)
    near = dist < reach[None, None]
    if skip is not None:
        near &= ~skip[:, None, None]
    s_i, t_i, o_i = np.nonzero(near)
    if len(s_i) == 0:
        return out
    circles = fp.centres(xy[s_i, t_i], yaw[s_i, t_i])  # (K, n, 2)
    k, n = circles.shape[:2]
    sd = signed_distance(circles.reshape(-1, 2), np.repeat(polys[o_i], n, axis=0))
    sd = sd.reshape(k, n).min(axis=1) - fp.radius
    dense = np.full((S, T, len(polys)), D_SDF_MAX)
    dense[s_i, t_i, o_i] = sd  # each (point, obstacle) pair appears once
    return np.minimum(out, dense.min(axis=2))


def light_distance(
    ctx: DrivingContext, xy: NDArrayF64, yaw: NDArrayF64, speed: NDArrayF64
) -> tuple[NDArrayF64, NDArrayBool]:
    """d_tl (S, T) and crosses (S,): stop lines of red/yellow lights on each sample's way.

    The line's positive side faces an ego approaching along its heading (+x); lines behind the
    ego's front at t = 0, or turned more than 60 degrees from facing it, are ignored. A line binds
    (its crossing
    is a hard constraint) when the ego can stop before it at ``STOP_DECEL`` for its colour;
    ``crosses`` is True for samples that cross a binding line, bring the front within
    ``STOP_LINE_BUFFER_M`` of it (an ego already that near: move the front on by more than
    ``STOP_LINE_CREEP_M``), or end closer to that buffer than they can stop from their final
    speed (committing the next cycle to a violation). The buffer keeps a stopped ego from
    creeping onto the line over many cycles (each replanned stop covers a little ground) and
    absorbs centimetres of disagreement between the planner's box and the vehicle's.

    Args:
        xy: (S, T, 2) ego centres; yaw: (S, T) rad (ego frame); speed: (S, T) m/s.
    """
    S, T = yaw.shape
    d_tl = np.full((S, T), D_TL_NONE)
    crosses = np.zeros(S, dtype=bool)
    active = np.isin(ctx.light_states, (RED, YELLOW))
    if not np.any(active):
        return d_tl, crosses
    half_len = float(ctx.ego_size[0]) / 2
    front = xy + half_len * np.stack((np.cos(yaw), np.sin(yaw)), axis=-1)  # (S, T, 2)
    front0 = np.array([half_len, 0.0])
    v0 = ctx.ego_speed
    for a_pt, b_pt, state in zip(
        ctx.stop_lines[active, 0], ctx.stop_lines[active, 1], ctx.light_states[active], strict=True
    ):
        seg = b_pt - a_pt
        length = float(np.linalg.norm(seg))
        if length < 1e-6:
            continue
        u = seg / length
        nrm = np.array([-u[1], u[0]])
        if nrm[0] > 0:  # point the normal back towards an ego approaching along +x
            nrm = -nrm
        if -nrm[0] < STOP_LINE_MIN_FACING:
            continue  # a line along the ego's heading governs crossing traffic, not the ego
        side0 = float(nrm @ (front0 - a_pt))
        if side0 < 0:
            continue  # the ego's front is already past it: a line behind never binds
        rel = front - a_pt
        delta = rel @ nrm  # (S, T) signed distance to the line
        along = rel @ u
        within = (along >= -STOP_LINE_MARGIN) & (along <= length + STOP_LINE_MARGIN)
        # crossing between consecutive points (the first step crosses from the t = 0 front)
        prev = np.concatenate((np.full((S, 1), side0), delta[:, :-1]), axis=1)
        crossing = (prev >= 0) & (delta < 0) & within
        crossed = np.maximum.accumulate(crossing, axis=1)
        on_way = within & ((delta >= 0) | crossed)
        d_tl = np.where(on_way, np.minimum(d_tl, delta), d_tl)
        decel = STOP_DECEL[int(state)]
        if side0 > v0**2 / (2 * decel):  # the ego can still stop: the line binds
            # crossing within the horizon, entering the buffer (or, inside it, creeping on),
            # or ending too fast to stop before the buffer
            floor = min(STOP_LINE_BUFFER_M, side0 - STOP_LINE_CREEP_M)
            enters = np.any(on_way & (delta < floor), axis=1)
            v_end = speed[:, -1]
            room = delta[:, -1] - max(floor, 0.0)
            too_fast = on_way[:, -1] & (delta[:, -1] >= 0) & (room < v_end**2 / (2 * decel))
            crosses |= crossed[:, -1] | enters | too_fast
    return d_tl, crosses


# --------------------------------------------------------------------------------------------
def gaussian_mass_in_polygons(
    mean: NDArrayF64, cov: NDArrayF64, vertices: NDArrayF64
) -> NDArrayF64:
    """Probability mass of bivariate Gaussians inside convex polygons.

    The polygon is whitened with the Gaussian's Cholesky factor, and its mass is the signed sum
    over edges of the standard-normal mass of the triangle (origin, edge): in polar coordinates
    (1 / 2 pi) * integral over the edge's angle of (1 - exp(-r(theta)^2 / 2)), r(theta) the
    distance to the edge's line, integrated with 6-point Gauss-Legendre per edge (within 0.012 of
    Monte-Carlo on random boxes and covariances; see tests). An edge whose line lies farther than
    ``FAR_EDGE_Z`` from the origin contributes its angle / 2 pi exactly; polygons beyond a
    separating edge line ``PRUNE_Z`` whitened units away get 0 without integration.

    Args:
        mean: (K, 2) means; cov: (K, 2, 2) covariances; vertices: (K, V, 2) convex polygons,
            counter-clockwise (repeated vertices allowed), same frame as ``mean``.

    Returns:
        (K,) probabilities in [0, 1].
    """
    K, V = vertices.shape[:2]
    l11 = np.sqrt(cov[:, 0, 0])
    l21 = cov[:, 1, 0] / l11
    l22 = np.sqrt(np.maximum(cov[:, 1, 1] - l21**2, 1e-12))
    rel = vertices - mean[:, None, :]
    z1 = rel[..., 0] / l11[:, None]
    z2 = (rel[..., 1] - l21[:, None] * z1) / l22[:, None]
    b1, b2 = np.roll(z1, -1, axis=1), np.roll(z2, -1, axis=1)
    e1, e2 = b1 - z1, b2 - z2
    elen = np.hypot(e1, e2)
    cross = z1 * b2 - z2 * b1
    real = elen > 1e-9
    # counter-clockwise polygon: cross < 0 means the origin is outside this edge's line
    out_dist = np.where(real, -cross / np.where(real, elen, 1.0), -np.inf)
    near = np.max(out_dist, axis=1) <= PRUNE_Z  # (K,)
    edge = np.flatnonzero((real & near[:, None]).ravel())  # edges to integrate
    a1, a2 = z1.ravel()[edge], z2.ravel()[edge]
    c1, c2 = b1.ravel()[edge], b2.ravel()[edge]
    f1, f2, ln, cr = e1.ravel()[edge], e2.ravel()[edge], elen.ravel()[edge], cross.ravel()[edge]
    dth = np.arctan2(cr, a1 * c1 + a2 * c2)  # signed angle a -> b, (-pi, pi]
    h = np.abs(cr) / ln  # distance origin -> edge line
    mass = dth / (2.0 * np.pi)  # the limit for far edges: the integrand is 1
    q = np.flatnonzero(h < FAR_EDGE_Z)
    if len(q):
        sgn = np.where(cr[q] >= 0, 1.0, -1.0)
        phi = np.arctan2(-f1[q] * sgn, f2[q] * sgn)  # the edge normal away from the origin
        start = np.arctan2(a2[q], a1[q]) - phi  # angle of the edge's start from the normal
        theta = start[:, None] + dth[q, None] * (_GL_X + 1.0) / 2.0  # (Q, nodes)
        cosd = np.maximum(np.cos(theta), 1e-9)
        integrand = -np.expm1(-0.5 * (h[q, None] / cosd) ** 2)
        mass[q] = (integrand @ _GL_W) * dth[q] / (4.0 * np.pi)
    total = np.bincount(edge // V, weights=mass, minlength=K)
    return np.clip(np.where(near, total, 0.0), 0.0, 1.0)


def collision_octagon(
    ego_half: tuple[float, float], agent_half: NDArrayF64, rel_yaw: NDArrayF64
) -> NDArrayF64:
    """Agent-centre positions that collide with the ego: the Minkowski sum of the two boxes.

    Args:
        ego_half: (half length, half width) of the ego box, centred at the origin, heading +x.
        agent_half: (K, 2) half extents of agent boxes; rel_yaw: (K,) agent yaw in that frame.

    Returns:
        (K, 8, 2) vertices counter-clockwise (duplicates where the boxes are aligned). Each
        vertex is the support point of the sum in one of 8 directions between edge normals.
    """
    a, b = ego_half
    half = np.mod(rel_yaw, np.pi / 2)[:, None] / 2  # (K, 1)
    # the 8 directions half + k pi/4 by rotating (cos half, sin half) by constant angles
    ck, sk = np.cos(np.arange(8) * (np.pi / 4)), np.sin(np.arange(8) * (np.pi / 4))
    c0, s0 = np.cos(half), np.sin(half)
    ux, uy = c0 * ck - s0 * sk, s0 * ck + c0 * sk  # (K, 8)
    c, s = np.cos(rel_yaw)[:, None], np.sin(rel_yaw)[:, None]
    ax = agent_half[:, 0:1] * np.sign(ux * c + uy * s)  # signs in the agent's axes
    ay = agent_half[:, 1:2] * np.sign(uy * c - ux * s)
    vx = a * np.sign(ux) + ax * c - ay * s
    vy = b * np.sign(uy) + ax * s + ay * c
    return np.stack((vx, vy), axis=-1)


def collision_probability(
    ctx: DrivingContext, pred: Prediction, lat: Lattice, skip: NDArrayBool | None = None
) -> NDArrayF64:
    """P_col (S, T): probability that the ego box overlaps any agent box at t = 0.1 ... 3.0.

    Every mode is integrated over the exact collision octagon
    (:func:`gaussian_mass_in_polygons`), gated: (sample, step, agent) triples farther apart than
    the two boxes' half diagonals plus ``GATE_SIGMAS`` of the widest mode are skipped. Agents
    combine as independent: 1 - prod(1 - P_agent). Samples marked in ``skip`` (S,) bool (the
    infeasible ones, which the planner excludes anyway) are not evaluated and get 0.
    """
    xy, yaw = lat.xy[:, 1:], lat.yaw[:, 1:]
    S, T = yaw.shape
    N = pred.num_agents
    if N == 0:
        return np.zeros((S, T))
    headings = pred.headings(ctx_agent_yaw(ctx))
    live = np.ones(S, dtype=bool) if skip is None else ~skip
    ego_half = (float(ctx.ego_size[0]) / 2, float(ctx.ego_size[1]) / 2)
    agent_half = ctx.agent_sizes / 2  # (N, 2)
    reach_geom = np.hypot(*ego_half) + np.hypot(agent_half[:, 0], agent_half[:, 1])  # (N,)
    # mixture-level bounding circle per (agent, step)
    centre = np.einsum("nm,nmtk->ntk", pred.probs, pred.mu)  # (N, T, 2)
    spread = np.linalg.norm(pred.mu - centre[:, None], axis=-1) + GATE_SIGMAS * pred.sigma.max(-1)
    gate = reach_geom[:, None] + spread.max(axis=1)  # (N, T)
    # coarse test against the bounding box of all samples at each step
    if not np.any(live):
        return np.zeros((S, T))
    lo, hi = xy[live].min(axis=0), xy[live].max(axis=0)  # (T, 2)
    near_box = np.all(
        (centre > lo[None] - gate[..., None]) & (centre < hi[None] + gate[..., None]), axis=-1
    )  # (N, T)
    n_i, t_i = np.nonzero(near_box)
    if len(n_i) == 0:
        return np.zeros((S, T))
    rows = np.flatnonzero(live)
    pts = xy[rows][:, t_i].astype(np.float32)  # (S_live, K, 2)
    d2 = np.sum((pts - centre[n_i, t_i].astype(np.float32)[None]) ** 2, axis=-1)  # (S, K)
    s_c, k_c = np.nonzero(d2 < (gate[n_i, t_i] ** 2)[None].astype(np.float32))
    s_c, n_c, t_c = rows[s_c], n_i[k_c], t_i[k_c]
    if len(s_c) == 0:
        return np.zeros((S, T))
    M = pred.num_modes
    # expand over modes, keep the modes inside their own gate
    s_m = np.repeat(s_c, M)
    t_m = np.repeat(t_c, M)
    n_m = np.repeat(n_c, M)
    m_m = np.tile(np.arange(M), len(s_c))
    mu = pred.mu[n_m, m_m, t_m]  # (K, 2)
    sig = pred.sigma[n_m, m_m, t_m]
    p_xy = xy[s_m, t_m]
    dist = np.linalg.norm(mu - p_xy, axis=-1)
    keep = (dist < reach_geom[n_m] + GATE_SIGMAS * sig.max(-1)) & (pred.probs[n_m, m_m] > 1e-4)
    s_m, t_m, n_m, m_m, mu, sig, p_xy = (x[keep] for x in (s_m, t_m, n_m, m_m, mu, sig, p_xy))
    if len(s_m) == 0:
        return np.zeros((S, T))
    psi = yaw[s_m, t_m]
    c, s = np.cos(psi), np.sin(psi)
    rel = mu - p_xy
    mean = np.stack((c * rel[:, 0] + s * rel[:, 1], -s * rel[:, 0] + c * rel[:, 1]), axis=-1)
    r = pred.rho[n_m, m_m, t_m]
    sxx, syy, sxy = sig[:, 0] ** 2, sig[:, 1] ** 2, r * sig[:, 0] * sig[:, 1]
    # rotate the covariance into the ego-point frame: R(-psi) S R(-psi)^T
    cxx = c * c * sxx + 2 * c * s * sxy + s * s * syy
    cyy = s * s * sxx - 2 * c * s * sxy + c * c * syy
    cxy = (c * c - s * s) * sxy + c * s * (syy - sxx)
    cov = np.stack((np.stack((cxx, cxy), -1), np.stack((cxy, cyy), -1)), -2)
    octagon = collision_octagon(ego_half, agent_half[n_m], headings[n_m, m_m, t_m] - psi)
    p = gaussian_mass_in_polygons(mean, cov, octagon) * pred.probs[n_m, m_m]
    # per (sample, step, agent) mixture probability, then 1 - prod over agents
    key = (s_m * T + t_m) * N + n_m
    per_agent = np.bincount(key, weights=p, minlength=S * T * N)
    hit = np.flatnonzero(per_agent)
    lf = np.log1p(-np.minimum(per_agent[hit], 1.0 - 1e-12))
    total = np.bincount(hit // N, weights=lf, minlength=S * T).reshape(S, T)
    return -np.expm1(total)


def ctx_agent_yaw(ctx: DrivingContext) -> NDArrayF64:
    """Current yaw (N,) of each agent: its last valid history step (0 if never valid), rad."""
    return ctx.agent_current[:, 2]


# --------------------------------------------------------------------------------------------
def measure(
    ctx: DrivingContext, lat: Lattice, pred: Prediction, evaluate: NDArrayBool | None = None
) -> Measurements:
    """All raw measurements of a lattice (points t = 0.1 ... 3.0).

    ``evaluate`` (S,) bool: the samples whose obstacle distance and collision probability are
    computed (default: the feasible ones; the others read ``D_SDF_MAX`` and 0).
    """
    xy, yaw = lat.xy[:, 1:], lat.yaw[:, 1:]
    skip = ~(lat.feasible if evaluate is None else np.asarray(evaluate, dtype=bool))
    d_tl, crosses = light_distance(ctx, xy, yaw, lat.v[:, 1:])
    return Measurements(
        d_ref=reference_distance(ctx, lat),
        d_sdf=obstacle_distance(ctx, xy, yaw, skip=skip),
        d_tl=d_tl,
        p_col=collision_probability(ctx, pred, lat, skip=skip),
        accel=lat.a[:, 1:],
        yaw_rate=lat.v[:, 1:] * lat.curvature[:, 1:],
        speed=lat.v[:, 1:],
        crosses_red=crosses,
    )
