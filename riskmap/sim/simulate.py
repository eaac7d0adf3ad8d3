"""One SUMO simulation (libsumo, in-process) recorded as a :class:`~riskmap.scene.Scene`.

:func:`simulate` builds a network (:mod:`riskmap.sim.network`), random traffic
(:mod:`riskmap.sim.traffic`), parks a few cars as obstacles, runs libsumo at ``step_s`` (0.1 s)
for ``warmup_s`` unrecorded seconds and ``duration_s`` recorded ones, and returns a Scene of
source ``"sumo"`` in SUMO's network frame (metres, x east, y north; yaw radians CCW from +x).

libsumo holds one simulation per process: :func:`simulate` refuses a second call in the same
process (run several through :func:`riskmap.sim.generate_scenes`, one process each).

What is recorded, and how it is converted (every step, through two context subscriptions that
cover the whole network, one for vehicles and one for persons):

* SUMO's position is the **front-bumper centre** and its angle is compass degrees (0 north,
  clockwise), ``yaw = pi/2 - radians(angle)``. The **box** runs from the front bumper back
  ``length`` m (the vType's) along the path the front bumper itself travelled (recorded from
  ``PRE_ROLL_S`` before the first frame; before a track has that much path, straight back along
  SUMO's heading): the box centre is the midpoint of front and rear bumper, the box heading the
  direction rear -> front. On a straight lane this is exactly ``centre = front - (length/2) *
  (cos yaw, sin yaw)``; in a turn the box is the chord of the path (a rigid body cutting the
  corner), not a tangent sticking out of it (which for a 12 m bus on a 10 m-radius turn puts
  the box centre 1.7 m and the rear 5.6 m outside the path). The heading follows the motion.
* **Smoothing** (SUMO's accelerations are noisy: speeds change within one 0.1 s step, jerk p99
  ~25 m/s^3 with Krauss, emergency stops at the vType's emergency deceleration): the centres
  are fitted, per track and per contiguous run of frames, by a local-linear regression with
  Gaussian weights (``smooth_sigma_s``, 0.2 s by default, window +-3 sigma). The fit's
  intercept is the position, its slope the velocity ``[vx, vy]``; in the interior this is
  Gaussian smoothing and a derivative-of-Gaussian velocity, at the ends of a run it stays
  unbiased for motion at constant velocity (plain smoothing would pull the first and last frames
  inwards). The heading unit vector is fitted the same way (internal-lane shapes turn in steps
  of ~18 deg). A one-step speed change dv becomes an acceleration of ~dv / (sqrt(2 pi) sigma)
  spread over ~0.5 s; positions move by at most a few cm on straight roads. Motor vehicles drive
  SUMO's IDM (smoother than Krauss: measured jerk p99 ~6 m/s^3 after smoothing against 13
  (IDM) / 23 (Krauss) raw), with emergency decelerations of 7-9 m/s^2 by vType, so the derived
  acceleration stays within physical limits (min ~-8 m/s^2, |a| p99 < 3 m/s^2). A run breaks,
  and the track splits (``"<id>#1"``), where an object is missing or jumps more than ``JUMP_M``
  in one step (a teleport).
* **Traffic lights**: one :class:`~riskmap.scene.TrafficLight` per controlled incoming vehicle
  lane, the stop line across the lane's end; its state per frame comes from
  ``trafficlight.getRedYellowGreenState``, per link: ``G``/``g`` green, ``y`` yellow, ``r``,
  ``u`` (red-yellow) and ``s`` (stop, then go) red, ``o``/``O`` (off) unknown. A lane's links can
  differ (e.g. a protected-left phase): the lane takes its straight link's state where it has
  one, else the most restrictive of its links; ``meta["light_disagreement"]`` is the fraction of
  light-frames where the lane's links disagreed.
* **Parked cars** are stopped on their lane for the whole run (``vehicle.setStop``, no
  ``parking``, so they block the lane) and become :class:`~riskmap.scene.StaticObstacle` boxes,
  not tracks.
* **Types**: passenger cars, delivery vans, trucks and buses are ``vehicle``; bicycles and
  motorcycles ``cyclist`` (as the AV2 reader maps motorcyclists); persons ``pedestrian``.
  ``meta["sumo_type"]`` keeps each track's SUMO vType id.

Collisions SUMO detects (``--collision.action warn``, junctions checked) are kept in
``meta["collisions"]`` as ``(first frame, collider, victim, kind)``, one per pair; vehicles are
not removed.
"""

