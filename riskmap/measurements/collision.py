"""The collision probability P_col (S, T) of the lattice's samples under the agents' predicted
Gaussian mixtures: the exact collision octagon of two boxes, gated, integrated in blocks.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import numpy as np

from riskmap import _kernels
from riskmap.context import DrivingContext
from riskmap.contract import AGENT_TYPES, AgentType
from riskmap.lattice import Lattice
from riskmap.measurements.blocks import row_blocks
from riskmap.measurements.gaussian import polygon_mass, wedge_table
from riskmap.prediction import Prediction
from riskmap.types import NDArrayBool, NDArrayF32, NDArrayF64, NDArrayInt

PAIR_BLOCK = 1 << 12  # (sample, step, agent) triples integrated per block (x modes): 4096
# (<= 24576 pairs) ran 26 % faster than 32768 in numpy (smaller temporaries), same values
# m: a cyclist or pedestrian counts this much larger on every side in the collision
# probability, so that the ego passes one with room (rules ask 1-1.5 m) instead of at contact:
# a closed-loop ego overtook a cyclist in a left turn 0.14 m from its side, and the cyclist's
# turn closed the gap (``grid`` seed 2, both estimations)
VRU_CLEARANCE_M = 0.5
VRU_TYPES = (AgentType.pedestrian, AgentType.cyclist)
GATE_SIGMAS = 3.5  # agent Gaussians are ignored beyond this many sigmas from the footprint
PRUNE_Z = 3.3  # a mode this many of its sigmas outside the octagon's bounding box holds < 5e-4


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
    rel_yaw = np.asarray(rel_yaw, dtype=np.float64)
    vx, vy = _octagon(ego_half, np.asarray(agent_half), np.cos(rel_yaw), np.sin(rel_yaw))
    return np.stack((vx, vy), axis=-1)


# Vertex k of the octagon for a relative yaw in [0, pi / 2) is the ego box's support point
# (a EX_k, b EY_k) plus the agent box's corner (SX_k p, SY_k q) rotated by that yaw
_EX = np.array([1.0, 1.0, -1.0, -1.0, -1.0, -1.0, 1.0, 1.0])
_EY = np.array([1.0, 1.0, 1.0, 1.0, -1.0, -1.0, -1.0, -1.0])
_SX = np.array([1.0, 1.0, 1.0, -1.0, -1.0, -1.0, -1.0, 1.0])
_SY = np.array([-1.0, 1.0, 1.0, 1.0, 1.0, -1.0, -1.0, -1.0])


def _octagon(
    ego_half: tuple[float, float], agent_half: NDArrayF64, c: NDArrayF64, s: NDArrayF64
) -> tuple[NDArrayF64, NDArrayF64]:
    """:func:`collision_octagon` from the cosine and sine (K,) of the relative yaw, without
    trigonometry: the vertices x, y (K, 8), m.

    A box turned by a quarter turn is the box with its half extents swapped, so the relative
    yaw is reduced to [0, pi / 2) (swapping the agent's extents for odd quarters); there the
    vertices follow one fixed pattern of support points (``_EX`` ... ``_SY``).
    """
    a, b = ego_half
    q1 = (c > 0) & (s >= 0)
    q2 = (c <= 0) & (s > 0)
    q3 = (c < 0) & (s <= 0)
    cr = np.select((q1, q2, q3), (c, s, -c), -s)  # cos and sin of the reduced yaw
    sr = np.select((q1, q2, q3), (s, -c, -s), c)
    odd = q2 | ~(q1 | q3)
    p = np.where(odd, agent_half[:, 1], agent_half[:, 0])[:, None]
    q = np.where(odd, agent_half[:, 0], agent_half[:, 1])[:, None]
    cr, sr = cr[:, None], sr[:, None]
    pc, ps, qc, qs = p * cr, p * sr, q * cr, q * sr
    vx = a * _EX + pc * _SX - qs * _SY
    vy = b * _EY + ps * _SX + qc * _SY
    return vx, vy


def collision_probability(
    ctx: DrivingContext,
    pred: Prediction,
    lat: Lattice,
    skip: NDArrayBool | None = None,
    box: NDArrayBool | None = None,
) -> NDArrayF64:
    """P_col: the probability that the ego box overlaps any agent box at t = 0.1 ... 3.0.

    Every mode is integrated over the exact collision octagon
    (:func:`gaussian_mass_in_polygons`), gated twice: (sample, step, agent) triples farther
    apart than the two boxes' half diagonals plus ``GATE_SIGMAS`` of the widest mode are
    skipped, and so is every mode whose mean lies more than ``PRUNE_Z`` of its own standard
    deviations outside the octagon's bounding box along either ego axis (its mass there is
    below 5e-4). Agents combine as independent: 1 - prod(1 - P_agent). The gate runs over
    blocks of samples and the integration over blocks of triples (``BLOCK_ELEMENTS``,
    ``PAIR_BLOCK``), so memory stays bounded (~100 MB) even for 2500 samples among 128 agents.
    Runs the compiled kernel where :mod:`riskmap._kernels` has one (the same values), the numpy
    code otherwise.

    Args:
        ctx: the driving context (ego frame at t = 0).
        pred: the agents' SeqMVN mixtures, ego frame.
        lat: the S samples.
        skip: (S,) bool, samples not evaluated (the infeasible ones, which the planner excludes
            anyway): they get 0.
        box: (S,) bool, the samples whose bounding box pre-gates the agents (default: the
            evaluated ones; a superset gives the same values).

    Returns:
        (S, T) probabilities in [0, 1], T = 30 steps.
    """
    S, T = lat.yaw.shape[0], lat.yaw.shape[1] - 1
    live = np.ones(S, dtype=bool) if skip is None else ~skip
    setup = CollisionSetup.build(ctx, pred, lat, live if box is None else box)
    if setup is None:
        return np.zeros((S, T))
    return -np.expm1(setup.log_free(np.flatnonzero(live)).reshape(S, T))


def collision_half_extents(ctx: DrivingContext) -> NDArrayF64:
    """(N, 2) [half length, half width] of each agent as the collision probability takes it,
    m: its box, plus ``VRU_CLEARANCE_M`` on every side for pedestrians and cyclists."""
    codes = [AGENT_TYPES.index(t) for t in VRU_TYPES]
    vru = np.isin(ctx.agent_types, codes)  # (N,)
    return ctx.agent_sizes / 2 + np.where(vru, VRU_CLEARANCE_M, 0.0)[:, None]


@dataclass
class CollisionSetup:
    """What :func:`collision_probability` prepares once per lattice and prediction: the
    (agent, step) pairs near the samples and the packed rows the integration reads, so that
    samples can be evaluated a few at a time (:meth:`log_free`) with the values of one call.

    Attributes:
        n_i, t_i: (K,) the (agent, step) pairs within reach of the box of the samples;
        c: (K, 2) float32 their mixture centres, m; gate2: (K,) float32 squared gate radii.
        mode_rows: (10, N * M * T) per (agent, mode, step): mean x, y, covariance xx, yy, xy,
            heading cos, sin, half extents, mode probability (ego frame at t = 0, m, rad).
        points: (3, S * T) per sample point: x, y (m), heading (rad); ``point_rows`` (4, S * T)
            adds the heading's cos and sin in place of the heading (numpy path; the compiled
            kernel takes them point by point, only where a pair passes the gate).
        px, py: (S * T,) float32 sample positions (the gate's precision).
        mode_ok: (N, M) the modes worth integrating; ego_half: (half length, half width), m.
    """

    S: int
    T: int
    xy: NDArrayF64
    n_i: NDArrayInt
    t_i: NDArrayInt
    c: NDArrayF32
    gate2: NDArrayF32
    mode_rows: NDArrayF64
    points: NDArrayF64
    px: NDArrayF32
    py: NDArrayF32
    mode_ok: NDArrayBool
    ego_half: tuple[float, float]

    def __post_init__(self) -> None:
        # the compiled kernel's arguments, contiguous and typed once per setup: the mode rows
        # as (N, T, 10, MP), the modes of one (agent, step) side by side and padded to a
        # multiple of 4 (copies of mode 0, never integrated)
        N, M = self.mode_ok.shape
        MP = -(-M // 4) * 4
        modes = self.mode_rows.reshape(10, N, M, self.T).transpose(1, 3, 0, 2)
        modes = np.concatenate((modes, np.repeat(modes[..., :1], MP - M, axis=-1)), axis=-1)
        ok = np.zeros((N, MP), dtype=np.uint8)
        ok[:, :M] = self.mode_ok
        self._c_args = (
            np.ascontiguousarray(self.n_i, dtype=np.int64),
            np.ascontiguousarray(self.t_i, dtype=np.int64),
            np.ascontiguousarray(self.c[:, 0]),
            np.ascontiguousarray(self.c[:, 1]),
            np.ascontiguousarray(self.gate2),
            np.ascontiguousarray(modes),
            np.ascontiguousarray(self.points),
            ok,
            np.ascontiguousarray(wedge_table()),
        )
        self._c_modes = MP

    @classmethod
    def build(
        cls, ctx: DrivingContext, pred: Prediction, lat: Lattice, box: NDArrayBool
    ) -> CollisionSetup | None:
        """The setup for ``lat``'s points t = 0.1 ... 3.0; None when no agent comes within
        reach of the bounding box of the samples in ``box`` (S,) bool (P_col is 0 there)."""
        xy, yaw = lat.xy[:, 1:], lat.yaw[:, 1:]
        S, T = yaw.shape
        N = pred.num_agents
        if N == 0 or not np.any(box):
            return None
        ego_half = (float(ctx.ego_size[0]) / 2, float(ctx.ego_size[1]) / 2)
        agent_half = collision_half_extents(ctx)  # (N, 2)
        reach_geom = np.hypot(*ego_half) + np.hypot(agent_half[:, 0], agent_half[:, 1])  # (N,)
        # mixture-level bounding circle per (agent, step)
        centre = np.einsum("nm,nmtk->ntk", pred.probs, pred.mu)  # (N, T, 2)
        # |mu - centre| + GATE_SIGMAS * max(sigma_x, sigma_y), (N, M, T) (the norm and the max
        # over 2 components written out: numpy's reductions over a length-2 axis are slow)
        off = pred.mu - centre[:, None]
        spread = np.sqrt(off[..., 0] * off[..., 0] + off[..., 1] * off[..., 1])
        spread += GATE_SIGMAS * np.maximum(pred.sigma[..., 0], pred.sigma[..., 1])
        gate = reach_geom[:, None] + spread.max(axis=1)  # (N, T)
        # coarse test against the bounding box of all samples at each step (T, 2)
        inside = xy[np.asarray(box, dtype=bool)]  # (B, T, 2), B >= 1
        lo, hi = inside.min(axis=0), inside.max(axis=0)
        near_box = np.all(
            (centre > lo[None] - gate[..., None]) & (centre < hi[None] + gate[..., None]), axis=-1
        )  # (N, T)
        n_i, t_i = np.nonzero(near_box)
        if len(n_i) == 0:
            return None
        M = pred.num_modes
        # per (agent, mode, step), one row each: mean, covariance entries, heading cos / sin,
        # half extents, mode probability (so that one gather fetches them all)
        sig = pred.sigma
        heading = pred.headings(ctx_agent_yaw(ctx))
        shape = (N, M, T)
        mode_rows = np.stack(
            (
                pred.mu[..., 0],
                pred.mu[..., 1],
                sig[..., 0] ** 2,
                sig[..., 1] ** 2,
                pred.rho * sig[..., 0] * sig[..., 1],
                np.cos(heading),
                np.sin(heading),
                np.broadcast_to(agent_half[:, None, None, 0], shape),
                np.broadcast_to(agent_half[:, None, None, 1], shape),
                np.broadcast_to(pred.probs[..., None], shape),
            ),
        ).reshape(-1, N * M * T)
        return cls(
            S=S,
            T=T,
            xy=xy,
            n_i=n_i,
            t_i=t_i,
            c=centre[n_i, t_i].astype(np.float32),
            gate2=(gate[n_i, t_i] ** 2).astype(np.float32),
            mode_rows=np.ascontiguousarray(mode_rows, dtype=np.float64),
            points=np.stack((xy[..., 0], xy[..., 1], yaw)).reshape(3, S * T),
            px=np.ascontiguousarray(xy[..., 0], dtype=np.float32).reshape(-1),
            py=np.ascontiguousarray(xy[..., 1], dtype=np.float32).reshape(-1),
            mode_ok=pred.probs > 1e-4,
            ego_half=ego_half,
        )

    @functools.cached_property
    def point_rows(self) -> NDArrayF64:
        """(4, S * T) per sample point: x, y, heading cos, sin (the numpy path's rows)."""
        x, y, yaw = self.points
        return np.stack((x, y, np.cos(yaw), np.sin(yaw)))

    def log_free(self, rows: NDArrayInt) -> NDArrayF64:
        """Sum over agents of log(1 - P_agent) (S * T,) at the points of samples ``rows`` (R,)
        (0 elsewhere); a sample's values do not depend on which other rows are evaluated."""
        out = np.zeros(self.S * self.T)
        rows = np.unique(np.asarray(rows, dtype=np.int64))  # sorted, each sample once
        if len(rows) == 0:
            return out
        ext = _kernels.compiled()
        if ext is not None:
            ext.collision_log_free(
                rows, self.px, self.py, *self._c_args, out, self.ego_half[0], self.ego_half[1],
                self.T, self._c_modes, _kernels.simd(),
            )  # fmt: skip
            return out
        xy, T, M = self.xy, self.T, self.mode_ok.shape[1]
        n_i, t_i, c, gate2 = self.n_i, self.t_i, self.c, self.gate2[None]
        for block in row_blocks(len(rows), len(n_i)):
            rb = rows[block]
            gx = xy[rb][:, t_i, 0].astype(np.float32) - c[:, 0]  # (block, K)
            gy = xy[rb][:, t_i, 1].astype(np.float32) - c[:, 1]
            s_c, k_c = np.nonzero(gx * gx + gy * gy < gate2)
            s_c, n_c, t_c = rb[s_c], n_i[k_c], t_i[k_c]
            # blocks of triples end where a sample ends, so that every point's agents are summed
            # in one block (the sum does not depend on which other samples are evaluated)
            for part in sample_aligned(s_c, row_blocks(len(s_c), M, PAIR_BLOCK * M)):
                _add_log_free(
                    out, s_c[part], n_c[part], t_c[part], self.mode_rows, self.point_rows,
                    self.mode_ok, self.ego_half, T,
                )  # fmt: skip
        return out


def sample_aligned(s_c: NDArrayInt, blocks: list[slice]) -> list[slice]:
    """``blocks`` of the sorted sample indices ``s_c`` (C,), each end moved on to where its
    sample's run ends (blocks that become empty are dropped)."""
    out, start = [], 0
    for b in blocks:
        stop = b.stop
        if 0 < stop < len(s_c):
            stop = int(np.searchsorted(s_c, s_c[stop - 1], side="right"))
        if stop > start:
            out.append(slice(start, stop))
            start = stop
    return out


def _add_log_free(
    log_free: NDArrayF64,
    s_c: NDArrayInt,
    n_c: NDArrayInt,
    t_c: NDArrayInt,
    mode_rows: NDArrayF64,
    point_rows: NDArrayF64,
    mode_ok: NDArrayBool,
    ego_half: tuple[float, float],
    T: int,
) -> None:
    """Add log(1 - P_agent) of C distinct (sample, step, agent) triples ``s_c, t_c, n_c`` (C,)
    to ``log_free`` (S * T,), in place. ``mode_rows`` (10, N * M * T) and ``point_rows``
    (4, S * T) are :func:`collision_probability`'s packed agent-mode and sample-point rows
    (ego frame at t = 0, m, rad), ``mode_ok`` (N, M) the modes worth integrating, ``T`` the
    steps per sample."""
    M = mode_ok.shape[1]
    C = len(s_c)
    if C == 0:
        return
    # expand over the modes worth integrating
    take = mode_ok[n_c].ravel()  # (C * M,)
    triple = np.repeat(np.arange(C), M)[take]
    m_m = np.tile(np.arange(M), C)[take]
    s_m, t_m, n_m = s_c[triple], t_c[triple], n_c[triple]
    g = s_m * T + t_m  # into the (S, T) arrays
    mr = np.take(mode_rows, (n_m * M + m_m) * T + t_m, axis=1)  # (10, K)
    pr = np.take(point_rows, g, axis=1)  # (4, K)
    cos_psi, sin_psi = pr[2], pr[3]
    dx, dy = mr[0] - pr[0], mr[1] - pr[1]
    # the mean and covariance in the frame of the ego at that point: R(-psi) (.) R(-psi)^T
    mx = cos_psi * dx + sin_psi * dy
    my = -sin_psi * dx + cos_psi * dy
    vxx, vyy, vxy = mr[2], mr[3], mr[4]
    cc, ss, cs = cos_psi * cos_psi, sin_psi * sin_psi, cos_psi * sin_psi
    cxx = cc * vxx + 2 * cs * vxy + ss * vyy
    cyy = ss * vxx - 2 * cs * vxy + cc * vyy
    cxy = (cc - ss) * vxy + cs * (vyy - vxx)
    # the agent's yaw relative to the ego's: cos and sin by the angle-difference formulas
    c_rel = mr[5] * cos_psi + mr[6] * sin_psi
    s_rel = mr[6] * cos_psi - mr[5] * sin_psi
    ac, as_ = np.abs(c_rel), np.abs(s_rel)
    ext_x = ego_half[0] + mr[7] * ac + mr[8] * as_
    ext_y = ego_half[1] + mr[7] * as_ + mr[8] * ac
    keep = (np.abs(mx) - ext_x < PRUNE_Z * np.sqrt(cxx)) & (
        np.abs(my) - ext_y < PRUNE_Z * np.sqrt(cyy)
    )
    k = np.flatnonzero(keep)
    if len(k) == 0:
        return
    vx, vy = _octagon(ego_half, mr[7:9, k].T, c_rel[k], s_rel[k])
    p = polygon_mass(vx - mx[k, None], vy - my[k, None], cxx[k], cxy[k], cyy[k]) * mr[9, k]
    # per triple the mixture probability, then log(1 - P_agent) summed per (sample, step)
    per_agent = np.bincount(triple[k], weights=p, minlength=C)
    hit = np.flatnonzero(per_agent)
    lf = np.log1p(-np.minimum(per_agent[hit], 1.0 - 1e-12))
    log_free += np.bincount(s_c[hit] * T + t_c[hit], weights=lf, minlength=log_free.size)


def ctx_agent_yaw(ctx: DrivingContext) -> NDArrayF64:
    """Current yaw (N,) of each agent: its last valid history step (0 if never valid), rad."""
    return ctx.agent_current[:, 2]
