"""The plan-v1 request of each step, built from SUMO's state."""

from __future__ import annotations

from dataclasses import replace
from types import SimpleNamespace
from typing import Any

import numpy as np

from clients.closed_loop.config import (
    DIVERGE_ROOM_M,
    HINT_FRAMES,
    HINT_MIN_SPEED,
    HISTORY,
    LANE_CROP_M,
)
from riskmap.contract import DT
from riskmap.extract import extract_request
from riskmap.scene import Lane, Scene, SceneMap, Tracks, TrafficLight
from riskmap.sim.netmap import NetMap
from riskmap.sim.simulate import (
    VEHICLE,
    lane_lights,
)
from riskmap.types import NDArrayF64


class _RequestMixin:
    """Requests of :class:`clients.closed_loop.episode._Episode`."""

    def _scene(self) -> Scene:
        """A Scene of HISTORY past frames (the newest = now) and HINT_FRAMES route hints."""
        tr, cfg = self.tracker, self.cfg
        ego_xy = self.ego_hist[-1, :2]
        present = tr.present()
        ego_slot = tr.slot.get(self.ego)
        present = present[present != ego_slot] if ego_slot is not None else present
        d = np.linalg.norm(tr.front[present, -1] - ego_xy, axis=1)
        near = present[d <= cfg.radius_m + 15.0]
        a_states, a_valid = tr.boxes(near, HISTORY)
        K = HISTORY + HINT_FRAMES
        N = 1 + near.size
        states = np.zeros((N, K, 5))
        valid = np.zeros((N, K), dtype=bool)
        states[0, :HISTORY] = self.estimator.rows  # what the planner is told (estimation)
        valid[0, :HISTORY] = self.ego_valid
        states[1:, :HISTORY] = a_states
        valid[1:, :HISTORY] = a_valid
        speed = max(float(np.hypot(*self.ego_hist[-1, 3:5])), HINT_MIN_SPEED)
        hint_s = self.s_near + speed * DT * np.arange(1, HINT_FRAMES + 1)
        hint_s = hint_s[hint_s < self.chain.length]
        states[0, HISTORY : HISTORY + hint_s.size, :2] = self.chain.points_at(hint_s)
        valid[0, HISTORY : HISTORY + hint_s.size] = True
        sizes = np.concatenate([self.ego_size[None], tr.size[near]])
        types = np.concatenate([[VEHICLE], tr.kind[near]]).astype(np.int64)
        ids = [self.ego, *(str(tr.ids[s]) for s in near)]
        tracks = Tracks(ids, states, valid, sizes, types, ego_index=0)

        reach = cfg.radius_m + LANE_CROP_M
        lb = self.lane_box
        keep = (
            (lb[:, 0] <= ego_xy[0] + reach)
            & (lb[:, 2] >= ego_xy[0] - reach)
            & (lb[:, 1] <= ego_xy[1] + reach)
            & (lb[:, 3] >= ego_xy[1] - reach)
        )
        lanes = [self._lane_for_route(self.netmap.lanes[i]) for i in np.flatnonzero(keep)]
        cb, r5 = self.cross_box, cfg.radius_m + 5.0
        ck = (
            (cb[:, 0] <= ego_xy[0] + r5)
            & (cb[:, 2] >= ego_xy[0] - r5)
            & (cb[:, 1] <= ego_xy[1] + r5)
            & (cb[:, 3] >= ego_xy[1] - r5)
        )
        crosswalks = [self.netmap.crosswalks[i] for i in np.flatnonzero(ck)]
        lights = [
            TrafficLight(tl.id, tl.stop_line, np.full(K, int(tl.states[0])), tl.lane_id)
            for tl in self._lights_now(ego_xy, cfg.radius_m + 5.0)
        ]
        return Scene(
            scene_id=f"sumo-loop-{cfg.seed}",
            source="sumo",
            timestamps=np.round(np.arange(K) * DT, 6),
            tracks=tracks,
            map=SceneMap(
                lanes=lanes,
                crosswalks=crosswalks,
                traffic_lights=lights,
                static_obstacles=self.parked_boxes,
            ),
            dt=DT,
        )

    def _lane_for_route(self, lane: Lane) -> Lane:
        """``lane`` itself where it may carry a reference line along the route (see
        :class:`RouteLanes`; any lane while the ego is off its route), else a copy typed
        ``"bike"``, which :func:`riskmap.extract.extract_request` never takes for a route line
        (it still goes into ``map.lanes`` as context)."""
        lid = lane.id
        if self.off_route or lane.lane_type != "vehicle" or lid in self.route_lanes.following:
            return lane
        edge = self.route_lanes.diverging.get(lid)
        if edge is not None:
            end = self.edge_end.get(edge)
            if end is None or end - self.s_near > DIVERGE_ROOM_M:
                return lane
        out = self.blocked.get(lid)
        if out is None:
            out = self.blocked[lid] = replace(lane, lane_type="bike")
        return out

    def _lights_now(self, xy: NDArrayF64, radius: float) -> list[TrafficLight]:
        """Per-lane lights (states (1,)) of the signal groups within ``radius`` of ``xy``,
        assigned as riskmap.sim.simulate does (straight link first, else the strictest)."""
        if not self.signals:
            return []
        mid = 0.5 * (self.stop_a + self.stop_b)
        idx = np.flatnonzero(np.linalg.norm(mid - xy, axis=1) <= radius)
        groups = [self.signals[i] for i in idx]
        states = {g.tls_id: [self.tls_state[g.tls_id]] for g in groups}
        lights, _ = lane_lights(NetMap(signals=groups), SimpleNamespace(lights=states), 1)
        return lights

    def request(self, step: int) -> dict[str, Any]:
        """The plan-v1 request (map frame) at the current step."""
        doc = extract_request(
            self._scene(), HISTORY - 1, radius=self.cfg.radius_m, num_samples=self.cfg.samples
        )
        doc["request_id"] = f"sumo-{self.cfg.seed}/{step}"
        doc["options"]["return"] = "trajectory"
        return doc

    # -- control ------------------------------------------------------------------------------
