"""Randomised SUMO road networks: grid, spider and random layouts, seeded end to end.

The pipeline of :func:`make_network` (all files under ``workdir``):

1. ``netgenerate`` (grid / spider / random, ``--seed``) writes the plain node and edge files.
2. The plain files are edited with a seeded numpy generator: every two-way road (an edge and its
   reverse) gets a lane count in ``[min_lanes, max_lanes]`` and a speed limit from
   ``speed_limits`` (more lanes, faster road; the priority follows the speed); node positions may
   be jittered; node types are dropped (netconvert recomputes them, so no ``unregulated``
   junction survives and dead ends become ``dead_end``).
3. Traffic lights are *set*, never guessed: a junction is eligible when it has at least
   ``3`` incoming edges from at least ``3`` distinct neighbouring junctions (so a dead end,
   a bend or a two-edge join never gets one); ``tls_fraction`` of the eligible ones get a light
   (``--tls.set``), half of those with a half-cycle offset so that lights are not in lockstep.
4. ``netconvert`` builds the ``.net.xml`` (sidewalks, crossings and bike lanes guessed when
   enabled, turnarounds only at dead ends).
5. :func:`check_network` re-reads the result with ``sumolib`` and raises
   :class:`NetworkError` if any light sits on a junction with fewer than 3 incoming edges or
   fewer than 3 neighbours (a dead end included).

Coordinates are SUMO's network frame: metres, x east, y north, normalised so that the network's
bounding box starts near (0, 0).
"""

from __future__ import annotations

import xml.etree.ElementTree as ET
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from riskmap.sim._tools import SimError, binary, run

KINDS: tuple[str, ...] = ("grid", "spider", "random")
SPEED_LIMITS: tuple[float, ...] = (8.33, 11.11, 13.89, 16.67)  # m/s: 30, 40, 50, 60 km/h
MIN_TLS_INCOMING = 3


class NetworkError(SimError):
    """A generated network breaks an invariant (e.g. a traffic light at a dead end)."""


