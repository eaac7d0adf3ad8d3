"""What one SUMO run recorded (:class:`RawLog`: front-bumper positions, compass angles, light
strings, parked cars) converted into the Scene's tracks, lights and obstacles, vectorised over
tracks and frames (see :mod:`riskmap.sim.simulate` for the conventions and the smoothing).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, cast

import numpy as np

from riskmap.contract import AGENT_TYPES, LIGHT_STATES
from riskmap.scene import StaticObstacle, Tracks, TrafficLight
from riskmap.sim.netmap import NetMap
from riskmap.types import NDArrayBool, NDArrayF64, NDArrayInt

JUMP_M = 5.0  # m in one step: a track jumping further starts a new run (teleport)
INVALID_XY = 1e7  # |coordinate| above this is SUMO's INVALID_DOUBLE_VALUE
VEHICLE = AGENT_TYPES.index("vehicle")
PEDESTRIAN = AGENT_TYPES.index("pedestrian")
CYCLIST = AGENT_TYPES.index("cyclist")
RED, YELLOW, GREEN, UNKNOWN = (LIGHT_STATES.index(s) for s in ("red", "yellow", "green", "unknown"))
VCLASS_TYPE: dict[str, int] = {
    "bicycle": CYCLIST,
    "motorcycle": CYCLIST,
    "moped": CYCLIST,
    "pedestrian": PEDESTRIAN,
}


# SUMO signal characters -> LIGHT_STATES codes
LIGHT_LUT = np.full(256, UNKNOWN, dtype=np.int64)


for _ch, _code in {
    "G": GREEN,
    "g": GREEN,
    "y": YELLOW,
    "Y": YELLOW,
    "r": RED,
    "u": RED,
    "s": RED,
}.items():
    LIGHT_LUT[ord(_ch)] = _code


# ---------------------------------------------------------------------------------------------
# Raw log
# ---------------------------------------------------------------------------------------------
@dataclass
class RawLog:
    """What the step loop recorded (front-bumper positions, compass angles)."""

    ids: list[str]  # per track, in order of first appearance
    info: list[tuple[float, float, str, str]]  # per track: length, width, vClass, type id
    k: NDArrayInt  # (R,) frame of each record (negative: pre-roll before the first frame)
    track: NDArrayInt  # (R,) track of each record
    xy: NDArrayF64  # (R, 2) front-bumper centre, m
    angle: NDArrayF64  # (R,) compass degrees
    speed: NDArrayF64  # (R,) m/s
    lights: dict[str, list[str]]  # tls id -> K state strings
    parked: list[tuple[str, float, float, float, float, float]]  # id, x, y, angle, len, width
    collisions: list[tuple[int, str, str, str]]
    teleports: int
    timings: dict[str, float]


# ---------------------------------------------------------------------------------------------
# Post-processing (vectorised over tracks and frames)
# ---------------------------------------------------------------------------------------------
def _wrap(a: NDArrayF64) -> NDArrayF64:
    """Angles (rad, any shape) wrapped to (-pi, pi]."""
    return np.pi - np.mod(np.pi - a, 2.0 * np.pi)


def compass_to_yaw(angle_deg: NDArrayF64) -> NDArrayF64:
    """SUMO compass degrees (0 north, clockwise) -> yaw radians CCW from +x, in (-pi, pi]."""
    return _wrap(np.pi / 2.0 - np.deg2rad(angle_deg))


def front_to_center(front: NDArrayF64, yaw: NDArrayF64, length: NDArrayF64) -> NDArrayF64:
    """Box centres (..., 2) from front-bumper centres (..., 2), yaw (...) rad, length (...) m."""
    return cast(
        NDArrayF64, front - 0.5 * length[..., None] * np.stack([np.cos(yaw), np.sin(yaw)], axis=-1)
    )


def runs(xy: NDArrayF64, valid: NDArrayBool, jump_m: float = JUMP_M) -> NDArrayInt:
    """Run labels (N, K): contiguous valid frames without a jump > ``jump_m`` share a label
    (unique over the array); -1 where not valid. ``xy`` (N, K, 2) m."""
    step = np.linalg.norm(np.diff(xy, axis=1), axis=-1)  # (N, K-1)
    cont = valid[:, 1:] & valid[:, :-1] & (step <= jump_m)
    start = valid.copy()
    start[:, 1:] &= ~cont
    label = np.cumsum(start.ravel()).reshape(valid.shape) - 1
    return np.where(valid, label, -1)


def local_linear(
    values: NDArrayF64, run: NDArrayInt, sigma: float
) -> tuple[NDArrayF64, NDArrayF64, NDArrayBool]:
    """Gaussian-weighted local-linear fit along axis 1 within runs.

    Args:
        values: (N, K, D) samples; run: (N, K) labels from :func:`runs` (-1: no sample);
        sigma: Gaussian width in frames (> 0); the window is +-ceil(3 sigma) frames.

    Returns:
        (level (N, K, D), slope per frame (N, K, D), ok (N, K)): the fit at each frame of a
        run; ``ok`` is False where the run is too short for a slope (a single frame), where
        level is the sample itself and slope 0.
    """
    N, K, D = values.shape
    R = int(np.ceil(3.0 * sigma))
    pad_v = np.pad(values, ((0, 0), (R, R), (0, 0)))
    pad_r = np.pad(run, ((0, 0), (R, R)), constant_values=-1)
    S0 = np.zeros((N, K))
    S1 = np.zeros((N, K))
    S2 = np.zeros((N, K))
    T0 = np.zeros((N, K, D))
    T1 = np.zeros((N, K, D))
    for o in range(-R, R + 1):
        w = np.exp(-0.5 * (o / sigma) ** 2) * ((pad_r[:, R + o : R + o + K] == run) & (run >= 0))
        v = pad_v[:, R + o : R + o + K]
        S0 += w
        S1 += w * o
        S2 += w * o * o
        T0 += w[..., None] * v
        T1 += (w * o)[..., None] * v
    det = S0 * S2 - S1 * S1
    ok = (run >= 0) & (det > 1e-9 * np.maximum(S0, 1e-12) ** 2)
    safe = np.where(ok, det, 1.0)[..., None]
    level = np.where(ok[..., None], (S2[..., None] * T0 - S1[..., None] * T1) / safe, values)
    slope = np.where(ok[..., None], (S0[..., None] * T1 - S1[..., None] * T0) / safe, 0.0)
    return level, slope, ok


def rear_from_path(
    front: NDArrayF64, heading: NDArrayF64, valid: NDArrayBool, length: NDArrayF64
) -> NDArrayF64:
    """Rear-bumper centres (N, K, 2) as the point ``length`` m back along the front's own path.

    Args:
        front: (N, K, 2) front-bumper centres, m; each row one run (valid frames contiguous).
        heading: (N, K, 2) unit headings (used before the path is ``length`` long: the rear is
            then extrapolated straight back from the run's first front position).
        valid: (N, K) bool; length: (N,) m.

    On a straight road this is ``front - length * heading``; in a turn the box becomes the chord
    of the path (the body cuts the corner as a rigid vehicle does) instead of a tangent sticking
    out of it. One ``np.interp`` over all rows (rows offset in arc length).
    """
    N, K, _ = front.shape
    step = np.linalg.norm(np.diff(front, axis=1), axis=-1)
    step = np.where(valid[:, 1:] & valid[:, :-1], step, 0.0)
    s = np.concatenate([np.zeros((N, 1)), np.cumsum(step, axis=1)], axis=1)  # (N, K) m
    first = np.argmax(valid, axis=1)
    rows = np.arange(N)
    s = s - s[rows, first][:, None]
    gap = float(s.max(initial=0.0)) + float(length.max(initial=0.0)) + 10.0  # m between rows
    offset = np.arange(N, dtype=np.float64)[:, None] * gap
    target = s - length[:, None]  # (N, K) arc length of the rear along the path
    flat = valid.ravel()
    xp = (s + offset).ravel()[flat]
    rear = np.stack(
        [np.interp((target + offset).ravel(), xp, front[..., d].ravel()[flat]) for d in (0, 1)],
        axis=-1,
    ).reshape(N, K, 2)
    p0 = front[rows, first][:, None, :]
    h0 = heading[rows, first][:, None, :]
    straight = p0 + target[..., None] * h0  # target < 0: behind the first position
    return np.where((target >= 0.0)[..., None], rear, straight)


def build_tracks(raw: RawLog, K: int, dt: float, sigma_s: float) -> tuple[Tracks, dict[str, Any]]:
    """Scatter the records into arrays, convert to box centres, split runs, smooth.

    Records with ``k < 0`` (the pre-roll) give the path history and the smoothing context of the
    first frames and are dropped at the end. A SUMO object that disappears and comes back, or
    jumps (a teleport), yields one track per run: the first keeps the SUMO id, later ones are
    ``"<id>#1"``, ``"<id>#2"``, ...
    """
    pre = int(max(0, -int(raw.k.min(initial=0))))
    KT = K + pre
    N0 = len(raw.ids)
    valid0 = np.zeros((N0, KT), dtype=bool)
    front0 = np.zeros((N0, KT, 2))
    angle0 = np.zeros((N0, KT))
    speed0 = np.zeros((N0, KT))
    ok_xy = (np.abs(raw.xy) < INVALID_XY).all(axis=1)
    t, k = raw.track[ok_xy], raw.k[ok_xy] + pre
    valid0[t, k] = True
    front0[t, k] = raw.xy[ok_xy]
    angle0[t, k] = raw.angle[ok_xy]
    speed0[t, k] = raw.speed[ok_xy]

    # one row per run
    label = runs(front0, valid0)
    n_runs = int(label.max(initial=-1) + 1)
    owner = np.zeros(n_runs, dtype=np.int64)
    tt, kk = np.nonzero(label >= 0)
    rr = label[tt, kk]
    owner[rr] = tt
    valid = np.zeros((n_runs, KT), dtype=bool)
    valid[rr, kk] = True
    front = np.zeros((n_runs, KT, 2))
    front[rr, kk] = front0[tt, kk]
    yaw_sumo = np.zeros((n_runs, KT))
    yaw_sumo[rr, kk] = compass_to_yaw(angle0[tt, kk])
    speed = np.zeros((n_runs, KT))
    speed[rr, kk] = speed0[tt, kk]
    sizes = np.array([raw.info[o][:2] for o in owner], dtype=np.float64).reshape(n_runs, 2)

    # box: from the rear (back along the front's path) to the front
    heading_sumo = np.stack([np.cos(yaw_sumo), np.sin(yaw_sumo)], axis=-1)
    rear = rear_from_path(front, heading_sumo, valid, sizes[:, 0])
    center = 0.5 * (front + rear)
    chord = front - rear
    norm = np.linalg.norm(chord, axis=-1, keepdims=True)
    heading = np.where(norm > 1e-6, chord / np.maximum(norm, 1e-12), heading_sumo)

    run = np.where(valid, np.arange(n_runs)[:, None], -1)
    if sigma_s > 0:
        sigma = sigma_s / dt
        pos, slope, ok = local_linear(center, run, sigma)
        hvec, _, _ = local_linear(heading, run, sigma)
        # single-frame runs: SUMO's speed along its heading
        vel = np.where(ok[..., None], slope / dt, speed[..., None] * heading)
        yaw = np.arctan2(hvec[..., 1], hvec[..., 0])
    else:
        pos, vel = center, speed[..., None] * heading
        yaw = np.arctan2(heading[..., 1], heading[..., 0])
    states = np.concatenate([pos, yaw[..., None], vel], axis=-1)[:, pre:]
    valid = valid[:, pre:]
    keep = valid.any(axis=1)  # runs that reach the recorded window
    states, valid, owner, sizes = states[keep], valid[keep], owner[keep], sizes[keep]
    states = np.where(valid[..., None], states, 0.0)

    nth = np.arange(owner.size) - np.searchsorted(owner, owner)  # 0 for a track's first run
    ids = [
        raw.ids[o] if j == 0 else f"{raw.ids[o]}#{j}"
        for o, j in zip(owner.tolist(), nth.tolist(), strict=True)
    ]
    vclass = [raw.info[o][2] for o in owner]
    types = np.array([VCLASS_TYPE.get(c, VEHICLE) for c in vclass], dtype=np.int64)
    lengths = valid.sum(axis=1)
    ego = int(np.argmax(np.where(types == VEHICLE, lengths, -1))) if owner.size else 0
    tracks = Tracks(
        track_ids=ids,
        states=states,
        valid=valid,
        sizes=sizes,
        types=types,
        ego_index=ego,
    )
    extra = {
        "sumo_type": [raw.info[o][3] for o in owner],
        "vclass": vclass,
        "split_tracks": int((nth > 0).sum()),
    }
    return tracks, extra


def lane_lights(netmap: NetMap, raw: RawLog, K: int) -> tuple[list[TrafficLight], float]:
    """TrafficLight per signal group with its (K,) states; and the disagreement fraction."""
    codes: dict[str, np.ndarray] = {}
    for tls, states in raw.lights.items():
        if not states:
            continue
        width = len(states[0])
        buf = np.frombuffer("".join(states).encode("ascii"), dtype=np.uint8)
        codes[tls] = LIGHT_LUT[buf.reshape(K, width)]
    out: list[TrafficLight] = []
    disagree = total = 0
    for g in netmap.signals:
        if g.tls_id not in codes:
            continue
        c = codes[g.tls_id][:, g.link_indices]  # (K, m)
        straight = [i for i, d in enumerate(g.directions) if d == "s"]
        state = (c[:, straight] if straight else c).min(axis=1)
        known = c != UNKNOWN
        hi = np.where(known, c, -1).max(axis=1)
        lo = np.where(known, c, UNKNOWN).min(axis=1)
        disagree += int(((hi >= 0) & (hi != lo)).sum())
        total += K
        out.append(
            TrafficLight(
                id=f"{g.tls_id}/{g.lane_id}", stop_line=g.stop_line, states=state, lane_id=g.lane_id
            )
        )
    return out, (disagree / total if total else 0.0)


def _box(center: NDArrayF64, yaw: float, length: float, width: float) -> NDArrayF64:
    """(4, 2) corners of a box (m) centred at ``center`` with heading ``yaw`` rad, CCW order."""
    c, s = np.cos(yaw), np.sin(yaw)
    local = 0.5 * np.array([[length, width], [-length, width], [-length, -width], [length, -width]])
    return cast(NDArrayF64, center + local @ np.array([[c, s], [-s, c]]))


def parked_obstacles(raw: RawLog) -> list[StaticObstacle]:
    out = []
    for vid, x, y, angle, length, width in raw.parked:
        yaw = float(compass_to_yaw(np.array(angle)))
        center = front_to_center(np.array([x, y]), np.array(yaw), np.array(length))
        out.append(StaticObstacle(id=vid, polygon=_box(center, yaw, length, width)))
    return out
