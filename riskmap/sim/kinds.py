"""Scenario kinds for closed-loop episodes: the network, how much traffic, and where.

:func:`build_world` ``(kind, seed, workdir)`` builds (or finds) the network of one episode and
says how to fill it (:class:`World`). The kinds (:data:`KINDS`):

* ``generated``: the training data's own generator, :meth:`NetworkConfig.sample` of the seed
  (grid, spider or random; 1-3 lanes; lights at 60-100 % of the eligible junctions), with its
  traffic (:class:`~riskmap.sim.traffic.TrafficMix` defaults, ~60 vehicles).
* ``random``: ``netgenerate --rand`` (irregular nodes, 25-45 iterations, edges of 110-250 m),
  every road three lanes per direction, a light at every junction with 3+ arms
  (``tls_fraction`` 1), sidewalks and crossings.
* ``grid``: ``netgenerate --grid`` (3-5 x 3-4 blocks of 150-230 m, with or without dead-end
  stubs at the border), three lanes per direction, a light at every junction with 3+ arms.
* ``turns``: signalised 4-arm junctions with dedicated left- and right-turn lanes
  (:mod:`riskmap.sim.turnlanes`).
* ``city``: real networks derived from OpenStreetMap that ship in the ``eclipse-sumo`` wheel
  (:data:`CITY_NETWORKS`, read from ``sumo.SUMO_HOME`` at run time, never copied into the
  project): irregular junctions, short internal lanes, signal programs nobody tuned for this
  planner. Traffic keeps to a ``CITY_REGION_M`` box around a signalised junction drawn by the
  seed (the whole network where it is smaller).

Traffic of the new kinds is sized by the network: ``VEHICLES_PER_LANE_KM`` vehicles per km of
vehicle lane inside the region (the generated networks of the training data hold 3-12, median
~5), clipped to ``VEHICLE_RANGE``; parked cars one per ``PARKING_EDGES_PER_CAR`` edges that can
take one (clipped to ``PARKED_RANGE``).
"""

from __future__ import annotations

import gzip
import shutil
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from riskmap.sim._tools import SimError, sumo_home
from riskmap.sim.netmap import NetMap, read_net_map
from riskmap.sim.network import NetworkConfig, make_network
from riskmap.sim.traffic import TrafficMix
from riskmap.sim.turnlanes import make_turn_lane_network

KINDS: tuple[str, ...] = ("generated", "random", "grid", "turns", "city")
CITY_NETWORKS: tuple[tuple[str, str], ...] = (
    ("berlin-drt", "tools/game/DRT/osm.net.xml"),
    ("ingolstadt", "tools/game/fkk_in/ingolstadt.net.xml.gz"),
    ("berlin-drt", "tools/game/DRT/osm.net.xml"),
    ("braunschweig-fokr", "tools/game/fokr_bs_demo/fokr_bs.net.xml.gz"),
    ("berlin-drt", "tools/game/DRT/osm.net.xml"),
    ("braunschweig-bs3d", "tools/game/bs3d/bs.net.xml"),
)
"""(name, path under ``sumo.SUMO_HOME``) by ``seed % 6``: half the city episodes on the
largest network (2.6 x 3.3 km of Berlin's south-east with 20 signalised junctions, the region
drawn anew each time), the rest on three smaller ones with one or two signalised junctions."""
CITY_REGION_M = 900.0  # m, the side of the box that a city episode's traffic keeps to
VEHICLES_PER_LANE_KM = 5.0
VEHICLE_RANGE = (20, 120)
PARKING_EDGES_PER_CAR = 6
PARKED_RANGE = (3, 12)
SEED_TAG = 0x6B696E64  # "kind"


@dataclass(frozen=True)
class World:
    """The network of one episode and how to fill it.

    Attributes:
        kind: one of :data:`KINDS`; ``name`` says more (``generated/grid``, ``city/ingolstadt``).
        net: the ``.net.xml`` SUMO loads; ``netmap`` its map (:func:`read_net_map`).
        region: (xmin, ymin, xmax, ymax) m that trips and parked cars keep to (None: anywhere).
        traffic: the vehicle and pedestrian targets and the class mix.
        parked: parked cars to place (on edges with >= 2 vehicle lanes of at least
            ``parking_min_m``).
        pedestrians: whether walking persons are generated (the network has sidewalks).
        trip_kind: the network kind for :func:`riskmap.sim.traffic.insertion_period`.
    """

    kind: str
    name: str
    net: Path
    netmap: NetMap
    region: tuple[float, float, float, float] | None
    traffic: TrafficMix
    parked: int
    parking_min_m: float
    pedestrians: bool
    trip_kind: str


def _in_region(xy: np.ndarray, region: tuple[float, float, float, float] | None) -> np.ndarray:
    if region is None:
        return np.ones(xy.shape[:-1], dtype=bool)
    x0, y0, x1, y1 = region
    return (xy[..., 0] >= x0) & (xy[..., 0] <= x1) & (xy[..., 1] >= y0) & (xy[..., 1] <= y1)


def lane_km(netmap: NetMap, region: tuple[float, float, float, float] | None = None) -> float:
    """km of normal vehicle lane whose edge's middle lies in ``region`` (None: all)."""
    lanes = {ln.id: ln for ln in netmap.lanes}
    total = 0.0
    for e in netmap.edges.values():
        if not _in_region(e.midpoint, region):
            continue
        for lid in e.lanes:
            if lanes[lid].lane_type == "vehicle":
                line = lanes[lid].centerline
                total += float(np.linalg.norm(np.diff(line, axis=0), axis=1).sum())
    return total / 1000.0


