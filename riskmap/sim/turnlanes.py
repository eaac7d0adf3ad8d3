"""A grid of signalised 4-arm junctions with dedicated turn lanes (plain files + netconvert).

Every junction of the ``nx`` x ``ny`` grid (2 x 2 by default) has four arms; border junctions get
arms of ``arm_m`` to a dead end, so every junction has four. Each road carries two lanes per
direction (plus a 2 m sidewalk) and widens ``pocket_m`` before each junction into four lanes:

=====  ==========================================
lane   movement at the junction
=====  ==========================================
1      right turn only (a dedicated right-turn lane)
2, 3   straight only
4      left turn only (a dedicated left-turn lane)
=====  ==========================================

(lane 0 is the sidewalk). Each of the two lanes before the widening fans out into two pocket
lanes (1 -> right and straight, 2 -> straight and left), so nothing merges there; a right turn
ends in the rightmost lane of its exit road, a left turn in the leftmost one, straight lanes keep
their side. netconvert guesses the crossings and builds static programs with a protected left
phase for the dedicated left lanes (``--tls.left-green.time``). Coordinates in metres, x east,
y north; the same seed gives the same network.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from riskmap.sim._tools import binary, run

SIDEWALK_M = 2.0  # m, the width of lane 0 of every edge
LANE_M = 3.2  # m, the width of every vehicle lane


@dataclass(frozen=True)
class TurnLaneConfig:
    """Sizes (m), speed (m/s) and signal timing (s) of a turn-lane grid; :meth:`sample` draws one.

    Attributes:
        nx, ny: junctions along x and y.
        block_m: distance between neighbouring junctions.
        arm_m: length of the arms from the border junctions to their dead ends.
        pocket_m: length of the four-lane section before each junction.
        speed: the speed limit of every road.
        cycle_s: cycle time of the static programs; left_green_s: the protected left phase.
    """

    nx: int = 2
    ny: int = 2
    block_m: float = 220.0
    arm_m: float = 260.0
    pocket_m: float = 70.0
    speed: float = 13.89
    cycle_s: int = 90
    left_green_s: int = 8

    def __post_init__(self) -> None:
        if not (1 <= self.nx <= 4 and 1 <= self.ny <= 4):
            raise ValueError(f"nx, ny must be in 1..4, got {self.nx}, {self.ny}")
        if not 30.0 <= self.pocket_m < 0.5 * min(self.block_m, self.arm_m + self.pocket_m):
            raise ValueError(
                f"pocket_m must be >= 30 m and shorter than half a block, got {self.pocket_m}"
            )

    @classmethod
    def sample(cls, seed: int) -> TurnLaneConfig:
        """A 2 x 2 grid (one in four seeds a single junction, one in four 2 x 1) of drawn sizes."""
        rng = np.random.default_rng([int(seed), 0x7475726E])  # "turn"
        nx, ny = [(2, 2), (2, 2), (1, 1), (2, 1)][int(rng.integers(4))]
        return cls(
            nx=nx,
            ny=ny,
            block_m=float(np.round(rng.uniform(190.0, 260.0), 1)),
            arm_m=float(np.round(rng.uniform(240.0, 320.0), 1)),
            pocket_m=float(np.round(rng.uniform(50.0, 85.0), 1)),
            speed=float(rng.choice([11.11, 13.89])),
            cycle_s=int(rng.choice([75, 90])),
            left_green_s=int(rng.choice([6, 8, 10])),
        )


def _edge(eid: str, a: str, b: str, lanes: int, speed: float) -> str:
    """An edge with ``lanes`` vehicle lanes and a sidewalk (``sidewalkWidth``: netconvert adds it
    as lane 0, and lane indices of the connection file count it)."""
    return (
        f'  <edge id="{eid}" from="{a}" to="{b}" numLanes="{lanes}" speed="{speed:.2f}" '
        f'priority="2" width="{LANE_M}" sidewalkWidth="{SIDEWALK_M}"/>'
    )


def write_plain(config: TurnLaneConfig, workdir: Path) -> tuple[Path, Path, Path]:
    """Write the node, edge and connection files; returns their paths."""
    c = config
    nodes: dict[str, tuple[float, float]] = {}
    junctions = [(i, j) for i in range(c.nx) for j in range(c.ny)]
    for i, j in junctions:
        nodes[f"J{i}{j}"] = (i * c.block_m, j * c.block_m)
    # roads: (node a, node b) between neighbouring junctions, and arms to dead ends
    roads: list[tuple[str, str]] = []
    for i, j in junctions:
        if i + 1 < c.nx:
            roads.append((f"J{i}{j}", f"J{i + 1}{j}"))
        if j + 1 < c.ny:
            roads.append((f"J{i}{j}", f"J{i}{j + 1}"))
        for name, di, dj, border in (
            ("W", -1, 0, i == 0),
            ("E", 1, 0, i == c.nx - 1),
            ("S", 0, -1, j == 0),
            ("N", 0, 1, j == c.ny - 1),
        ):
            if border:
                end = f"{name}{i}{j}"
                x, y = nodes[f"J{i}{j}"]
                nodes[end] = (x + di * (c.arm_m + c.pocket_m), y + dj * (c.arm_m + c.pocket_m))
                roads.append((f"J{i}{j}", end))
    edges: list[str] = []
    approaches: dict[str, list[tuple[str, str]]] = {}  # junction -> (pocket edge, from node)
    exits: dict[str, list[tuple[str, str]]] = {}  # junction -> (exit edge, to node)
    pocket_cons: list[str] = []
    for a, b in roads:
        for u, v in ((a, b), (b, a)):
            if not v.startswith("J"):  # towards a dead end: one two-lane edge
                edges.append(_edge(f"{u}_{v}", u, v, 2, c.speed))
                exits.setdefault(u, []).append((f"{u}_{v}", v))
                continue
            (x0, y0), (x1, y1) = nodes[u], nodes[v]
            d = np.hypot(x1 - x0, y1 - y0)
            p = f"P_{u}_{v}"
            nodes[p] = (x1 - (x1 - x0) * c.pocket_m / d, y1 - (y1 - y0) * c.pocket_m / d)
            edges.append(_edge(f"{u}_{v}", u, p, 2, c.speed))
            edges.append(_edge(f"{u}_{v}_pocket", p, v, 4, c.speed))
            if u.startswith("J"):
                exits.setdefault(u, []).append((f"{u}_{v}", v))
            approaches.setdefault(v, []).append((f"{u}_{v}_pocket", u))
            for src, dsts in ((1, (1, 2)), (2, (3, 4))):
                for dst in dsts:
                    pocket_cons.append(
                        f'  <connection from="{u}_{v}" to="{u}_{v}_pocket" fromLane="{src}" '
                        f'toLane="{dst}"/>'
                    )
    cons = list(pocket_cons)
    for jn, apps in approaches.items():
        jx, jy = nodes[jn]
        for pocket, frm in apps:
            fx, fy = nodes[frm]
            heading = np.arctan2(jy - fy, jx - fx)
            for out, to in exits.get(jn, []):
                if to == frm:
                    continue  # no U-turns
                tx, ty = nodes[to]
                turn = np.remainder(np.arctan2(ty - jy, tx - jx) - heading + np.pi, 2 * np.pi)
                turn -= np.pi  # (-pi, pi]: > 0 left
                if abs(turn) < np.pi / 4:  # straight: lanes 2 and 3 keep their side
                    pairs = [(2, 1), (3, 2)]
                elif turn > 0:  # left
                    pairs = [(4, 2)]
                else:  # right
                    pairs = [(1, 1)]
                for fl, tl in pairs:
                    cons.append(
                        f'  <connection from="{pocket}" to="{out}" fromLane="{fl}" toLane="{tl}"/>'
                    )
    nod = workdir / "net.nod.xml"
    edg = workdir / "net.edg.xml"
    con = workdir / "net.con.xml"
    tls = {f"J{i}{j}" for i, j in junctions}
    nod.write_text(
        "<nodes>\n"
        + "\n".join(
            f'  <node id="{n}" x="{x:.2f}" y="{y:.2f}"'
            + (' type="traffic_light"' if n in tls else "")
            + "/>"
            for n, (x, y) in nodes.items()
        )
        + "\n</nodes>\n"
    )
    edg.write_text("<edges>\n" + "\n".join(edges) + "\n</edges>\n")
    con.write_text("<connections>\n" + "\n".join(cons) + "\n</connections>\n")
    return nod, edg, con


def make_turn_lane_network(seed: int, workdir: Path, config: TurnLaneConfig | None = None) -> Path:
    """Build the network of ``config`` (:meth:`TurnLaneConfig.sample` of ``seed`` if None) into
    ``workdir/net.net.xml`` and return its path (raises SimError if netconvert fails)."""
    config = config or TurnLaneConfig.sample(seed)
    workdir = Path(workdir)
    workdir.mkdir(parents=True, exist_ok=True)
    nod, edg, con = write_plain(config, workdir)
    half = [f"J{i}{j}" for i in range(config.nx) for j in range(config.ny) if (i + j) % 2]
    args: list[str | Path] = [
        binary("netconvert"),
        f"--node-files={nod.name}",
        f"--edge-files={edg.name}",
        f"--connection-files={con.name}",
        "--output-file=net.net.xml",
        f"--seed={seed}",
        "--no-turnarounds",
        "--junctions.corner-detail=5",
        "--default.junctions.radius=8",
        "--tls.default-type=static",
        f"--tls.cycle.time={config.cycle_s}",
        f"--tls.left-green.time={config.left_green_s}",
        "--crossings.guess",
        "--output.street-names=false",
        "--no-warnings",
    ]
    if half:
        args.append("--tls.half-offset=" + ",".join(half))
    run(args, "netconvert (turn lanes)", workdir)
    return workdir / "net.net.xml"
