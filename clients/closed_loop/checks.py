"""The checks after each step: collisions, stop-line crossings, progress."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np

from clients.closed_loop.config import BOX_CHECK_M, ON_ROUTE_M
from clients.closed_loop.route import _edge_of, segment_crossings
from riskmap.metrics import boxes_overlap
from riskmap.sim.netmap import NetMap, SignalGroup
from riskmap.sim.simulate import (
    _LIGHT_LUT,
    RED,
    UNKNOWN,
    YELLOW,
    _lights,
)
from riskmap.types import NDArrayF64


class _CheckMixin:
    """Checks of :class:`clients.closed_loop.episode._Episode`."""

    def _ego_now(self) -> tuple[NDArrayF64, float] | None:
        """(box state [x, y, yaw, vx, vy], speed m/s) of the ego after the step (None: gone)."""
        s = self.tracker.slot.get(self.ego)
        if s is None or not self.tracker.valid[s, -1]:
            return None
        if self.cfg.driver != "sumo":
            return self.commanded, self.commanded_speed
        states, _ = self.tracker.boxes(np.array([s]), 1)
        return states[0, -1], float(self.tracker.speed[s, -1])

    def _check(self, t: float, before: NDArrayF64, after: NDArrayF64) -> None:
        """Collisions, light crossings and progress of the step that ended at ``t`` s."""
        r, ls, tr = self.result, self.ls, self.tracker
        hit = False
        for c in ls.simulation.getCollisions():
            if self.ego in (c.collider, c.victim):
                other = c.victim if c.collider == self.ego else c.collider
                pair = (c.collider, c.victim)
                if pair not in self.pairs:
                    self.pairs.add(pair)
                    r.collisions_sumo += 1
                    r.collision_events.append([round(t, 3), c.collider, c.victim, c.type])
                    if other not in r.collision_partners:
                        r.collision_partners.append(other)
                hit = True
        # box overlap against everything near
        ego_box = np.array([*after[:3], *self.ego_size])
        present = tr.present()
        ego_slot = tr.slot.get(self.ego)
        present = present[present != ego_slot] if ego_slot is not None else present
        d = np.linalg.norm(tr.front[present, -1] - after[:2], axis=1)
        near = present[d <= BOX_CHECK_M]
        boxes = [np.zeros((0, 5))]
        names: list[str] = []
        if near.size:
            st, _ = tr.boxes(near, 1)
            boxes.append(np.concatenate([st[:, 0, :3], tr.size[near]], axis=1))
            names += [str(tr.ids[s]) for s in near]
        for ob in self.parked_obs:
            boxes.append(ob[1][None])
            names.append(ob[0])
        all_boxes = np.concatenate(boxes)
        if all_boxes.shape[0]:
            over = boxes_overlap(ego_box[None], all_boxes)
            if over.any():
                r.collision_steps_box += 1
                hit = True
                for i in np.flatnonzero(over):
                    if names[i] not in r.collision_partners:
                        r.collision_partners.append(names[i])
        if hit and r.first_collision_s is None:
            r.first_collision_s = round(t, 3)
        r.collision = r.collision or hit

        # stop lines: the front bumper's step against every signalled lane's line
        half = 0.5 * float(self.ego_size[0])
        p = before[:2] + half * np.array([np.cos(before[2]), np.sin(before[2])])
        q = after[:2] + half * np.array([np.cos(after[2]), np.sin(after[2])])
        if self.signals and np.linalg.norm(q - p) > 1e-6:
            crossed, fwd = segment_crossings(p, q, self.stop_a, self.stop_b)
            for g in np.flatnonzero(crossed & (fwd > 0)):
                code = self._movement_state(self.signals[int(g)])
                r.stop_lines_crossed += 1
                name = ("red", "yellow", "green", "unknown")[code]
                r.light_events.append([round(t, 3), self.signals[int(g)].lane_id, name])
                if code == RED:
                    r.red_light_violations += 1
                elif code == YELLOW:
                    r.yellow_crossings += 1

        # progress along the chain
        if not ls.vehicle.getLaneID(self.ego):
            r.off_road_steps += 1
        s, dist = self.chain.locate(after[:2], self.s_near)
        self.off_route = dist > ON_ROUTE_M
        if not self.off_route:
            self.s_near = s
            self.s_best = max(self.s_best, s)
            if not r.collision:
                self.s_clean = self.s_best
        else:
            r.off_route_steps += 1

    def _movement_state(self, g: SignalGroup) -> int:
        """LIGHT_STATES code, when the step began, of the link the ego takes from lane ``g``."""
        state = self.prev_tls_state.get(g.tls_id, "")
        edge = _edge_of(g.lane_id)
        nxt = None
        if edge in self.route_edges:
            i = self.route_edges.index(edge)
            nxt = self.route_edges[i + 1] if i + 1 < len(self.route_edges) else None
        links = self.controlled_links.get(g.tls_id, [])
        codes = [
            int(_LIGHT_LUT[ord(state[i])])
            for i, lk in enumerate(links)
            if i < len(state)
            and any(a == g.lane_id and nxt is not None and _edge_of(b) == nxt for a, b, _ in lk)
        ]
        if codes:
            return max(codes)  # one movement; its links share a state
        lights, _ = _lights(NetMap(signals=[g]), SimpleNamespace(lights={g.tls_id: [state]}), 1)
        return int(lights[0].states[0]) if lights and state else UNKNOWN

    # -- the loop -------------------------------------------------------------------------------
