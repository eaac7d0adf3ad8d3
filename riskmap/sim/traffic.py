"""Random traffic for a network: vehicle types, trips from ``randomTrips.py``, parked cars.

Vehicle types (:data:`VEHICLE_TYPES`) are SUMO ``vType`` definitions with realistic sizes
(metres): four car body sizes, delivery vans and rigid trucks, city buses, motorcycles,
bicycles and pedestrians. Motor vehicles share one ``vTypeDistribution`` (``"motor"``) whose
probabilities follow :class:`TrafficMix`; bicycles and pedestrians get their own trips (they use
other lanes). Trips come from SUMO's ``randomTrips.py`` run with this process's interpreter,
seeded, validated by duarouter (``--validate``: unroutable trips are dropped), three runs
(motor vehicles, bicycles, pedestrians) in parallel.

Insertion rates are set from a target number of vehicles present at once: by Little's law the
period is the expected trip time over the target, where the trip time is estimated from the
network's size and speed limits (:func:`insertion_period`). The first quarter of the run inserts
at 2.5x that rate so that the warm-up fills the network.

Parked cars (:func:`choose_parking`) are static obstacles: each stands on one lane of an edge
with at least two vehicle lanes (traffic can pass), mid-edge, one per edge.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from riskmap.sim._tools import python, start, tool, wait
from riskmap.sim.netmap import NetMap


@dataclass(frozen=True)
class VType:
    """One SUMO vType: sizes m, accelerations m/s^2, speeds m/s; ``group`` is the mix class."""

    id: str
    vclass: str
    group: str
    length: float
    width: float
    share: float  # probability within its group
    accel: float
    decel: float
    emergency_decel: float
    max_speed: float
    min_gap: float = 2.5
    sigma: float = 0.5
    lat_alignment: str = "center"


VEHICLE_TYPES: tuple[VType, ...] = (
    VType("car_compact", "passenger", "car", 4.0, 1.70, 0.25, 2.8, 4.5, 8.0, 45.0),
    VType("car_sedan", "passenger", "car", 4.7, 1.82, 0.40, 2.6, 4.5, 8.0, 50.0),
    VType("car_suv", "passenger", "car", 4.9, 1.95, 0.25, 2.4, 4.5, 8.0, 50.0),
    VType("car_van", "passenger", "car", 5.3, 2.00, 0.10, 2.0, 4.0, 7.5, 42.0),
    VType("delivery", "delivery", "truck", 6.5, 2.20, 0.5, 1.6, 4.0, 7.0, 36.0),
    VType("truck", "truck", "truck", 10.0, 2.50, 0.5, 1.3, 4.0, 7.0, 25.0, 3.0),
    VType("bus", "bus", "bus", 12.0, 2.55, 1.0, 1.2, 4.0, 7.0, 25.0, 3.0),
    VType("motorcycle", "motorcycle", "motorcycle", 2.2, 0.80, 1.0, 4.0, 6.0, 9.0, 50.0),
    VType("bicycle", "bicycle", "bicycle", 1.8, 0.65, 1.0, 1.2, 3.0, 7.0, 6.5, 1.0, 0.5, "right"),
)
PEDESTRIAN = VType("pedestrian", "pedestrian", "pedestrian", 0.4, 0.6, 1.0, 1.5, 2.0, 5.0, 1.6)
PARKED = VType("parked", "passenger", "parked", 4.6, 1.85, 1.0, 2.6, 4.5, 8.0, 40.0)


@dataclass(frozen=True)
class TrafficMix:
    """Shares of the motor-vehicle insertions (sum to 1 with ``car``), and the other targets.

    ``vehicles``: target number of vehicles (all classes but pedestrians) present at once;
    ``bicycle``: bicycles as a share of ``vehicles``; ``pedestrians``: target number present at
    once (0 or no sidewalks: none).
    """

    vehicles: int = 60
    truck: float = 0.04
    bus: float = 0.03
    motorcycle: float = 0.04
    bicycle: float = 0.04
    pedestrians: int = 20

    @property
    def car(self) -> float:
        return 1.0 - self.truck - self.bus - self.motorcycle


def write_vtypes(path: Path, mix: TrafficMix, car_follow_model: str) -> None:
    """Write the vType additional file: distribution ``"motor"``, ``"bicycle"``, ``"pedestrian"``,
    ``"parked"``. ``car_follow_model`` is SUMO's model name (``"Krauss"``, ``"EIDM"``, ...)."""
    group_share = {"car": mix.car, "truck": mix.truck, "bus": mix.bus, "motorcycle": mix.motorcycle}

    def vtype(t: VType, probability: float | None, cfm: str) -> str:
        p = "" if probability is None else f' probability="{probability:.6f}"'
        return (
            f'    <vType id="{t.id}" vClass="{t.vclass}" length="{t.length}" width="{t.width}" '
            f'minGap="{t.min_gap}" accel="{t.accel}" decel="{t.decel}" '
            f'emergencyDecel="{t.emergency_decel}" maxSpeed="{t.max_speed}" '
            f'sigma="{t.sigma}" latAlignment="{t.lat_alignment}" carFollowModel="{cfm}" '
            f'speedFactor="normc(1.0,0.1,0.7,1.3)"{p}/>'
        )

    motor = [
        vtype(t, t.share * group_share[t.group], car_follow_model)
        for t in VEHICLE_TYPES
        if t.group in group_share and t.share * group_share[t.group] > 0
    ]
    bicycle = next(t for t in VEHICLE_TYPES if t.group == "bicycle")
    lines = [
        "<additional>",
        '  <vTypeDistribution id="motor">',
        *("  " + m for m in motor),
        "  </vTypeDistribution>",
        vtype(bicycle, None, "Krauss"),
        f'    <vType id="{PEDESTRIAN.id}" vClass="pedestrian" length="{PEDESTRIAN.length}" '
        f'width="{PEDESTRIAN.width}" maxSpeed="{PEDESTRIAN.max_speed}" '
        'speedFactor="normc(1.0,0.15,0.6,1.4)"/>',
        vtype(PARKED, None, "Krauss"),
        "</additional>",
    ]
    path.write_text("\n".join(lines) + "\n")