from __future__ import annotations

import copy
import resource
import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from riskmap.contract import AGENT_TYPES
from riskmap.scene import Scene, SceneError, SceneMap
from riskmap.sim._tools import SimError, binary, import_libsumo
from riskmap.sim.conversion import (
    VEHICLE,
    RawLog,
    build_tracks,
    lane_lights,
    parked_obstacles,
)
from riskmap.sim.netmap import NetMap, read_net_map
from riskmap.sim.network import NetworkConfig, make_network
from riskmap.sim.traffic import PARKED, TrafficMix, choose_parking, make_trips

PRE_ROLL_S = 3.0  # s recorded before the first frame: path history for the rear, smoothing
MAX_VEHICLES_FACTOR = 1.25  # SUMO's --max-num-vehicles: this x the target (+ parked cars)
MAX_DEPART_DELAY_S = 20.0  # s a held-back insertion may wait before it is dropped
_SIMULATIONS_IN_PROCESS = 0


@dataclass(frozen=True)
class SimConfig:
    """One simulation run (seconds, m/s; the network and traffic are drawn per seed).

    Attributes:
        network: the network to build; None draws ``NetworkConfig.sample(seed)``.
        traffic: target vehicle / pedestrian counts and the class mix.
        warmup_s: simulated, not recorded, before the recording starts.
        duration_s: recorded; the scene has ``round(duration_s / step_s)`` frames.
        step_s: the simulation step and the scene's ``dt``.
        parked: parked cars (static obstacles) to place, on edges with >= 2 vehicle lanes.
        car_follow_model: SUMO model of the motor vehicles (``"IDM"``, ``"Krauss"``, ...).
        smooth_sigma_s: Gaussian width of the trajectory fit (0 disables smoothing).
        time_to_teleport_s: SUMO's jam teleport time (-1 disables teleports).
    """

    network: NetworkConfig | None = None
    traffic: TrafficMix = field(default_factory=TrafficMix)
    warmup_s: float = 60.0
    duration_s: float = 100.0
    step_s: float = 0.1
    parked: int = 3
    car_follow_model: str = "IDM"
    smooth_sigma_s: float = 0.2
    time_to_teleport_s: float = 300.0


def sumo_args(
    config: SimConfig,
    seed: int,
    net: Path,
    vtypes: Path,
    routes: list[Path],
    workdir: Path,
    parked: int,
) -> list[str]:
    end = config.warmup_s + config.duration_s
    cap = round(MAX_VEHICLES_FACTOR * config.traffic.vehicles) + parked
    return [
        str(binary("sumo")),
        "--net-file",
        str(net),
        "--route-files",
        ",".join(str(r) for r in routes),
        "--additional-files",
        str(vtypes),
        "--begin",
        "0",
        "--end",
        f"{end + config.step_s:.3f}",
        "--step-length",
        f"{config.step_s}",
        "--seed",
        str(int(seed)),
        "--lateral-resolution",
        "0.4",
        "--collision.action",
        "warn",
        "--collision.check-junctions",
        "true",
        "--time-to-teleport",
        f"{config.time_to_teleport_s}",
        # insertion control: the trip rate is an estimate, so cap the vehicles present (queued
        # insertions wait, and are dropped after MAX_DEPART_DELAY_S)
        "--max-num-vehicles",
        str(cap),
        "--max-depart-delay",
        f"{MAX_DEPART_DELAY_S}",
        "--ignore-route-errors",
        "true",
        "--no-step-log",
        "true",
        "--no-warnings",
        "true",
        "--duration-log.disable",
        "true",
        "--error-log",
        str(workdir / "sumo.errors.log"),
    ]


def add_parked(ls: Any, parking: list[tuple[str, int, float]]) -> list[str]:
    """Insert the parked cars ``parking`` (edge id, lane index, position m: see
    :func:`riskmap.sim.traffic.choose_parking`) into the running simulation ``ls`` (libsumo) as
    vehicles of vType ``parked`` stopped for good (``setStop``, no ``parking``: they block their
    lane); returns their ids ``parked0``, ``parked1``, ... They appear at the next step."""
    ids = []
    for i, (edge, lane, pos) in enumerate(parking):
        vid, rid = f"parked{i}", f"parked_route{i}"
        ls.route.add(rid, [edge])
        ls.vehicle.add(
            vid,
            rid,
            typeID=PARKED.id,
            depart="now",
            departLane=str(lane),
            departPos=f"{pos:.2f}",
            departSpeed="0",
        )
        ls.vehicle.setStop(vid, edge, pos=pos, laneIndex=lane, duration=1e6)
        ids.append(vid)
    return ids