@dataclass(frozen=True)
class NetworkConfig:
    """How one network is generated; :meth:`sample` draws a varied one from a seed.

    Lengths are metres, speeds m/s, times seconds.

    Attributes:
        kind: ``"grid"``, ``"spider"`` or ``"random"``.
        grid_x, grid_y, block_m, attach_m: grid junction counts, block length, and the length of
            the dead-end stubs attached at the border (0: none).
        arms, circles, ring_m: spider arms, rings and ring spacing (the centre is omitted from 5
            arms on, where netgenerate would make an unregulated many-arm junction).
        iterations, min_edge_m, max_edge_m, random_grid: netgenerate ``--rand`` parameters;
            ``random_grid`` places the nodes on a regular grid of spacing ``min_edge_m``.
        jitter_m: uniform jitter added to every node position (irregular blocks), 0 for none.
        min_lanes, max_lanes: lane count per direction of each road, drawn uniformly (1..3).
        speed_limits: the speed limits roads draw from (sorted ascending; more lanes, faster).
        sidewalks, crossings, bike_lanes: guess sidewalks (needed for pedestrians), crossings at
            junctions (with sidewalks; without crossings, walking areas still join the
            sidewalks) and bike lanes.
        tls_fraction: fraction of the eligible junctions that get a traffic light (>= 1 if any).
        tls_cycle_s: cycle time of the static programs netconvert builds.
        junction_radius_m: default turning radius at junctions.
    """

    kind: str = "grid"
    grid_x: int = 4
    grid_y: int = 3
    block_m: float = 150.0
    attach_m: float = 80.0
    arms: int = 5
    circles: int = 3
    ring_m: float = 100.0
    iterations: int = 40
    min_edge_m: float = 90.0
    max_edge_m: float = 180.0
    random_grid: bool = False
    jitter_m: float = 0.0
    min_lanes: int = 1
    max_lanes: int = 2
    speed_limits: tuple[float, ...] = SPEED_LIMITS
    sidewalks: bool = True
    crossings: bool = True
    bike_lanes: bool = False
    tls_fraction: float = 1.0
    tls_cycle_s: int = 90
    junction_radius_m: float = 5.0

    def __post_init__(self) -> None:
        if self.kind not in KINDS:
            raise ValueError(f"kind must be one of {KINDS}, got {self.kind!r}")
        if not 1 <= self.min_lanes <= self.max_lanes <= 3:
            raise ValueError(
                f"need 1 <= min_lanes <= max_lanes <= 3, got {self.min_lanes}, {self.max_lanes}"
            )
        if not self.speed_limits or not all(0.0 < v < 40.0 for v in self.speed_limits):
            raise ValueError(f"speed_limits must be m/s in (0, 40), got {self.speed_limits}")
        if not 0.0 <= self.tls_fraction <= 1.0:
            raise ValueError(f"tls_fraction must be in [0, 1], got {self.tls_fraction}")

    @classmethod
    def sample(cls, seed: int) -> NetworkConfig:
        """A varied configuration drawn from ``seed`` (same seed, same configuration).

        Sizes are chosen so that ~40-80 vehicles fill the network: grids of 3-5 x 3-4 blocks of
        110-190 m, spiders of 4-6 arms x 2-3 rings of 80-130 m, random networks of 25-45
        iterations with 90-180 m edges.
        """
        rng = np.random.default_rng([int(seed), 0x6E6574])  # "net"
        kind = KINDS[int(rng.choice(3, p=[0.45, 0.25, 0.30]))]
        max_lanes = int(rng.choice([1, 2, 3], p=[0.3, 0.5, 0.2]))
        min_lanes = int(rng.integers(1, max_lanes + 1))
        sidewalks = bool(rng.random() < 0.75)
        return cls(
            kind=kind,
            grid_x=int(rng.integers(3, 6)),
            grid_y=int(rng.integers(3, 5)),
            block_m=float(np.round(rng.uniform(110.0, 190.0), 1)),
            attach_m=float(rng.choice([0.0, 60.0, 90.0])),
            arms=int(rng.integers(4, 7)),
            circles=int(rng.integers(2, 4)),
            ring_m=float(np.round(rng.uniform(80.0, 130.0), 1)),
            iterations=int(rng.integers(25, 46)),
            min_edge_m=float(np.round(rng.uniform(90.0, 120.0), 1)),
            max_edge_m=float(np.round(rng.uniform(140.0, 180.0), 1)),
            random_grid=bool(rng.random() < 0.4),
            jitter_m=float(rng.choice([0.0, 0.0, 6.0, 12.0])),
            min_lanes=min_lanes,
            max_lanes=max_lanes,
            sidewalks=sidewalks,
            crossings=sidewalks,
            bike_lanes=bool(rng.random() < 0.15),
            tls_fraction=float(rng.choice([0.6, 0.8, 1.0])),
            tls_cycle_s=int(rng.choice([60, 75, 90])),
            junction_radius_m=float(rng.choice([4.0, 6.0, 8.0])),
        )


# ---------------------------------------------------------------------------------------------
# netgenerate
# ---------------------------------------------------------------------------------------------
def _netgenerate_args(config: NetworkConfig, seed: int) -> list[str]:
    c = config
    common = [
        f"--seed={seed}",
        f"--default.lanenumber={c.max_lanes}",
        f"--default.speed={max(c.speed_limits)}",
        "--no-turnarounds",
    ]
    if c.kind == "grid":
        return [
            "--grid",
            f"--grid.x-number={c.grid_x}",
            f"--grid.y-number={c.grid_y}",
            f"--grid.length={c.block_m}",
            f"--grid.attach-length={c.attach_m}",
            *common,
        ]
    if c.kind == "spider":
        omit = ["--spider.omit-center"] if c.arms >= 5 else []
        return [
            "--spider",
            f"--spider.arm-number={c.arms}",
            f"--spider.circle-number={c.circles}",
            f"--spider.space-radius={c.ring_m}",
            *omit,
            *common,
        ]
    grid = ["--rand.grid"] if c.random_grid else []
    return [
        "--rand",
        f"--rand.iterations={c.iterations}",
        f"--rand.min-distance={c.min_edge_m}",
        f"--rand.max-distance={c.max_edge_m}",
        *grid,
        *common,
    ]