def sized_traffic(
    netmap: NetMap, region: tuple[float, float, float, float] | None, pedestrians: int = 20
) -> TrafficMix:
    """:class:`TrafficMix` with ``VEHICLES_PER_LANE_KM`` vehicles per lane-km of ``region``."""
    n = VEHICLES_PER_LANE_KM * lane_km(netmap, region)
    return TrafficMix(vehicles=int(np.clip(round(n), *VEHICLE_RANGE)), pedestrians=pedestrians)


def parked_count(
    netmap: NetMap, region: tuple[float, float, float, float] | None, min_m: float
) -> int:
    """Parked cars for the edges that can take one in ``region``."""
    edges = {
        eid
        for _, eid, _, length in netmap.parking_lanes
        if length >= min_m and _in_region(netmap.edges[eid].midpoint, region)
    }
    return int(np.clip(len(edges) // PARKING_EDGES_PER_CAR, *PARKED_RANGE))


def _three_lane(config: NetworkConfig) -> NetworkConfig:
    return replace(
        config, min_lanes=3, max_lanes=3, tls_fraction=1.0, sidewalks=True, crossings=True
    )


def city_region(
    netmap: NetMap, rng: np.random.Generator, side: float = CITY_REGION_M
) -> tuple[float, float, float, float] | None:
    """A ``side`` m box around a signalised junction drawn by ``rng`` (None: the network is
    smaller than that box, the whole of it is used)."""
    x0, y0, x1, y1 = netmap.boundary
    if x1 - x0 <= side and y1 - y0 <= side:
        return None
    centres: dict[str, list[np.ndarray]] = {}
    for g in netmap.signals:
        centres.setdefault(g.tls_id, []).append(g.stop_line.mean(axis=0))
    if not centres:
        raise SimError("a city network without traffic lights")
    tls = sorted(centres)[int(rng.integers(len(centres)))]
    cx, cy = np.mean(centres[tls], axis=0)
    # keep the box inside the network where it fits
    cx = float(np.clip(cx, x0 + side / 2, max(x1 - side / 2, x0 + side / 2)))
    cy = float(np.clip(cy, y0 + side / 2, max(y1 - side / 2, y0 + side / 2)))
    return (cx - side / 2, cy - side / 2, cx + side / 2, cy + side / 2)


def city_network(seed: int, workdir: Path) -> tuple[str, Path]:
    """(name, path) of the city network of ``seed`` (:data:`CITY_NETWORKS`); a gzipped one is
    unpacked into ``workdir`` (the installed file is read, never changed)."""
    name, rel = CITY_NETWORKS[int(seed) % len(CITY_NETWORKS)]
    src = sumo_home() / rel
    if not src.exists():
        raise SimError(f"the city network {name!r} is not in this SUMO installation: {src}")
    if src.suffix != ".gz":
        return name, src
    out = Path(workdir) / src.name.removesuffix(".gz")
    if not out.exists():
        with gzip.open(src, "rb") as fh, out.open("wb") as dst:
            shutil.copyfileobj(fh, dst)
    return name, out


def build_world(kind: str, seed: int, workdir: Path) -> World:
    """Build the network of episode ``seed`` of ``kind`` under ``workdir``; see the module
    docstring. Same kind and seed, same world. Raises ValueError for an unknown kind, SimError
    when a SUMO tool fails."""
    if kind not in KINDS:
        raise ValueError(f"kind must be one of {KINDS}, got {kind!r}")
    workdir = Path(workdir)
    workdir.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng([int(seed), SEED_TAG])
    if kind == "generated":
        cfg = NetworkConfig.sample(seed)
        netmap = read_net_map(make_network(seed, workdir, cfg))
        return World(
            kind, f"generated/{cfg.kind}", workdir / "net.net.xml", netmap, None, TrafficMix(),
            3, 50.0, cfg.sidewalks, cfg.kind,
        )  # fmt: skip
    if kind in ("random", "grid"):
        base = NetworkConfig.sample(seed)
        cfg = _three_lane(
            replace(
                base,
                kind=kind,
                random_grid=False,
                jitter_m=0.0,
                block_m=float(np.round(rng.uniform(150.0, 230.0), 1)),
                min_edge_m=float(np.round(rng.uniform(110.0, 140.0), 1)),
                max_edge_m=float(np.round(rng.uniform(190.0, 250.0), 1)),
            )
        )
        netmap = read_net_map(make_network(seed, workdir, cfg))
        return World(
            kind, kind, workdir / "net.net.xml", netmap, None, sized_traffic(netmap, None),
            parked_count(netmap, None, 50.0), 50.0, True, kind,
        )  # fmt: skip
    if kind == "turns":
        net = make_turn_lane_network(seed, workdir)
        netmap = read_net_map(net)
        # pockets (< 100 m) never take a parked car: it would close a turn lane for good
        return World(
            kind, "turns", net, netmap, None, sized_traffic(netmap, None),
            parked_count(netmap, None, 100.0), 100.0, True, "grid",
        )  # fmt: skip
    name, net = city_network(seed, workdir)
    netmap = read_net_map(net)
    region = city_region(netmap, rng)
    return World(
        kind, f"city/{name}", net, netmap, region, sized_traffic(netmap, region),
        parked_count(netmap, region, 50.0), 50.0, True, "random",
    )  # fmt: skip