# Measured trip time over the estimate below, per network kind (grids: long fringe-to-fringe
# trips through many lights; random networks and spiders fill their bounding box less).
TRIP_TIME_FACTOR: dict[str, float] = {"grid": 1.5, "random": 0.9, "spider": 0.85}


def insertion_period(
    netmap: NetMap,
    target: float,
    mean_speed: float,
    kind: str = "",
    boundary: tuple[float, float, float, float] | None = None,
) -> float:
    """Seconds between insertions so that about ``target`` trips run at once (Little's law).

    Trip length ~0.5 (width + height) of the network's bounding box (m; ``boundary`` instead
    where given: the region the trips keep to), travelled at ~45 % of the mean speed limit
    ``mean_speed`` (m/s; junctions, lights and queues), times the measured
    :data:`TRIP_TIME_FACTOR` of the network ``kind``.
    """
    x0, y0, x1, y1 = boundary or netmap.boundary
    trip_m = 0.5 * ((x1 - x0) + (y1 - y0))
    trip_s = trip_m / max(0.45 * mean_speed, 1.0) * TRIP_TIME_FACTOR.get(kind, 1.0)
    return float(np.clip(trip_s / max(target, 1e-3), 0.05, 60.0))


def _periods(period: float) -> list[str]:
    """randomTrips ``--period`` values for 4 equal intervals: 2.5x the rate in the first."""
    return [f"{period / 2.5:.4f}"] + [f"{period:.4f}"] * 3


def write_region_weights(
    netmap: NetMap, region: tuple[float, float, float, float], vclass: str, prefix: Path
) -> bool:
    """randomTrips weight files (``prefix.src.xml``, ``prefix.dst.xml``) that let trips start
    and end only on the edges admitting ``vclass`` whose middle lies in ``region`` (xmin, ymin,
    xmax, ymax m), weighted by length. Returns False (and writes nothing) where there is none."""
    x0, y0, x1, y1 = region
    rows = [
        f'    <edge id="{e.id}" value="{e.length:.2f}"/>'
        for e in netmap.edges.values()
        if vclass in e.allows and x0 <= e.midpoint[0] <= x1 and y0 <= e.midpoint[1] <= y1
    ]
    if not rows:
        return False
    body = '<edgedata>\n  <interval id="region" begin="0" end="1e9">\n'
    body += "\n".join(rows) + "\n  </interval>\n</edgedata>\n"
    for suffix in (".src.xml", ".dst.xml"):
        Path(f"{prefix}{suffix}").write_text(body)
    return True