def _run_sumo(
    config: SimConfig,
    seed: int,
    net: Path,
    netmap: NetMap,
    vtypes: Path,
    routes: list[Path],
    parking: list[tuple[str, int, float]],
    workdir: Path,
) -> RawLog:
    """Run libsumo (once per process) and record every vehicle and person each step."""
    global _SIMULATIONS_IN_PROCESS
    if _SIMULATIONS_IN_PROCESS:
        raise SimError(
            "libsumo runs one simulation per process; use riskmap.sim.generate_scenes (one "
            "process per seed) or a fresh process"
        )
    _SIMULATIONS_IN_PROCESS += 1
    ls = import_libsumo()
    import traci.constants as tc

    t0 = time.perf_counter()
    ls.start(sumo_args(config, seed, net, vtypes, routes, workdir, len(parking)))
    try:
        parked_ids = add_parked(ls, parking)
        parked_set = set(parked_ids)
        variables = [tc.VAR_POSITION, tc.VAR_ANGLE, tc.VAR_SPEED]
        j_veh, j_per = netmap.junction_ids[0], netmap.junction_ids[-1]
        ls.junction.subscribeContext(j_veh, tc.CMD_GET_VEHICLE_VARIABLE, 1e7, variables)
        ls.junction.subscribeContext(j_per, tc.CMD_GET_PERSON_VARIABLE, 1e7, variables)
        t_load = time.perf_counter() - t0

        n_rec = round(config.duration_s / config.step_s)
        n_pre = round(PRE_ROLL_S / config.step_s)  # recorded, dropped after conversion
        n_warm = max(round(config.warmup_s / config.step_s) - n_pre, 0)
        for _ in range(n_warm):
            ls.simulationStep()
        t_warm = time.perf_counter() - t0 - t_load

        index: dict[str, int] = {}
        ids: list[str] = []
        info: list[tuple[float, float, str, str]] = []
        rec_k: list[int] = []
        rec_t: list[int] = []
        rec_x: list[float] = []
        rec_y: list[float] = []
        rec_a: list[float] = []
        rec_v: list[float] = []
        lights: dict[str, list[str]] = {t: [] for t in netmap.tls_ids}
        collisions: list[tuple[int, str, str, str]] = []
        seen_pairs: set[tuple[str, str]] = set()
        parked_at_start: dict[str, tuple[float, float]] = {}
        POS, ANG, SPD = tc.VAR_POSITION, tc.VAR_ANGLE, tc.VAR_SPEED
        veh_info, per_info = ls.vehicle, ls.person
        for k in range(-n_pre, n_rec):
            ls.simulationStep()
            for domain, results in (
                (veh_info, ls.junction.getContextSubscriptionResults(j_veh)),
                (per_info, ls.junction.getContextSubscriptionResults(j_per)),
            ):
                for oid in sorted(results):
                    if oid in parked_set:
                        continue
                    n = index.get(oid)
                    if n is None:
                        n = index[oid] = len(ids)
                        ids.append(oid)
                        if domain is per_info:
                            info.append(
                                (
                                    domain.getLength(oid),
                                    domain.getWidth(oid),
                                    "pedestrian",
                                    domain.getTypeID(oid),
                                )
                            )
                        else:
                            info.append(
                                (
                                    domain.getLength(oid),
                                    domain.getWidth(oid),
                                    domain.getVehicleClass(oid),
                                    domain.getTypeID(oid),
                                )
                            )
                    d = results[oid]
                    x, y = d[POS]
                    rec_k.append(k)
                    rec_t.append(n)
                    rec_x.append(x)
                    rec_y.append(y)
                    rec_a.append(d[ANG])
                    rec_v.append(d[SPD])
            if k < 0:
                continue
            if k == 0:  # parked cars standing when the recording starts
                alive = set(ls.vehicle.getIDList())
                parked_at_start = {v: ls.vehicle.getPosition(v) for v in parked_ids if v in alive}
            for tls, states in lights.items():
                states.append(ls.trafficlight.getRedYellowGreenState(tls))
            for c in ls.simulation.getCollisions():
                pair = (c.collider, c.victim)
                if pair not in seen_pairs:  # SUMO reports a lasting overlap every step
                    seen_pairs.add(pair)
                    collisions.append((k, c.collider, c.victim, c.type))
        t_rec = time.perf_counter() - t0 - t_load - t_warm

        parked = []
        alive = set(ls.vehicle.getIDList())
        for vid in parked_ids:
            if vid not in alive or vid not in parked_at_start:
                continue  # not inserted in time, or gone: not an obstacle of the whole scene
            x, y = ls.vehicle.getPosition(vid)
            if np.hypot(x - parked_at_start[vid][0], y - parked_at_start[vid][1]) > 0.01:
                continue  # it moved
            parked.append(
                (
                    vid,
                    x,
                    y,
                    ls.vehicle.getAngle(vid),
                    ls.vehicle.getLength(vid),
                    ls.vehicle.getWidth(vid),
                )
            )
        teleports = int(ls.simulation.getStartingTeleportNumber())
    finally:
        ls.close()
    return RawLog(
        ids=ids,
        info=info,
        k=np.asarray(rec_k, dtype=np.int64),
        track=np.asarray(rec_t, dtype=np.int64),
        xy=np.column_stack([rec_x, rec_y]).astype(np.float64).reshape(-1, 2),
        angle=np.asarray(rec_a, dtype=np.float64),
        speed=np.asarray(rec_v, dtype=np.float64),
        lights=lights,
        parked=parked,
        collisions=collisions,
        teleports=teleports,
        timings={"load_s": t_load, "warmup_s": t_warm, "record_s": t_rec},
    )