def _tree(path: Path) -> ET.ElementTree[ET.Element]:
    try:
        return ET.parse(path)
    except (OSError, ET.ParseError) as exc:
        raise NetworkError(f"cannot read {path}: {exc}") from None


# ---------------------------------------------------------------------------------------------
# Editing the plain files
# ---------------------------------------------------------------------------------------------
def _edit_plain(
    config: NetworkConfig,
    rng: np.random.Generator,
    nodes_in: Path,
    edges_in: Path,
    nodes_out: Path,
    edges_out: Path,
) -> list[str]:
    """Randomise lanes/speeds per road, jitter nodes, drop node types; return the TLS node ids."""
    nodes = _tree(nodes_in)
    node_els = nodes.getroot().findall("node")
    jitter = rng.uniform(-1.0, 1.0, size=(len(node_els), 2)) * config.jitter_m
    for el, (dx, dy) in zip(node_els, jitter, strict=True):
        el.attrib.pop("type", None)
        if config.jitter_m > 0 and el.get("fringe") is None:
            el.set("x", f"{float(el.get('x', 0.0)) + dx:.2f}")
            el.set("y", f"{float(el.get('y', 0.0)) + dy:.2f}")
    nodes.write(nodes_out, encoding="UTF-8", xml_declaration=True)

    edges = _tree(edges_in)
    edge_els = edges.getroot().findall("edge")
    limits = sorted(config.speed_limits)
    road: dict[tuple[str, str], tuple[int, float, int]] = {}
    incoming: dict[str, int] = {}
    neighbours: dict[str, set[str]] = {}
    for el in edge_els:
        a, b = el.get("from", ""), el.get("to", "")
        key = (a, b) if a <= b else (b, a)
        if key not in road:
            lanes = int(rng.integers(config.min_lanes, config.max_lanes + 1))
            rank = min(lanes - 1 + int(rng.integers(0, 2)), len(limits) - 1)
            road[key] = (lanes, limits[rank], rank + 1)
        lanes, speed, priority = road[key]
        el.set("numLanes", str(lanes))
        el.set("speed", f"{speed:.2f}")
        el.set("priority", str(priority))
        incoming[b] = incoming.get(b, 0) + 1
        neighbours.setdefault(a, set()).add(b)
        neighbours.setdefault(b, set()).add(a)
    edges.write(edges_out, encoding="UTF-8", xml_declaration=True)

    eligible = sorted(
        n
        for n, count in incoming.items()
        if count >= MIN_TLS_INCOMING and len(neighbours.get(n, ())) >= MIN_TLS_INCOMING
    )
    if not eligible or config.tls_fraction <= 0.0:
        return []
    pick = rng.random(len(eligible)) < config.tls_fraction
    if not pick.any():
        pick[int(rng.integers(len(eligible)))] = True
    return [n for n, p in zip(eligible, pick, strict=True) if p]


