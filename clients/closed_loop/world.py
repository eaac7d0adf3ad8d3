"""Setting up an episode's SUMO world: network, traffic, parked cars, warm-up, the ego and its
route."""

from __future__ import annotations

import json
import os
import shutil
from dataclasses import asdict, replace
from pathlib import Path
from types import SimpleNamespace

import numpy as np

from clients.closed_loop.config import (
    BUFFER,
    DEFAULT_DURATION_S,
    EGO_CANDIDATES,
    EGO_ENOUGH,
    EGO_SEED_TAG,
    HISTORY,
    PARK_SEED_TAG,
    SELECT_WINDOW_S,
    TLS_MAX_M,
    TLS_MIN_M,
    EpisodeSetupError,
    route_ordinal,
)
from clients.closed_loop.route import RouteChain, RouteLanes, edge_of, lane_chain
from clients.closed_loop.routes import (
    RouteDraw,
    enumerate_routes,
    mark_lane_ok,
    route_target,
    route_tier,
    vehicle_successors,
)
from clients.closed_loop.tracker import Tracker
from riskmap.contract import DT
from riskmap.geometry.polyline import project_points
from riskmap.scene import Lane, StaticObstacle
from riskmap.sim._tools import import_libsumo
from riskmap.sim.conversion import PEDESTRIAN, VCLASS_TYPE
from riskmap.sim.kinds import World, build_world
from riskmap.sim.netmap import NetMap, SignalGroup, read_net_map
from riskmap.sim.simulate import VEHICLE, SimConfig, add_parked, parked_obstacles, sumo_args
from riskmap.sim.traffic import TrafficMix, choose_parking, make_trips

PARKED_NEAR_M = 3.0  # m: a parked car this close to the lane chain is on the route


