"""The Frenet lattice (Werling et al., "Optimal trajectory generation for dynamic street
scenarios in a Frenet frame", 2010), sampled on every route reference line.

For each reference line the ego's current state is expressed in Frenet coordinates (s, d).
Lateral motion: quintic polynomials d(t) from (d0, d0', d0'') to (d_end, 0, 0) at T = 3 s, one per
end offset on a fixed grid ``[-lateral_range, +lateral_range]`` around the line. Longitudinal
motion: quartic polynomials s(t) from (s0, s0', s0'') to the end speed v_end with zero
acceleration at T, one per end speed on a fixed grid ``[v0 - speed_down, v0 + speed_up]`` (clipped
at 0), plus stopping profiles that reach standstill at ``stop_times`` and then hold. Every pair
(lateral, longitudinal) is one sample; ``num_samples`` changes only the density of the two fixed
grids (paper Table II). Both families minimise the integral of squared jerk for their boundary
conditions.

Order of samples (fixed, documented in docs/api.md): route-major, then lateral offset
(ascending), then longitudinal profile (speeds ascending, then stopping profiles by stop time).
Arrays cover t = 0, 0.1, ..., 3.0 (31 points, index 0 is the current state); the plan-v1
trajectory is rows 1..30.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TypedDict, cast

import numpy as np

from riskmap import _kernels
from riskmap.context import DrivingContext
from riskmap.contract import DT
from riskmap.geometry.polyline import ReferenceLine
from riskmap.geometry.se2 import wrap_angle
from riskmap.lattice.frenet import (
    cartesian_states,
    frenet_start,
    frenet_to_cartesian,
    heading_offset,
    stop_heading_ok,
)
from riskmap.lattice.polynomials import (
    HORIZON_S,
    STEPS,
    STOP_MIN_TRAVEL_M,
    T_GRID,
    LateralBasis,
    lateral_basis,
    lateral_lines,
    lateral_profiles,
    poly_eval,
    quartic_coefficients,
    quintic_coefficients,
    stops_in_arc_length,
)
from riskmap.lowspeed import LOW_SPEED, lowspeed_states
from riskmap.types import NDArrayBool, NDArrayF64, NDArrayInt


@dataclass(frozen=True)
class LatticeConfig:
    """Fixed ranges of the lattice and the feasibility limits (SI units)."""

    lateral_range: float = 1.75  # m either side of each reference line
    speed_down: float = 8.0  # m/s below the current speed (clipped at 0)
    speed_up: float = 5.0  # m/s above the current speed
    stop_times: tuple[float, ...] = (1.0, 1.5, 2.0, 2.5)  # s, standstill reached then held
    # s, when speed profiles reach their end speed (then held): a shorter one gives the first
    # cycle of a plan the authority to change the acceleration it starts from (only that
    # cycle is executed before the next plan)
    speed_times: tuple[float, ...] = (1.5, 3.0)
    low_speed: float = LOW_SPEED  # m/s: below it, paths in the plane (riskmap.lowspeed)
    path_heading: float = 0.6  # rad: a line this far from the ego's heading gets paths too
    # below this speed every profile that ends at standstill stops within ~0.2 s (at most
    # snap_decel): replanning a fresh 1-3 s stop each cycle and executing 0.1 s of it would
    # otherwise creep on for ever at a decaying speed
    snap_speed: float = 0.5  # m/s
    snap_decel: float = 1.5  # m/s^2
    max_curvature: float = 0.25  # 1/m, checked where v > 1 m/s
    max_accel: float = 4.0  # m/s^2
    min_accel: float = -8.0  # m/s^2
    max_lateral_accel: float = 6.0  # m/s^2
    max_heading_dev: float = 0.8  # rad between the motion and the reference line (cars don't crab)
    # rad: a sample that ends at standstill ends at most this far off its line's heading, or
    # no farther than the ego is off it now (plus 0.05 rad): see stop_heading_ok
    stop_heading_dev: float = 0.1
    aspect: float = 1.6  # longitudinal profiles per lateral offset


@dataclass
class Lattice:
    """S sampled trajectories on ``T_GRID`` (31 points), ego frame at t = 0.

    Attributes:
        xy: (S, 31, 2) box-centre positions, m.   yaw: (S, 31) rad.
        v: (S, 31) speed m/s.   a: (S, 31) tangential acceleration m/s^2.
        curvature: (S, 31) path curvature 1/m.   jerk: (S, 31) d a / d t, m/s^3.
        s, d: (S, 31) Frenet coordinates on the sample's own reference line, m.
        route_index: (S,) which reference line; d_end (S,) m; v_end (S,) m/s (0 for stops);
        stop_time: (S,) s (NaN for speed profiles).
        feasible: (S,) bool, curvature and acceleration limits respected.
        excess: (S,) largest relative excess over the curvature / acceleration / lateral
            acceleration limits (<= 0 within all of them; 0.2 = 20 % over one of them; inf
            where the sample reverses or its heading leaves the line's by more than the limit).
            ``feasible == (excess <= 0)``.
        grid: (n_d, n_long), the per-line grid: sample ``(r * n_d + i) * n_long + j`` has
            lateral profile i and longitudinal profile j on line r.
    """

    xy: NDArrayF64
    yaw: NDArrayF64
    v: NDArrayF64
    a: NDArrayF64
    curvature: NDArrayF64
    jerk: NDArrayF64
    s: NDArrayF64
    d: NDArrayF64
    route_index: NDArrayInt
    d_end: NDArrayF64
    v_end: NDArrayF64
    stop_time: NDArrayF64
    feasible: NDArrayBool
    excess: NDArrayF64
    grid: tuple[int, int] = (0, 0)

    @property
    def count(self) -> int:
        return len(self.route_index)


def grid_sizes(num_samples: int, num_routes: int, cfg: LatticeConfig) -> tuple[int, int]:
    """(lateral offsets ``n_d``, end speeds per speed time ``per_time``) per reference line for a
    requested total. The lateral count is odd so that offset 0 (the line itself) is always
    sampled, about ``sqrt(per line / aspect)`` and moved by at most one odd step, and the speed
    count chosen with it so that the total ``R * n_d * (len(speed_times) * per_time +
    len(stop_times))`` is nearest the request (the speed profiles come in one group per speed
    time, which rounding alone put 6-8 % off)."""
    R, n_times, n_stop = max(num_routes, 1), len(cfg.speed_times), len(cfg.stop_times)
    per = max(num_samples / R, 6.0)
    n_d0 = max(3, 2 * round((math.sqrt(per / cfg.aspect) - 1) / 2) + 1)  # nearest odd
    best: tuple[float, int, int, int] | None = None
    for n_d in (n_d0, n_d0 - 2, n_d0 + 2):
        if n_d < 3:
            continue
        per_line = num_samples / (R * n_d)
        for per_time in {max(2, math.floor((per_line - n_stop) / n_times)),
                         max(2, math.ceil((per_line - n_stop) / n_times))}:  # fmt: skip
            err = abs(R * n_d * (n_times * per_time + n_stop) - num_samples)
            key = (err, abs(n_d - n_d0), n_d, per_time)
            if best is None or key < best:
                best = key
    assert best is not None
    return best[2], best[3]


def sample_lattice(
    ctx: DrivingContext, num_samples: int, cfg: LatticeConfig | None = None
) -> Lattice:
    """Sample about ``num_samples`` trajectories on every reference line of ``ctx``.

    The actual count is ``R * n_d * n_long`` from :func:`grid_sizes` (nearest the request).
    """
    cfg = cfg or LatticeConfig()
    v0 = ctx.ego_speed
    a0 = float(np.clip(ctx.ego_accel, cfg.min_accel, cfg.max_accel))
    if v0 < 1.0:
        a0 = max(a0, 0.0)  # a stopped car does not roll backwards
    # A limit the vehicle already exceeds now (a fast turn) is relaxed to 110 % of the present
    # value: the samples must be allowed to continue the manoeuvre while others ease it, or a
    # car in a turn would have no feasible sample at all.
    lat_now = abs(v0 * ctx.ego_yaw_rate)
    max_lat = max(cfg.max_lateral_accel, 1.1 * lat_now)
    max_curv = max(cfg.max_curvature, 1.1 * abs(ctx.ego_yaw_rate) / v0 if v0 > 1.0 else 0.0)
    limits = (max_curv, max_lat)
    n_d, per_time = grid_sizes(num_samples, len(ctx.routes), cfg)
    n_stop = len(cfg.stop_times)
    v_lo, v_hi = max(0.0, v0 - cfg.speed_down), v0 + cfg.speed_up
    n_times = len(cfg.speed_times)
    grid = np.linspace(v_lo, v_hi, per_time)
    if v0 >= cfg.snap_speed:  # keeping the current speed is a sample (not a creep: below it)
        grid[np.argmin(np.abs(grid - v0))] = v0
    speeds = np.tile(grid, n_times)
    n_speed = len(speeds)
    n_long = n_speed + n_stop
    v_end = np.concatenate((speeds, np.zeros(n_stop)))
    speed_t = np.repeat(np.asarray(cfg.speed_times, dtype=np.float64), per_time)
    t_end = np.concatenate((speed_t, np.asarray(cfg.stop_times)))  # longitudinal end times
    # lateral motion ends at the horizon, or with a stop (a stopped car does not slide)
    t_lat = np.concatenate((np.full(n_speed, HORIZON_S), np.asarray(cfg.stop_times)))
    stop_time = np.concatenate((np.full(n_speed, np.nan), np.asarray(cfg.stop_times)))
    if v0 < cfg.snap_speed:  # creep-free stops: everything that ends stopped stops now
        quick = max(2 * DT, 1.5 * v0 / cfg.snap_decel)  # a quartic stop peaks at 1.5 v0 / T
        stops = v_end == 0.0
        t_end, t_lat = np.where(stops, quick, t_end), np.where(stops, quick, t_lat)
        stop_time = np.where(np.isnan(stop_time), np.nan, quick)
    offsets = np.linspace(-cfg.lateral_range, cfg.lateral_range, n_d)
    t = T_GRID

    # the longitudinal profiles' time powers are the same on every line
    powers = np.arange(5)
    t_eval = np.minimum(t[None, :], t_end[:, None])  # (n_long, 31)
    tp = t_eval[..., None] ** powers  # (n_long, 31, 5)
    held = t[None, :] > t_end[:, None]  # every profile holds its end speed after t_end
    run_on = np.where(held, v_end[:, None] * (t[None, :] - t_end[:, None]), 0.0)  # (n_long, 31)
    profiles = cast(tuple[NDArrayF64, ...], (v_end, t_end, t_lat, stop_time, tp, held, run_on))
    # a line is sampled with paths in the plane at low speed, or when the ego's heading is too
    # far from the line's for the Frenet decoupling (riskmap.lowspeed); otherwise in Frenet
    low = [v0 < cfg.low_speed or heading_offset(ref) > cfg.path_heading for ref in ctx.routes]
    groups = [
        (idx, fn)
        for idx, fn in (
            ([r for r, x in enumerate(low) if not x], _frenet_lattice),
            ([r for r, x in enumerate(low) if x], _lowspeed_lattice),
        )
        if idx
    ]
    parts = [
        fn(ctx, [ctx.routes[r] for r in idx], cfg, a0, offsets, profiles, n_d, n_long, limits)
        for idx, fn in groups
    ]
    if len(parts) == 1:
        return parts[0]
    return _merge_lines(parts, [idx for idx, _ in groups], n_d * n_long)


def _merge_lines(parts: list[Lattice], lines: list[list[int]], per_line: int) -> Lattice:
    """Lattices of disjoint groups of route lines (``lines[g]``: the route indices of group g,
    its samples line-major) as one lattice in the documented order (route-major)."""
    R = sum(len(x) for x in lines)
    order = np.empty(R * per_line, dtype=np.int64)
    offset = 0
    for idx in lines:
        for k, r in enumerate(idx):
            order[r * per_line : (r + 1) * per_line] = offset + k * per_line + np.arange(per_line)
        offset += len(idx) * per_line
    fields = {}
    for name in Lattice.__dataclass_fields__:
        if name == "grid":
            continue
        if name == "route_index":
            merged = np.concatenate(
                [np.asarray(idx)[p.route_index] for p, idx in zip(parts, lines, strict=True)]
            )
        else:
            merged = np.concatenate([getattr(p, name) for p in parts])
        fields[name] = merged[order]
    return Lattice(**fields, grid=parts[0].grid)


def _jerk_and_excess(
    v: NDArrayF64,
    a: NDArrayF64,
    curv: NDArrayF64,
    cfg: LatticeConfig,
    max_curv: float,
    max_lat: float,
    moving_speed: float,
) -> tuple[NDArrayF64, NDArrayF64]:
    """Jerk (S, 31) m/s^3 and the largest relative excess (S,) over the kinematic limits
    (<= 0: within all of them) of samples with speed ``v``, acceleration ``a`` (S, 31) and
    curvature ``curv`` (S, 31) 1/m; the curvature limit counts only where the speed exceeds
    ``moving_speed`` m/s."""
    jerk = np.empty_like(a)
    jerk[:, 1:] = np.diff(a, axis=1) / DT
    jerk[:, 0] = jerk[:, 1]
    moving = v[:, 1:] > moving_speed
    ratios = np.stack(
        (
            np.where(moving, np.abs(curv[:, 1:]) / max_curv, 0.0),
            a[:, 1:] / cfg.max_accel,
            a[:, 1:] / cfg.min_accel,
            v[:, 1:] ** 2 * np.abs(curv[:, 1:]) / max_lat,
        ),
        axis=-1,
    )
    return jerk, np.max(ratios, axis=(1, 2)) - 1.0


def _frenet_lattice(
    ctx: DrivingContext,
    refs: list[ReferenceLine],
    cfg: LatticeConfig,
    a0: float,
    offsets: NDArrayF64,
    profiles: tuple[NDArrayF64, ...],
    n_d: int,
    n_long: int,
    limits: tuple[float, float],
) -> Lattice:
    """The Frenet lattice on ``refs`` (Werling et al.; module docstring): lateral quintics in
    time on each line times the longitudinal ``profiles``; route indices 0 .. len(refs) - 1."""
    v_end, t_end, t_lat, stop_time, tp, held, run_on = profiles
    max_curv, max_lat = limits
    v0, t = ctx.ego_speed, T_GRID
    # per line: the Frenet profiles and the reference state along s (R, [n_d,] n_long, 31);
    # everything after is elementwise and runs over all lines at once
    R, m = len(refs), len(t)
    ref_state = np.empty((4, R, n_long, m))  # x_r, y_r, heading, curvature
    offs_all = np.empty((R, n_d))
    start = np.empty((R, 6))  # s0, s0', s0'', d0, d0', d0'' per line
    for r, ref in enumerate(refs):
        start[r] = frenet_start(ref, v0, a0, ctx.ego_yaw_rate)
        d0 = start[r, 3]
        offs = offsets.copy()
        if abs(d0) <= cfg.lateral_range:  # keeping the current offset is always a sample
            offs[np.argmin(np.abs(offs - d0))] = d0
        offs_all[r] = offs
    # the profiles of all lines at once: the same operations as line by line, bit for bit
    lat_prof = lateral_lines(start[:, 3:], offs_all, lateral_basis(t_lat))  # (3, R, n_d, ...)
    lon_prof = _longitudinal(
        start[:, 0, None], start[:, 1, None], start[:, 2, None], v_end, t_end, tp, held, run_on
    )  # (3, R, n_long, 31)
    stops_in_arc_length(lat_prof, start, offs_all, lon_prof, v_end)
    for r, ref in enumerate(refs):
        # the reference line is read once per longitudinal profile (s does not depend on i)
        ref_state[:, r] = ref.interpolate(lon_prof[0, r])  # (n_long, 31)
    # all pairs (line r, lateral i, longitudinal j): (R, n_d, n_long, 31), flattened to
    # (R * n_d * n_long, 31) in the documented sample order
    count = R * n_d * n_long
    shape = (R, n_d, n_long, m)
    dd = lat_prof[0].reshape(-1, m)
    ss = np.broadcast_to(lon_prof[0][:, None], shape).reshape(-1, m)
    ext = _kernels.compiled()
    if ext is not None:  # the same operations in one pass (riskmap/_kernels_c.c)
        xy, jerk = np.empty((count, m, 2)), np.empty((count, m))
        yaw, v, a, curv = (np.empty((count, m)) for _ in range(4))
        excess = np.empty(count)
        ext.lattice_states(
            ref_state, lon_prof, lat_prof, xy, yaw, v, a, curv, jerk, excess, R, n_d, n_long,
            m, 0.0, max_curv, cfg.max_accel, cfg.min_accel, max_lat, cfg.max_heading_dev, DT,
        )  # fmt: skip
        excess = _crooked_stops(yaw, v, ref_state[2][:, None, :, -1], refs, n_d, cfg, excess)
        return Lattice(
            xy=xy, yaw=yaw, v=v, a=a, curvature=curv, jerk=jerk, s=ss, d=dd,
            **_sample_labels(R, n_d, n_long, offs_all, v_end, stop_time, excess),
        )  # fmt: skip
    x_r, y_r, th, kr = (x[:, None] for x in ref_state)
    xy, yaw, v, a, curv = (
        x.reshape(count, m, *x.shape[4:])
        for x in cartesian_states(
            x_r,
            y_r,
            th,
            kr,
            lon_prof[1][:, None],
            lon_prof[2][:, None],
            lat_prof[0],
            lat_prof[1],
            lat_prof[2],
            0.0,
        )
    )
    ss_d = np.broadcast_to(lon_prof[1][:, None], shape).reshape(-1, m)
    th_all = np.broadcast_to(th, shape).reshape(-1, m)
    jerk, excess = _jerk_and_excess(v, a, curv, cfg, max_curv, max_lat, moving_speed=1.0)
    direction_ok = np.all(ss_d[:, 1:] >= -0.2, axis=1) & np.all(
        (v[:, 1:] < 0.01) | (np.abs(wrap_angle(yaw[:, 1:] - th_all[:, 1:])) <= cfg.max_heading_dev),
        axis=1,
    )
    excess = np.where(direction_ok, excess, np.inf)  # reversing / crabbing: never
    excess = _crooked_stops(yaw, v, ref_state[2][:, None, :, -1], refs, n_d, cfg, excess)
    return Lattice(
        xy=xy, yaw=yaw, v=v, a=a, curvature=curv, jerk=jerk, s=ss, d=dd,
        **_sample_labels(R, n_d, n_long, offs_all, v_end, stop_time, excess),
    )  # fmt: skip


def _crooked_stops(
    yaw: NDArrayF64,
    v: NDArrayF64,
    th_end: NDArrayF64,
    refs: list[ReferenceLine],
    n_d: int,
    cfg: LatticeConfig,
    excess: NDArrayF64,
) -> NDArrayF64:
    """``excess`` (S,) with the crooked stops (:func:`stop_heading_ok`) set to inf. ``yaw``,
    ``v`` (S, 31); ``th_end`` (R, 1, n_long) the line heading at each profile's last station
    (rad, ego frame), the same for every lateral offset."""
    R, n_long = th_end.shape[0], th_end.shape[-1]
    line_end = np.broadcast_to(th_end, (R, n_d, n_long)).reshape(-1)
    now = np.repeat([heading_offset(ref) for ref in refs], n_d * n_long)
    ok = stop_heading_ok(yaw[:, -1], line_end, v[:, -1], now, cfg.stop_heading_dev)
    return np.where(ok, excess, np.inf)


class SampleLabels(TypedDict):
    """The per-sample fields of :class:`Lattice` besides the states (its keyword arguments)."""

    route_index: NDArrayInt
    d_end: NDArrayF64
    v_end: NDArrayF64
    stop_time: NDArrayF64
    feasible: NDArrayBool
    excess: NDArrayF64
    grid: tuple[int, int]


def _sample_labels(
    R: int,
    n_d: int,
    n_long: int,
    offs: NDArrayF64,
    v_end: NDArrayF64,
    stop_time: NDArrayF64,
    excess: NDArrayF64,
) -> SampleLabels:
    """The per-sample fields of :class:`Lattice` besides the states: line, end offset (from
    ``offs`` (R, n_d)), end speed, stop time (``v_end``, ``stop_time`` (n_long,)), feasibility
    and excess (S,), and the grid."""
    return {
        "route_index": np.repeat(np.arange(R, dtype=np.int64), n_d * n_long),
        "d_end": np.repeat(offs.reshape(-1), n_long),
        "v_end": np.tile(v_end, R * n_d),
        "stop_time": np.tile(stop_time, R * n_d),
        "feasible": excess <= 0.0,
        "excess": excess,
        "grid": (n_d, n_long),
    }


def _longitudinal(
    s0: float | NDArrayF64,
    v0: float | NDArrayF64,
    a0: float | NDArrayF64,
    v_end: NDArrayF64,
    t_end: NDArrayF64,
    tp: NDArrayF64,
    held: NDArrayF64,
    run_on: NDArrayF64,
) -> NDArrayF64:
    """Quartic longitudinal profiles from (s0, v0, a0) to (v_end, 0) at t_end, then held at
    v_end: (3, n_long, 31) [s, s_dot, s_ddot] on ``T_GRID`` (m, m/s, m/s^2); for R starts at
    once (``s0``, ``v0``, ``a0`` (R, 1), the same operations bit for bit) (3, R, n_long, 31).
    ``tp`` (n_long, 31, 5) are the powers of min(t, t_end), ``held`` (n_long, 31) where
    t > t_end, ``run_on`` (n_long, 31) the distance covered at v_end since t_end."""
    powers = np.arange(5)
    lon = quartic_coefficients(s0, v0, a0, v_end, t_end)  # ([R,] n_long, 5)
    s = np.einsum("lmk,...lk->...lm", tp, lon) + run_on
    s_d = np.einsum("lmk,...lk->...lm", tp[..., :4], lon[..., 1:] * powers[1:])
    s_dd = np.einsum("lmk,...lk->...lm", tp[..., :3], lon[..., 2:] * powers[2:] * (powers[2:] - 1))
    return np.stack((s, np.where(held, v_end[:, None], s_d), np.where(held, 0.0, s_dd)))


def _lowspeed_lattice(
    ctx: DrivingContext,
    refs: list[ReferenceLine],
    cfg: LatticeConfig,
    a0: float,
    offsets: NDArrayF64,
    profiles: tuple[NDArrayF64, ...],
    n_d: int,
    n_long: int,
    limits: tuple[float, float],
) -> Lattice:
    """Paths in the plane on ``refs`` (below ``cfg.low_speed``, or lines far from the ego's
    heading): every (line, offset, profile) a path from the ego's pose into the line
    (:mod:`riskmap.lowspeed`), travelled with the longitudinal profile in arc length; route
    indices 0 .. len(refs) - 1. Same sizes and order as the Frenet lattice; the
    kinematic limits apply at every moving point (curvature included: a path is steered at
    any speed), and the heading limit does not (the motion is along the heading by
    construction)."""
    v_end, t_end, _, stop_time, tp, held, run_on = profiles
    max_curv, max_lat = limits
    t, v0 = T_GRID, ctx.ego_speed
    ell, ell_d, ell_dd = _longitudinal(0.0, v0, a0, v_end, t_end, tp, held, run_on)
    standing = v0 <= 0.5  # no path curvature is measured; the wheels may be steered first
    k0 = 0.0 if standing else ctx.ego_yaw_rate / v0
    R, m = len(refs), len(t)
    per = n_d * n_long
    xy, yaw, curv, ss, dd = (np.empty((R * per, m, 2)), *(np.empty((R * per, m)) for _ in range(4)))
    offs_all = np.empty((R, n_d))
    for r, ref in enumerate(refs):
        _, d0 = ref.origin_frenet
        offs = offsets.copy()
        if abs(d0) <= cfg.lateral_range:  # keeping the current offset is always a sample
            offs[np.argmin(np.abs(offs - d0))] = d0
        offs_all[r] = offs
        rows = slice(r * per, (r + 1) * per)
        xy[rows], yaw[rows], curv[rows], ss[rows], dd[rows] = lowspeed_states(
            ref, offs, ell, k0, max_curv, free_start=standing
        )
    v = np.broadcast_to(ell_d, (R * n_d, n_long, m)).reshape(-1, m)
    a = np.broadcast_to(ell_dd, (R * n_d, n_long, m)).reshape(-1, m)
    jerk, excess = _jerk_and_excess(v, a, curv, cfg, max_curv, max_lat, moving_speed=0.01)
    # a car moves along its heading and turns no faster than its curvature allows: a path
    # that doubles back (a cusp between two points) or slides is never taken
    step = np.diff(xy, axis=1)  # (S, 30, 2)
    dist = np.hypot(step[..., 0], step[..., 1])
    turn = np.abs(wrap_angle(np.diff(yaw, axis=1)))
    mid = yaw[:, :-1] + 0.5 * wrap_angle(np.diff(yaw, axis=1))
    slide = np.abs(wrap_angle(np.arctan2(step[..., 1], step[..., 0]) - mid))
    along = np.all((dist < 1e-3) | ((slide < 0.3) & (turn <= max_curv * dist * 1.2 + 1e-3)), axis=1)
    ok = np.all(v[:, 1:] >= -0.2, axis=1) & along  # never reversing, sliding or doubling back
    line_end = np.concatenate(
        [ref.interpolate(ss[r * per : (r + 1) * per, -1])[2] for r, ref in enumerate(refs)]
    )  # (S,) rad
    now = np.repeat([heading_offset(ref) for ref in refs], per)
    ok &= stop_heading_ok(yaw[:, -1], line_end, v[:, -1], now, cfg.stop_heading_dev)
    excess = np.where(ok, excess, np.inf)
    return Lattice(
        xy=xy, yaw=yaw, v=np.ascontiguousarray(v), a=np.ascontiguousarray(a), curvature=curv,
        jerk=jerk, s=ss, d=dd,
        **_sample_labels(R, n_d, n_long, offs_all, v_end, stop_time, excess),
    )  # fmt: skip


def trajectory_lattice(ctx: DrivingContext, future: NDArrayF64) -> Lattice:
    """A given trajectory (e.g. the logged demonstration) as a one-sample :class:`Lattice`.

    So the demonstration is measured by exactly the code that measures the samples
    (:func:`riskmap.measurements.measure`). Point 0 is the ego at t = 0 (origin, yaw 0, the
    context's speed and acceleration); speed and acceleration of the later points come from the
    given velocities and their finite differences, curvature from the yaw rate over the speed
    (0 below 1 m/s), Frenet coordinates from the projection onto the first route line.

    Args:
        future: (30, 5) [x, y, yaw, vx, vy] at t = 0.1 ... 3.0 s, ego frame (m, rad, m/s).

    Returns:
        Lattice with S = 1 (arrays (1, 31, ...)), ``route_index`` 0, feasible True.
    """
    f = np.asarray(future, dtype=np.float64)
    if f.shape != (STEPS, 5) or not np.isfinite(f).all():
        raise ValueError(f"future must be a finite ({STEPS}, 5) array; got {f.shape}")
    xy = np.vstack((np.zeros((1, 2)), f[:, :2]))
    yaw = np.unwrap(np.concatenate(([0.0], f[:, 2])))
    v = np.concatenate(([ctx.ego_speed], np.hypot(f[:, 3], f[:, 4])))
    a = np.gradient(v, DT)
    a[0] = ctx.ego_accel
    yaw_rate = np.gradient(yaw, DT)
    curvature = np.where(v > 1.0, yaw_rate / np.maximum(v, 1e-6), 0.0)
    s, d = ctx.routes[0].project_brute(xy)

    def one(x: NDArrayF64) -> NDArrayF64:
        return np.asarray(x, dtype=np.float64)[None]

    return Lattice(
        xy=xy[None],
        yaw=one(yaw),
        v=one(v),
        a=one(a),
        curvature=one(curvature),
        jerk=one(np.gradient(a, DT)),
        s=one(s),
        d=one(d),
        route_index=np.zeros(1, dtype=np.int64),
        d_end=one(d[-1:]).reshape(1),
        v_end=one(v[-1:]).reshape(1),
        stop_time=np.full(1, np.nan),
        feasible=np.ones(1, dtype=bool),
        excess=np.zeros(1),
        grid=(1, 1),
    )


__all__ = [
    "HORIZON_S",
    "STEPS",
    "STOP_MIN_TRAVEL_M",
    "T_GRID",
    "LateralBasis",
    "Lattice",
    "LatticeConfig",
    "cartesian_states",
    "frenet_start",
    "frenet_to_cartesian",
    "grid_sizes",
    "heading_offset",
    "lateral_basis",
    "lateral_lines",
    "lateral_profiles",
    "poly_eval",
    "quartic_coefficients",
    "quintic_coefficients",
    "sample_lattice",
    "stop_heading_ok",
    "stops_in_arc_length",
    "trajectory_lattice",
]
