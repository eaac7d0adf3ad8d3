"""Drawing the ego's route: 400-700 m through 1-3 signalised junctions, with a chosen turn mix.

The turn mix is set, not left to chance: episode ``ordinal`` (the seed of the new kinds, ``seed
// 10`` for the test-split seeds of ``generated``) asks for :func:`route_target`: the movement
at the first signalised junction cycles left, right, left, right, straight (40 % left, 40 %
right, 20 % straight) and the number of signalised junctions on the route 1, 2, 3 (each for
five ordinals in a row), so that any 15 consecutive ordinals hold every combination once.

:func:`enumerate_routes` walks the road graph of :class:`riskmap.sim.netmap.NetMap` from the
ego's edge (depth first, successors in a seeded random order, no node twice, no U-turn, a
budget of edge expansions) and lists every route whose length from the ego first reaches
``ROUTE_MIN_M`` (it stops there), with what it crosses: a **junction** is a node with 3+ arms
(``NetMap.node_arms``), a **signalised** crossing one whose movement a traffic light controls,
the **turn** at a junction SUMO's direction of that movement (``l``/``L`` left, ``r``/``R``
right, ``s`` straight). :func:`route_tier` scores a route against the target (0: the asked-for
turn, signal count and length, drivable from the ego's lane without a lane change before the
first junction); the episode takes the best tier among its candidate egos.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from clients.closed_loop.route import lane_links
from riskmap.scene import Lane
from riskmap.sim.netmap import NetMap

ROUTE_MIN_M, ROUTE_MAX_M = 400.0, 700.0
TURN_CYCLE: tuple[str, ...] = ("left", "right", "left", "right", "straight")
SIGNAL_COUNTS: tuple[int, ...] = (1, 2, 3)
EXPANSION_BUDGET = 3000  # edges expanded per ego candidate
TURN_CLASS = {"l": "left", "L": "left", "r": "right", "R": "right", "s": "straight", "t": "turn"}


@dataclass(frozen=True)
class RouteTarget:
    """What an episode's route should be: ``turn`` at its first signalised junction and
    ``signals`` signalised junctions in all, ``ROUTE_MIN_M``-``ROUTE_MAX_M`` long."""

    turn: str
    signals: int


def route_target(ordinal: int) -> RouteTarget:
    """The target of episode ``ordinal`` (see the module docstring)."""
    o = int(ordinal)
    return RouteTarget(TURN_CYCLE[o % 5], SIGNAL_COUNTS[(o // 5) % 3])


@dataclass
class RouteDraw:
    """One candidate route from the ego's position (metres).

    ``edges``: SUMO edge ids, the ego's edge first; ``length_m``: from the ego to the end of the
    last edge; ``crossings``: per node passed, ``{"node", "junction" (3+ arms), "signalised",
    "turn" (left / right / straight / turn)}``; ``lane_ok``: the ego's lane leads into the
    second edge without a lane change.
    """

    edges: list[str]
    length_m: float
    crossings: list[dict[str, Any]] = field(default_factory=list)
    lane_ok: bool = True

    @property
    def signals(self) -> int:
        return sum(1 for c in self.crossings if c["signalised"])

    @property
    def junctions(self) -> int:
        return sum(1 for c in self.crossings if c["junction"])

    @property
    def first_turn(self) -> str | None:
        """The turn at the first signalised crossing (None: none)."""
        return next((c["turn"] for c in self.crossings if c["signalised"]), None)

    @property
    def turns(self) -> list[str]:
        """The turn at every junction crossed, in order."""
        return [c["turn"] for c in self.crossings if c["junction"]]


def vehicle_successors(lanes: dict[str, Lane]) -> dict[str, list[str]]:
    """Edge id -> the edges a passenger car can drive into from it (through junction lanes)."""
    out: dict[str, set[str]] = {}
    for lid, ln in lanes.items():
        if lid.startswith(":") or ln.lane_type != "vehicle":
            continue
        edge = lid.rsplit("_", 1)[0]
        for path in lane_links(lanes, lid, None):
            nxt = lanes[path[-1]]
            if nxt.lane_type == "vehicle":
                out.setdefault(edge, set()).add(path[-1].rsplit("_", 1)[0])
    return {e: sorted(s) for e, s in out.items()}


def enumerate_routes(
    netmap: NetMap,
    successors: dict[str, list[str]],
    start_edge: str,
    start_pos: float,
    rng: np.random.Generator,
    budget: int = EXPANSION_BUDGET,
    min_m: float = ROUTE_MIN_M,
) -> list[RouteDraw]:
    """Routes from ``start_pos`` m along ``start_edge`` that first reach ``min_m`` m at the end
    of their last edge (see the module docstring; at most ``budget`` edge expansions)."""
    edges, turns, arms = netmap.edges, netmap.turns, netmap.node_arms
    if start_edge not in edges:
        return []
    first = max(edges[start_edge].length - start_pos, 0.0)
    out: list[RouteDraw] = []
    # stack of (edges so far, length so far, crossings so far, nodes visited)
    stack = [([start_edge], first, [], {edges[start_edge].from_node})]
    spent = 0
    while stack and spent < budget:
        path, length, crossings, seen = stack.pop()
        if length >= min_m:
            out.append(RouteDraw(list(path), length, list(crossings)))
            continue
        spent += 1
        last = edges[path[-1]]
        nxt = [e for e in successors.get(path[-1], []) if e in edges]
        order = rng.permutation(len(nxt)) if nxt else []
        for i in order:
            e = nxt[int(i)]
            turn = turns.get((path[-1], e))
            if turn is None or turn.direction == "t" or edges[e].to_node in seen:
                continue
            node = last.to_node
            crossing = {
                "node": node,
                "junction": arms.get(node, 0) >= 3,
                "signalised": turn.tls_id is not None,
                "turn": TURN_CLASS.get(turn.direction, "straight"),
            }
            stack.append(
                (
                    [*path, e],
                    length + turn.length + edges[e].length,
                    [*crossings, crossing],
                    seen | {node},
                )
            )
    return out


def route_tier(route: RouteDraw, target: RouteTarget, max_m: float = ROUTE_MAX_M) -> int:
    """0 where ``route`` is what ``target`` asks for; otherwise the sum of 1 (a lane change is
    needed before the first junction), 2 (another number of signalised junctions; none at all
    counts 32), 4 (longer than ``max_m``) and 8 (another turn at the first signal)."""
    tier = 0 if route.lane_ok else 1
    if route.signals == 0:
        tier += 32
    elif route.signals != target.signals:
        tier += 2
    if route.length_m > max_m:
        tier += 4
    if route.first_turn != target.turn:
        tier += 8
    return tier


def mark_lane_ok(routes: list[RouteDraw], lanes: dict[str, Lane], ego_lane: str) -> None:
    """Set each route's ``lane_ok``: the ego's lane leads into the route's second edge."""
    cache: dict[str, bool] = {}
    for r in routes:
        if len(r.edges) < 2:
            r.lane_ok = True
            continue
        nxt = r.edges[1]
        if nxt not in cache:
            cache[nxt] = bool(lane_links(lanes, ego_lane, nxt))
        r.lane_ok = cache[nxt]