class _WorldMixin:
    """Set-up of :class:`clients.closed_loop.episode._Episode` (libsumo: one per process)."""

    # -- set-up ---------------------------------------------------------------------------
    def _setup(self) -> None:
        cfg, seed = self.cfg, self.cfg.seed
        # the traffic covers at least the default length, so that a shorter episode is the
        # beginning of the default one (same world, ego and route)
        run_s = max(cfg.duration_s, DEFAULT_DURATION_S)
        self.sim_cfg = SimConfig(warmup_s=cfg.warmup_s, duration_s=run_s + SELECT_WINDOW_S + 5.0)
        end_s = self.sim_cfg.warmup_s + self.sim_cfg.duration_s
        world, vtypes, routes = prepare_world(cfg.kind, seed, end_s, self.cache, self.work)
        self.world = world
        self.result.world = world.name
        self.netmap: NetMap = world.netmap
        self.sim_cfg = replace(self.sim_cfg, traffic=world.traffic, parked=world.parked)
        rng = np.random.default_rng([int(seed), PARK_SEED_TAG])
        parking = choose_parking(
            _parking_in(self.netmap, world.region), world.parked, rng, world.parking_min_m
        )
        self.lanes = {ln.id: ln for ln in self.netmap.lanes}
        self.successors = vehicle_successors(self.lanes)
        self._map_index()

        ls = self.ls = import_libsumo()
        import traci.constants as tc

        self.tc = tc
        args = sumo_args(self.sim_cfg, seed, world.net, vtypes, routes, self.work, len(parking))
        ls.start([*args, "--collision.mingap-factor", "0"])
        self.started = True
        self.parked_ids: list[str] = add_parked(ls, parking)
        variables = [tc.VAR_POSITION, tc.VAR_ANGLE, tc.VAR_SPEED]
        self.j_veh, self.j_per = self.netmap.junction_ids[0], self.netmap.junction_ids[-1]
        ls.junction.subscribeContext(self.j_veh, tc.CMD_GET_VEHICLE_VARIABLE, 1e7, variables)
        ls.junction.subscribeContext(self.j_per, tc.CMD_GET_PERSON_VARIABLE, 1e7, variables)
        self.tracker = Tracker()
        self.tls_state: dict[str, str] = {}
        self.prev_tls_state: dict[str, str] = {}
        self.controlled_links = {
            tls: ls.trafficlight.getControlledLinks(tls) for tls in self.netmap.tls_ids
        }

        n_warm = round(cfg.warmup_s / DT)
        for k in range(n_warm):
            ls.simulationStep()
            if k >= n_warm - BUFFER:
                self._record()
        self.parked_boxes = self._parked()
        choice = self._select_ego()
        waited = 0
        while choice is None and waited < round(SELECT_WINDOW_S / DT):
            for _ in range(10):
                ls.simulationStep()
                self._record()
            waited += 10
            choice = self._select_ego()
        if choice is None:
            raise EpisodeSetupError(f"seed {seed}: no car approaching a traffic light")
        self._take_ego(*choice)

    def _map_index(self) -> None:
        """Bounding boxes of lanes and crosswalks, stop lines as arrays (for cheap crops)."""
        nm = self.netmap
        self.lane_box = np.array(
            [[*ln.centerline.min(axis=0), *ln.centerline.max(axis=0)] for ln in nm.lanes]
        ).reshape(-1, 4)
        self.cross_box = np.array(
            [[*c.polygon.min(axis=0), *c.polygon.max(axis=0)] for c in nm.crosswalks]
        ).reshape(-1, 4)
        self.signals: list[SignalGroup] = nm.signals
        self.stop_a = np.array([g.stop_line[0] for g in nm.signals]).reshape(-1, 2)
        self.stop_b = np.array([g.stop_line[1] for g in nm.signals]).reshape(-1, 2)

    def _record(self) -> None:
        """Read the subscriptions and light states of the step just simulated."""
        ls, tc = self.ls, self.tc
        POS, ANG, SPD = tc.VAR_POSITION, tc.VAR_ANGLE, tc.VAR_SPEED
        recs: dict[str, tuple[float, float, float, float]] = {}
        persons: set[str] = set()
        parked = set(self.parked_ids)
        for j, is_person in ((self.j_veh, False), (self.j_per, True)):
            for oid, d in ls.junction.getContextSubscriptionResults(j).items():
                if oid in parked:
                    continue
                x, y = d[POS]
                if abs(x) > 1e7 or abs(y) > 1e7:
                    continue
                recs[oid] = (x, y, d[ANG], d[SPD])
                if is_person:
                    persons.add(oid)
        ego = getattr(self, "ego", None)
        if ego is not None and ego not in recs and ego in ls.vehicle.getIDList():
            # placed off every lane (moveToXY keeps it, the lane-based subscription drops it)
            x, y = ls.vehicle.getPosition(ego)
            recs[ego] = (x, y, ls.vehicle.getAngle(ego), ls.vehicle.getSpeed(ego))

        def describe(oid: str) -> tuple[float, float, int, str]:
            if oid in persons:
                p = ls.person
                return p.getLength(oid), p.getWidth(oid), PEDESTRIAN, p.getTypeID(oid)
            v = ls.vehicle
            kind = VCLASS_TYPE.get(v.getVehicleClass(oid), VEHICLE)
            return v.getLength(oid), v.getWidth(oid), kind, v.getTypeID(oid)

        self.tracker.push(dict(sorted(recs.items())), describe)
        self.prev_tls_state = self.tls_state
        self.tls_state = {t: ls.trafficlight.getRedYellowGreenState(t) for t in self.netmap.tls_ids}

    def _parked(self) -> list[StaticObstacle]:
        ls = self.ls
        alive = set(ls.vehicle.getIDList())
        rows = []
        for vid in self.parked_ids:
            if vid in alive:
                x, y = ls.vehicle.getPosition(vid)
                rows.append(
                    (
                        vid,
                        x,
                        y,
                        ls.vehicle.getAngle(vid),
                        ls.vehicle.getLength(vid),
                        ls.vehicle.getWidth(vid),
                    )
                )
        return parked_obstacles(SimpleNamespace(parked=rows))

    def _select_ego(self) -> tuple[str, RouteDraw] | None:
        """The ego and its route: among the passenger cars on a normal lane with 1.5 s of
        history whose next light is 20-150 m ahead, in a seeded order, the routes of up to
        EGO_CANDIDATES cars are drawn (:func:`enumerate_routes`) and the best tier against the
        episode's target taken (a seeded draw among the cars, then the routes, that reach it)."""
        ls, tr = self.ls, self.tracker
        parked = set(self.parked_ids)
        cands: list[str] = []
        for v in sorted(ls.vehicle.getIDList()):
            if v in parked or ls.vehicle.getVehicleClass(v) != "passenger":
                continue
            if not ls.vehicle.getTypeID(v).startswith("car_"):
                continue
            lane = ls.vehicle.getLaneID(v)
            if not lane or lane.startswith(":") or lane not in self.lanes:
                continue
            s = tr.slot.get(v)
            if s is None or not tr.valid[s, -HISTORY:].all():
                continue
            tls = ls.vehicle.getNextTLS(v)
            if not tls or not TLS_MIN_M <= tls[0][2] <= TLS_MAX_M:
                continue
            cands.append(v)
        if not cands:
            return None
        seed = int(self.cfg.seed)
        target = route_target(route_ordinal(seed, self.cfg.kind))
        rng = np.random.default_rng([seed, EGO_SEED_TAG])
        best: list[tuple[int, str, list[RouteDraw]]] = []
        for n, i in enumerate(rng.permutation(len(cands))[:EGO_CANDIDATES]):
            v = cands[int(i)]
            routes = enumerate_routes(
                self.netmap,
                self.successors,
                ls.vehicle.getRoadID(v),
                ls.vehicle.getLanePosition(v),
                np.random.default_rng([seed, EGO_SEED_TAG, n]),
            )
            mark_lane_ok(routes, self.lanes, ls.vehicle.getLaneID(v))
            if not routes:
                continue
            tiers = [route_tier(r, target) for r in routes]
            low = min(tiers)
            best.append((low, v, [r for r, k in zip(routes, tiers, strict=True) if k == low]))
            if sum(1 for k, _, _ in best if k == 0) >= EGO_ENOUGH:
                break
        if not best:
            return None
        low = min(k for k, _, _ in best)
        top = [(v, rs) for k, v, rs in best if k == low]
        ego, routes = top[int(rng.integers(len(top)))]
        route = routes[int(rng.integers(len(routes)))]
        self.result.route_tier = low
        self.result.route_target = {"turn": target.turn, "signals": target.signals}
        return ego, route

    def _take_ego(self, ego: str, drawn: RouteDraw) -> None:
        ls, r = self.ls, self.result
        self.ego = ego
        r.ego_id = ego
        r.ego_type = ls.vehicle.getTypeID(ego)
        self.ego_size = np.array([ls.vehicle.getLength(ego), ls.vehicle.getWidth(ego)])
        try:
            ls.vehicle.setRoute(ego, drawn.edges)
        except ls.TraCIException as exc:
            raise EpisodeSetupError(
                f"seed {self.cfg.seed}: SUMO refused the route: {exc}"
            ) from None
        self.route_edges = list(drawn.edges)
        r.route_m = round(drawn.length_m, 2)
        r.route_junctions, r.route_signals = drawn.junctions, drawn.signals
        r.route_turns = drawn.turns
        ids = lane_chain(
            self.lanes, self.route_edges, ls.vehicle.getLaneID(ego), max_edges=len(drawn.edges)
        )
        self.chain = RouteChain.build(self.lanes, ids)
        self.route_lanes = RouteLanes.build(self.lanes, self.route_edges)
        self.edge_end = {
            edge_of(lid): float(end)
            for lid, end in zip(self.chain.lane_ids, self.chain.lane_end, strict=True)
            if not lid.startswith(":")
        }
        self.blocked: dict[str, Lane] = {}
        self.off_route = False
        slot = self.tracker.slot[ego]
        states, valid = self.tracker.boxes(np.array([slot]), HISTORY)
        self.ego_hist = states[0].copy()  # (16, 5) box states, newest last
        self.ego_valid = valid[0].copy()
        s0, _ = self.chain.locate(self.ego_hist[-1, :2], 0.0, behind=0.0, ahead=self.chain.length)
        self.s_start = self.s_near = self.s_best = self.s_clean = s0
        self.result.goal_m = max(self.chain.length - s0, 1.0)
        self.signal_of_lane = {g.lane_id: g for g in self.signals}
        by_edge: dict[str, list[SignalGroup]] = {}
        for g in self.signals:
            by_edge.setdefault(edge_of(g.lane_id), []).append(g)
        self.route_signals = [(e, by_edge[e]) for e in self.route_edges if e in by_edge]
        corners = [ob.polygon for ob in self.parked_boxes]
        r.parked_near_route = sum(
            1
            for c in corners
            if float(project_points(c, self.chain.line)[0].min()) <= PARKED_NEAR_M
        )
        self.speeds: list[float] = [float(ls.vehicle.getSpeed(ego))]
        if self.cfg.driver != "sumo":
            ls.vehicle.setSpeedMode(ego, 0)
            ls.vehicle.setLaneChangeMode(ego, 0)