def make_trips(
    net_path: Path,
    netmap: NetMap,
    workdir: Path,
    seed: int,
    end_s: float,
    mix: TrafficMix,
    car_follow_model: str,
    pedestrians: bool,
    kind: str = "",
    region: tuple[float, float, float, float] | None = None,
) -> tuple[Path, list[Path]]:
    """Write vTypes and trips for ``[0, end_s]`` s; returns (vtype file, route/trip files).

    Three seeded ``randomTrips.py`` runs in parallel: motor vehicles (``type="motor"``),
    bicycles and, if ``pedestrians``, walking persons (at most 400 m walks). ``kind`` is the
    network kind (for :func:`insertion_period`). ``region`` (xmin, ymin, xmax, ymax m; None:
    the whole network) keeps every trip's start and end inside that box
    (:func:`write_region_weights`) and sizes the insertion rates for it.
    """
    workdir = Path(workdir)
    vtypes = workdir / "vtypes.add.xml"
    write_vtypes(vtypes, mix, car_follow_model)
    speeds = [
        ln.speed_limit
        for ln in netmap.lanes
        if ln.speed_limit and ln.lane_type == "vehicle" and not ln.id.startswith(":")
    ]
    mean_speed = float(np.mean(speeds)) if speeds else 13.9
    base: list[str | Path] = [
        python(),
        tool("randomTrips.py"),
        "--net-file",
        net_path,
        "--additional-files",
        vtypes,
        "--begin",
        "0",
        "--end",
        f"{end_s:.1f}",
        "--validate",
        "--remove-loops",
    ]
    jobs: list[tuple[str, list[str | Path], Path]] = []
    n_motor = mix.vehicles * (1.0 - mix.bicycle)
    motor = workdir / "motor.trips.xml"
    jobs.append(
        (
            "randomTrips (vehicles)",
            [
                *base,
                "--output-trip-file",
                motor,
                "--seed",
                str(seed),
                "--prefix",
                "v",
                "--edge-permission",
                "passenger",
                "--fringe-factor",
                "5",
                "--min-distance",
                "150",
                "--trip-attributes",
                'type="motor" departLane="best" departSpeed="max"',
                "--period",
                *_periods(insertion_period(netmap, n_motor, mean_speed, kind, region)),
            ],
            motor,
        )
    )
    n_bike = mix.vehicles * mix.bicycle
    if n_bike > 0:
        bikes = workdir / "bicycle.trips.xml"
        jobs.append(
            (
                "randomTrips (bicycles)",
                [
                    *base,
                    "--output-trip-file",
                    bikes,
                    "--seed",
                    str(seed + 7919),
                    "--prefix",
                    "b",
                    "--edge-permission",
                    "bicycle",
                    "--min-distance",
                    "100",
                    "--max-distance",
                    "1200",
                    "--trip-attributes",
                    'type="bicycle" departLane="best" departSpeed="max"',
                    "--period",
                    *_periods(insertion_period(netmap, n_bike, 5.0 / 0.45 * 0.8, kind, region)),
                ],
                bikes,
            )
        )
    if pedestrians and mix.pedestrians > 0:
        peds = workdir / "pedestrian.trips.xml"
        # walks are long compared with the run: peds accumulate, so spread them over its length
        ped_period = min(end_s, 300.0) / (1.5 * mix.pedestrians)
        jobs.append(
            (
                "randomTrips (pedestrians)",
                [
                    *base,
                    "--output-trip-file",
                    peds,
                    "--seed",
                    str(seed + 104729),
                    "--prefix",
                    "p",
                    "--pedestrians",
                    "--min-distance",
                    "60",
                    "--max-distance",
                    "400",
                    "--trip-attributes",
                    f'type="{PEDESTRIAN.id}"',
                    "--period",
                    f"{ped_period:.4f}",
                ],
                peds,
            )
        )
    if region is not None:  # trips keep to the region: weights per class replace the defaults
        classes = {"motor.": "passenger", "bicycle.": "bicycle", "pedestrian.": "pedestrian"}
        kept = []
        for what, args, out in jobs:
            vclass = next(c for name, c in classes.items() if out.name.startswith(name))
            prefix = out.with_name(out.name.split(".")[0] + ".weights")
            if write_region_weights(netmap, region, vclass, prefix):
                kept.append((what, [*args, "--weights-prefix", prefix], out))
        jobs = kept
    # each run needs its own duarouter output (the default routes.rou.xml would be shared)
    procs = [
        (
            what,
            start([*args, "--route-file", out.with_suffix("").with_suffix(".rou.xml")], workdir),
            out,
        )
        for what, args, out in jobs
    ]
    for what, proc, _ in procs:
        wait(proc, what)
    return vtypes, [out for _, _, out in procs]


def choose_parking(
    netmap: NetMap, count: int, rng: np.random.Generator, min_length: float = 50.0
) -> list[tuple[str, int, float]]:
    """Up to ``count`` parked cars: (edge id, lane index, front position m along the lane).

    Lanes from :attr:`NetMap.parking_lanes` at least ``min_length`` m long, one per edge,
    drawn without replacement weighted by length, placed at 35-65 % of the lane.
    """
    cand = [p for p in netmap.parking_lanes if p[3] >= min_length]
    if not cand or count <= 0:
        return []
    lengths = np.array([p[3] for p in cand])
    order = rng.choice(len(cand), size=len(cand), replace=False, p=lengths / lengths.sum())
    out: list[tuple[str, int, float]] = []
    used: set[str] = set()
    for i in order:
        _, edge, index, length = cand[int(i)]
        if edge in used:
            continue
        used.add(edge)
        out.append((edge, index, float(np.round(rng.uniform(0.35, 0.65) * length, 2))))
        if len(out) == count:
            break
    return out