def _cpu_s() -> float:
    """CPU seconds of this process and its finished children (the machine may be shared)."""
    own = resource.getrusage(resource.RUSAGE_SELF)
    kids = resource.getrusage(resource.RUSAGE_CHILDREN)
    return own.ru_utime + own.ru_stime + kids.ru_utime + kids.ru_stime


# ---------------------------------------------------------------------------------------------
# Public API
# ---------------------------------------------------------------------------------------------
def simulate(config: SimConfig, seed: int, workdir: Path) -> Scene:
    """Network + traffic + one recorded libsumo run -> Scene (see the module docstring).

    Args:
        config: what to simulate; the network (if ``config.network`` is None), the trips, the
            parked cars and SUMO itself are all seeded from ``seed``.
        seed: same seed and config, bit-identical arrays.
        workdir: folder for the network, trip and log files (created if missing).

    Returns:
        A Scene with ``scene_id`` ``"sumo-<seed>"``, source ``"sumo"``, K =
        ``round(duration_s / step_s)`` frames (t = 0 at the first recorded step), every vehicle
        and person as a track, the ego the vehicle track observed longest (any other vehicle can
        be taken with :func:`with_ego`). ``meta`` holds the seed, the configs, counts, SUMO's
        collisions and teleports, and timings (s).

    Raises:
        SimError: a tool failed, or a simulation already ran in this process.
    """
    if _SIMULATIONS_IN_PROCESS:
        raise SimError(
            "libsumo runs one simulation per process; use riskmap.sim.generate_scenes (one "
            "process per seed) or a fresh process"
        )
    t0 = time.perf_counter()
    cpu0 = _cpu_s()
    workdir = Path(workdir)
    workdir.mkdir(parents=True, exist_ok=True)
    net_config = config.network or NetworkConfig.sample(seed)
    net = make_network(seed, workdir, net_config)
    netmap = read_net_map(net)
    t_net = time.perf_counter() - t0
    vtypes, routes = make_trips(
        net,
        netmap,
        workdir,
        seed,
        config.warmup_s + config.duration_s,
        config.traffic,
        config.car_follow_model,
        pedestrians=net_config.sidewalks,
        kind=net_config.kind,
    )
    t_trips = time.perf_counter() - t0 - t_net
    rng = np.random.default_rng([int(seed), 0x7061726B])  # "park"
    parking = choose_parking(netmap, config.parked, rng)
    raw = _run_sumo(config, seed, net, netmap, vtypes, routes, parking, workdir)

    t1 = time.perf_counter()
    K = round(config.duration_s / config.step_s)
    if not raw.ids:
        raise SimError(f"seed {seed}: nothing moved in the recorded window")
    tracks, extra = build_tracks(raw, K, config.step_s, config.smooth_sigma_s)
    lights, disagreement = lane_lights(netmap, raw, K)
    scene_map = SceneMap(
        lanes=netmap.lanes,
        crosswalks=netmap.crosswalks,
        traffic_lights=lights,
        static_obstacles=parked_obstacles(raw),
    )
    n_vehicles = int((tracks.types == VEHICLE).sum())
    timings = {
        "network_s": t_net,
        "trips_s": t_trips,
        **raw.timings,
        "post_s": time.perf_counter() - t1,
    }
    timings["total_s"] = time.perf_counter() - t0
    timings["cpu_s"] = _cpu_s() - cpu0  # this process + its SUMO tool subprocesses
    meta: dict[str, Any] = {
        "seed": int(seed),
        "network_id": f"sumo-net-{seed}",
        "net_file": str(net),
        "network": asdict(net_config),
        "sim": {k: v for k, v in asdict(config).items() if k != "network"},
        "num_vehicle_tracks": n_vehicles,
        "num_tracks": tracks.num_tracks,
        "mean_present": float(tracks.valid.sum(axis=0).mean()),
        "mean_vehicles_present": float(tracks.valid[tracks.types == VEHICLE].sum(axis=0).mean()),
        "collisions": raw.collisions,
        "teleports": raw.teleports,
        "light_disagreement": disagreement,
        "timings": timings,
        **extra,
    }
    try:
        return Scene(
            scene_id=f"sumo-{seed}",
            source="sumo",
            timestamps=np.round(np.arange(K) * config.step_s, 6),
            tracks=tracks,
            map=scene_map,
            dt=config.step_s,
            meta=meta,
        )
    except SceneError as exc:
        raise SimError(f"seed {seed}: the recorded scene is invalid: {exc}") from exc