# ---------------------------------------------------------------------------------------------
# Check
# ---------------------------------------------------------------------------------------------
def check_network(net_path: Path) -> dict[str, int]:
    """Re-read a ``.net.xml`` with sumolib and check the traffic-light invariant.

    Returns counts ``{"junctions", "traffic_lights", "dead_ends", "edges", "lanes"}`` (normal
    edges/lanes only). Raises NetworkError if a traffic light sits on a junction with fewer than
    3 incoming edges or fewer than 3 distinct neighbouring junctions (a dead end included).
    """
    import sumolib

    net = sumolib.net.readNet(str(net_path))
    lights = dead_ends = 0
    for node in net.getNodes():
        neigh = {e.getFromNode().getID() for e in node.getIncoming()} | {
            e.getToNode().getID() for e in node.getOutgoing()
        }
        neigh.discard(node.getID())
        if len(neigh) <= 1:
            dead_ends += 1
        if node.getType().startswith("traffic_light"):
            lights += 1
            if len(node.getIncoming()) < MIN_TLS_INCOMING or len(neigh) < MIN_TLS_INCOMING:
                raise NetworkError(
                    f"{net_path}: traffic light at junction {node.getID()!r} with "
                    f"{len(node.getIncoming())} incoming edge(s), {len(neigh)} neighbour(s)"
                )
    edges = net.getEdges()
    return {
        "junctions": len(net.getNodes()),
        "traffic_lights": lights,
        "dead_ends": dead_ends,
        "edges": len(edges),
        "lanes": sum(e.getLaneNumber() for e in edges),
    }


# ---------------------------------------------------------------------------------------------
# Entry point
# ---------------------------------------------------------------------------------------------
def make_network(seed: int, workdir: Path, config: NetworkConfig | None = None) -> Path:
    """Generate and check one network; returns the path of ``workdir/net.net.xml``.

    Args:
        seed: seeds netgenerate, the plain-file edits and netconvert (same seed and config,
            same network).
        workdir: folder for the plain and net files (created if missing).
        config: what to generate; None draws :meth:`NetworkConfig.sample` (seed).

    Raises:
        SimError: a SUMO tool failed; NetworkError: the result breaks the TLS invariant.
    """
    config = config or NetworkConfig.sample(seed)
    workdir = Path(workdir)
    workdir.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng([int(seed), 0x706C61])  # "pla"
    run(
        [
            binary("netgenerate"),
            *_netgenerate_args(config, seed),
            "--plain-output-prefix=gen",
            "--output-file=gen.net.xml",
            "--no-warnings",
        ],
        "netgenerate",
        workdir,
    )
    lights = _edit_plain(
        config,
        rng,
        workdir / "gen.nod.xml",
        workdir / "gen.edg.xml",
        workdir / "net.nod.xml",
        workdir / "net.edg.xml",
    )
    args: list[str | Path] = [
        binary("netconvert"),
        "--node-files=net.nod.xml",
        "--edge-files=net.edg.xml",
        "--output-file=net.net.xml",
        f"--seed={seed}",
        "--no-turnarounds",
        "--junctions.corner-detail=5",
        f"--default.junctions.radius={config.junction_radius_m}",
        "--tls.default-type=static",
        f"--tls.cycle.time={config.tls_cycle_s}",
        "--output.street-names=false",
        "--no-warnings",
    ]
    if lights:
        args.append("--tls.set=" + ",".join(lights))
        half = lights[1::2]
        if half:
            args.append("--tls.half-offset=" + ",".join(half))
    if config.sidewalks:
        args += ["--sidewalks.guess", f"--sidewalks.guess.max-speed={max(config.speed_limits)}"]
        # walking areas join the sidewalks at junctions (without them pedestrians jump ~20 m
        # across each junction); crossings add them, otherwise ask for them explicitly
        args.append("--crossings.guess" if config.crossings else "--walkingareas")
    if config.bike_lanes:
        args += ["--bikelanes.guess", f"--bikelanes.guess.max-speed={max(config.speed_limits)}"]
    run(args, "netconvert", workdir)
    net_path = workdir / "net.net.xml"
    stats = check_network(net_path)
    if stats["traffic_lights"] != len(lights):
        raise NetworkError(
            f"{net_path}: asked for {len(lights)} traffic lights, netconvert built "
            f"{stats['traffic_lights']}"
        )
    return net_path
