"""Setting up an episode's SUMO world: network, traffic, parked cars, warm-up, the ego."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np

from clients.closed_loop.config import (
    AFTER_TLS_M,
    BUFFER,
    DT,
    EGO_SEED_TAG,
    GOAL_PAST_M,
    HISTORY,
    PARK_SEED_TAG,
    SELECT_WINDOW_S,
    TLS_MAX_M,
    TLS_MIN_M,
    EpisodeSetupError,
)
from clients.closed_loop.route import RouteChain, RouteLanes, _edge_of, lane_chain
from clients.closed_loop.tracker import Tracker
from riskmap.scene import Lane, StaticObstacle
from riskmap.sim._tools import import_libsumo
from riskmap.sim.netmap import NetMap, SignalGroup, read_net_map
from riskmap.sim.network import NetworkConfig, make_network
from riskmap.sim.simulate import (
    PEDESTRIAN,
    VCLASS_TYPE,
    VEHICLE,
    SimConfig,
    _obstacles,
    _sumo_args,
)
from riskmap.sim.traffic import PARKED, choose_parking, make_trips
from riskmap.types import NDArrayF64


class _WorldMixin:
    """Set-up of :class:`clients.closed_loop.episode._Episode` (libsumo: one per process)."""

    # -- set-up ---------------------------------------------------------------------------
    def _setup(self) -> None:
        cfg, seed = self.cfg, self.cfg.seed
        net_cfg = NetworkConfig.sample(seed)
        self.sim_cfg = SimConfig(
            warmup_s=cfg.warmup_s, duration_s=cfg.duration_s + SELECT_WINDOW_S + 5.0
        )
        net = make_network(seed, self.work, net_cfg)
        self.netmap: NetMap = read_net_map(net)
        vtypes, routes = make_trips(
            net,
            self.netmap,
            self.work,
            seed,
            self.sim_cfg.warmup_s + self.sim_cfg.duration_s,
            self.sim_cfg.traffic,
            self.sim_cfg.car_follow_model,
            pedestrians=net_cfg.sidewalks,
            kind=net_cfg.kind,
        )
        rng = np.random.default_rng([int(seed), PARK_SEED_TAG])
        parking = choose_parking(self.netmap, self.sim_cfg.parked, rng)
        self.lanes = {ln.id: ln for ln in self.netmap.lanes}
        self._map_index()

        ls = self.ls = import_libsumo()
        import traci.constants as tc

        self.tc = tc
        args = _sumo_args(self.sim_cfg, seed, net, vtypes, routes, self.work, len(parking))
        ls.start([*args, "--collision.mingap-factor", "0"])
        self.started = True
        self.parked_ids: list[str] = []
        for i, (edge, lane, pos) in enumerate(parking):  # as riskmap.sim.simulate._run_sumo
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
            self.parked_ids.append(vid)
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
        ego = self._select_ego()
        waited = 0
        while ego is None and waited < round(SELECT_WINDOW_S / DT):
            for _ in range(10):
                ls.simulationStep()
                self._record()
            waited += 10
            ego = self._select_ego()
        if ego is None:
            raise EpisodeSetupError(f"seed {seed}: no car approaching a traffic light")
        self._take_ego(ego)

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
        return _obstacles(SimpleNamespace(parked=rows))

    def _select_ego(self) -> str | None:
        ls, tr = self.ls, self.tracker
        parked = set(self.parked_ids)
        long_route = self.cfg.duration_s * 13.0 + 20.0
        cands: list[tuple[str, bool]] = []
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
            route = ls.vehicle.getRoute(v)
            last_len = ls.lane.getLength(f"{route[-1]}_0")
            remaining = ls.vehicle.getDrivingDistance(v, route[-1], 0.0) + last_len
            if remaining < tls[0][2] + AFTER_TLS_M:
                continue
            cands.append((v, remaining >= long_route))
        if not cands:
            return None
        preferred = [v for v, ok in cands if ok] or [v for v, _ in cands]
        rng = np.random.default_rng([int(self.cfg.seed), EGO_SEED_TAG])
        return preferred[int(rng.integers(len(preferred)))]

    def _take_ego(self, ego: str) -> None:
        ls, r = self.ls, self.result
        self.ego = ego
        r.ego_id = ego
        r.ego_type = ls.vehicle.getTypeID(ego)
        self.ego_size = np.array([ls.vehicle.getLength(ego), ls.vehicle.getWidth(ego)])
        route = list(ls.vehicle.getRoute(ego))
        self.route_edges = route[ls.vehicle.getRouteIndex(ego) :]
        ids = lane_chain(self.lanes, self.route_edges, ls.vehicle.getLaneID(ego))
        self.chain = RouteChain.build(self.lanes, ids)
        self.route_lanes = RouteLanes.build(self.lanes, self.route_edges)
        self.edge_end = {
            _edge_of(lid): float(end)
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
        signal_lanes = {g.lane_id for g in self.signals}
        goal = self.chain.length
        for lid, end in zip(self.chain.lane_ids, self.chain.lane_end, strict=True):
            if lid in signal_lanes and end > s0:
                goal = min(float(end) + GOAL_PAST_M, self.chain.length)
                break
        self.result.goal_m = max(goal - s0, 1.0)
        self.speeds: list[float] = [float(ls.vehicle.getSpeed(ego))]
        self.plan: NDArrayF64 | None = None
        self.plan_age = 0
        if self.cfg.driver != "sumo":
            ls.vehicle.setSpeedMode(ego, 0)
            ls.vehicle.setLaneChangeMode(ego, 0)

    # -- the request ------------------------------------------------------------------------