def with_ego(scene: Scene, track_index: int) -> Scene:
    """The same scene with another vehicle as the ego (arrays shared, nothing re-validated).

    ``scene_id`` becomes ``"<base id>@<track id>"`` (``meta["base_scene_id"]`` keeps the base, so
    that all egos of one simulation can be kept in the same data split).

    Raises:
        SceneError: ``track_index`` is not a vehicle track that is valid at some frame.
    """
    tr = scene.tracks
    if not 0 <= track_index < tr.num_tracks:
        raise SceneError(f"track {track_index} outside 0..{tr.num_tracks - 1}")
    if int(tr.types[track_index]) != VEHICLE:
        raise SceneError(
            f"track {tr.track_ids[track_index]!r} is a {AGENT_TYPES[tr.types[track_index]]}, "
            "not a vehicle"
        )
    if not tr.valid[track_index].any():
        raise SceneError(f"track {tr.track_ids[track_index]!r} is never valid")
    out = copy.copy(scene)
    out.tracks = replace(tr, ego_index=int(track_index))
    base = scene.meta.get("base_scene_id", scene.scene_id)
    out.scene_id = f"{base}@{tr.track_ids[track_index]}"
    out.meta = {**scene.meta, "base_scene_id": base}
    return out


def ego_windows(
    scene: Scene, history: int = 16, horizon: int = 30, stride: int = 1
) -> list[tuple[int, int]]:
    """(track index, frame k) pairs where a vehicle track is valid on k-history+1 ... k+horizon.

    Only frames with ``k % stride == 0``; the same rule as
    :func:`riskmap.extract.frames_with_history` with each vehicle track as the ego. With the
    default 16 + 30 frames a track observed for T frames gives T - 45 windows at stride 1.
    """
    tr = scene.tracks
    K = scene.num_frames
    span = history + horizon
    if span > K:
        return []
    c = np.concatenate(
        [np.zeros((tr.num_tracks, 1), dtype=np.int64), np.cumsum(tr.valid, axis=1)], axis=1
    )
    ks = np.arange(history - 1, K - horizon)
    full = (c[:, ks + horizon + 1] - c[:, ks - history + 1]) == span  # (N, len(ks))
    full &= (tr.types == VEHICLE)[:, None]
    full &= (ks % stride == 0)[None, :]
    n, j = np.nonzero(full)
    return list(zip(n.tolist(), ks[j].tolist(), strict=True))