def _build(kind: str, seed: int, end_s: float, folder: Path) -> tuple[World, Path, list[Path]]:
    """The world of episode ``seed`` of ``kind`` and its trips for ``[0, end_s]`` s, in
    ``folder``: (world, vType file, route files)."""
    world = build_world(kind, seed, folder)
    vtypes, routes = make_trips(
        world.net,
        world.netmap,
        folder,
        seed,
        end_s,
        world.traffic,
        SimConfig().car_follow_model,
        pedestrians=world.pedestrians,
        kind=world.trip_kind,
        region=world.region,
    )
    return world, vtypes, routes


def prepare_world(
    kind: str, seed: int, end_s: float, cache: Path | None, scratch: Path
) -> tuple[World, Path, list[Path]]:
    """The world and trips of an episode (see :func:`_build`): built in ``scratch``, or with a
    ``cache`` folder built once into ``cache/<kind>-<seed>-<end>/`` and read from there by every
    later episode of the same kind, seed and length (the drivers of a matrix). A folder is
    built under a temporary name and renamed when complete, so that episodes running at once
    never read half a world."""
    if cache is None:
        return _build(kind, seed, end_s, scratch)
    key = f"{kind}-{int(seed):05d}-{end_s:g}"
    final = Path(cache) / key
    stamp = final / "world.json"
    if not stamp.exists():
        tmp = Path(cache) / f".{key}.{os.getpid()}"
        shutil.rmtree(tmp, ignore_errors=True)
        world, vtypes, routes = _build(kind, seed, end_s, tmp)

        def rel(path: Path) -> str:
            path = Path(path)
            return path.name if path.parent == tmp else str(path)

        doc = {
            "kind": world.kind,
            "name": world.name,
            "net": rel(world.net),
            "region": world.region,
            "traffic": asdict(world.traffic),
            "parked": world.parked,
            "parking_min_m": world.parking_min_m,
            "pedestrians": world.pedestrians,
            "trip_kind": world.trip_kind,
            "vtypes": rel(vtypes),
            "routes": [rel(r) for r in routes],
        }
        (tmp / "world.json").write_text(json.dumps(doc, indent=1))
        try:
            os.rename(tmp, final)
        except OSError:  # built meanwhile by another episode: use that one
            shutil.rmtree(tmp, ignore_errors=True)
    doc = json.loads(stamp.read_text())

    def path(name: str) -> Path:
        return final / name if "/" not in name else Path(name)

    net = path(doc["net"])
    world = World(
        doc["kind"],
        doc["name"],
        net,
        read_net_map(net),
        tuple(doc["region"]) if doc["region"] is not None else None,
        TrafficMix(**doc["traffic"]),
        int(doc["parked"]),
        float(doc["parking_min_m"]),
        bool(doc["pedestrians"]),
        doc["trip_kind"],
    )
    return world, path(doc["vtypes"]), [path(r) for r in doc["routes"]]


def _parking_in(netmap: NetMap, region: tuple[float, float, float, float] | None) -> NetMap:
    """``netmap`` with only the parking lanes whose edge's middle lies in ``region``."""
    if region is None:
        return netmap
    x0, y0, x1, y1 = region
    keep = []
    for p in netmap.parking_lanes:
        mx, my = netmap.edges[p[1]].midpoint
        if x0 <= mx <= x1 and y0 <= my <= y1:
            keep.append(p)
    return replace(netmap, parking_lanes=keep)
