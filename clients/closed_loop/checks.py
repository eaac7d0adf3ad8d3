"""The checks after each step: collisions, stop-line crossings, progress, standstill.

**Standstill with a free path** (``standstill_free_s``, ``stuck_longest_s``, ``stuck``): a step
counts when, after it, the ego is slower than ``STANDSTILL_MPS`` (0.2 m/s) and its path is
free (:meth:`_CheckMixin._path_free`):

1. the ego is on its route (within ``ON_ROUTE_M`` of the lane chain, or ``IN_LANE_M`` of the
   centreline of any lane of the route's edges) and the route goes on at least 5 m past its
   front bumper;
2. the next signalised stop line on the route within ``FREE_LIGHT_M`` (50 m) ahead of the front
   bumper, if any, does not show red or yellow for the ego's movement (now);
3. the corridor along the lane chain from the front bumper ``FREE_AHEAD_M`` (25 m) on, as wide
   as the ego plus ``FREE_MARGIN_M`` (0.5 m) each side, holds no box: no vehicle, cyclist or
   person (their boxes now and at constant velocity 1, 2 and 3 s on; those behind the ego in
   its lane left out, the ego blocks them) and no parked car.

A stretch is a run of such steps; ``stuck`` is a stretch longer than ``STUCK_S`` (10 s). Waiting
for a gap in oncoming traffic, for a pedestrian on a crossing or behind a queue keeps the path
blocked (the conflicting agent is in or heading into the corridor); a planner that stands on an
empty road under a green light does not.
"""

from __future__ import annotations

from types import SimpleNamespace
from typing import Any

import numpy as np

from clients.closed_loop.config import (
    BOX_CHECK_M,
    FREE_AHEAD_M,
    FREE_LIGHT_M,
    FREE_MARGIN_M,
    FREE_PREDICT_S,
    IN_LANE_M,
    ON_ROUTE_M,
    STANDSTILL_MPS,
    STUCK_S,
)
from clients.closed_loop.route import edge_of, segment_crossings
from riskmap.contract import DT
from riskmap.metrics import box_gap, boxes_overlap
from riskmap.sim.conversion import LIGHT_LUT, RED, UNKNOWN, YELLOW
from riskmap.sim.netmap import NetMap, SignalGroup
from riskmap.sim.simulate import lane_lights
from riskmap.types import NDArrayF64

STUCK_STEPS = round(STUCK_S / DT)  # steps of a stretch that is not yet "stuck"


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

    def _check(
        self, t: float, before: NDArrayF64, after: NDArrayF64
    ) -> list[tuple[str, str, tuple[str, ...]]]:
        """Collisions, light crossings and progress of the step that ended at ``t`` s; returns
        the failures of this step as ``(failure, what, ids involved)``."""
        r, ls, tr = self.result, self.ls, self.tracker
        events: list[tuple[str, str, tuple[str, ...]]] = []
        partners_before = len(r.collision_partners)
        hit = False
        # the boxes of everything near (agents within BOX_CHECK_M, parked cars), map frame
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
        for c in ls.simulation.getCollisions():
            if self.ego in (c.collider, c.victim):
                other = c.victim if c.collider == self.ego else c.collider
                pair = (c.collider, c.victim)
                if pair not in self.pairs:
                    self.pairs.add(pair)
                    r.collisions_sumo += 1
                    # SUMO's lane model reports contact the boxes may not have: say how far
                    # apart they were (None: the other is not near, or not known)
                    gap = None
                    if other in names:
                        gap = round(float(box_gap(ego_box, all_boxes[names.index(other)])), 2)
                    r.collision_events.append([round(t, 3), c.collider, c.victim, c.type, gap])
                    if other not in r.collision_partners:
                        r.collision_partners.append(other)
                hit = True
        # box overlap against everything near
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
            new = tuple(r.collision_partners[partners_before:]) or tuple(r.collision_partners)
            events.append(("collision", f"with {', '.join(new) or '?'}", new))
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
                speed = round(float(np.hypot(after[3], after[4])), 2)
                r.light_events.append([round(t, 3), self.signals[int(g)].lane_id, name, speed])
                if code == RED:
                    r.red_light_violations += 1
                    lane = self.signals[int(g)].lane_id
                    what = f"crossed the red stop line of {lane} at {speed:.1f} m/s"
                    events.append(("red-light", what, ()))
                elif code == YELLOW:
                    r.yellow_crossings += 1

        # progress along the chain
        if not ls.vehicle.getLaneID(self.ego):
            r.off_road_steps += 1
        s, dist = self.chain.locate(after[:2], self.s_near)
        # on the route: near the lane chain, or in any lane of the route's edges (a straight
        # route on a four-lane road is driven in another lane than the chain's, 6.5 m over)
        self.off_route = dist > ON_ROUTE_M and self.route_lanes.distance(after[:2]) > IN_LANE_M
        if not self.off_route:
            self.s_near = s
            self.s_best = max(self.s_best, s)
            if not r.collision:
                self.s_clean = self.s_best
        else:
            r.off_route_steps += 1
        return events

    def _movement_state(self, g: SignalGroup, now: bool = False) -> int:
        """LIGHT_STATES code, when the step began (``now``: after it), of the link the ego
        takes from lane ``g``."""
        state = (self.tls_state if now else self.prev_tls_state).get(g.tls_id, "")
        edge = edge_of(g.lane_id)
        nxt = None
        if edge in self.route_edges:
            i = self.route_edges.index(edge)
            nxt = self.route_edges[i + 1] if i + 1 < len(self.route_edges) else None
        links = self.controlled_links.get(g.tls_id, [])
        codes = [
            int(LIGHT_LUT[ord(state[i])])
            for i, lk in enumerate(links)
            if i < len(state)
            and any(a == g.lane_id and nxt is not None and edge_of(b) == nxt for a, b, _ in lk)
        ]
        if codes:
            return max(codes)  # one movement; its links share a state
        lights, _ = lane_lights(NetMap(signals=[g]), SimpleNamespace(lights={g.tls_id: [state]}), 1)
        return int(lights[0].states[0]) if lights and state else UNKNOWN

    # -- the loop -------------------------------------------------------------------------------

    # -- standstill with a free path ---------------------------------------------------------
    def _path_free(self, after: NDArrayF64) -> bool:
        """Whether the ego at box state ``after`` has a free path (see the module docstring)."""
        if self.off_route:
            return False
        length, width = float(self.ego_size[0]), float(self.ego_size[1])
        s_front = self.s_near + 0.5 * length
        s_end = min(s_front + FREE_AHEAD_M, self.chain.length)
        if s_end - s_front < 5.0:
            return False
        if self._light_ahead_stops(s_front):
            return False
        corridor = corridor_boxes(self.chain, s_front, s_end, width + 2.0 * FREE_MARGIN_M)
        tr = self.tracker
        present = tr.present()
        ego_slot = tr.slot.get(self.ego)
        present = present[present != ego_slot] if ego_slot is not None else present
        reach = FREE_AHEAD_M + 45.0
        present = present[np.linalg.norm(tr.front[present, -1] - after[:2], axis=1) <= reach]
        obstacles = [ob[1] for ob in self.parked_obs]
        if present.size:
            st, _ = tr.boxes(present, 1)
            st = st[:, 0]  # (M, 5) [x, y, yaw, vx, vy]
            heading = np.array([np.cos(after[2]), np.sin(after[2])])
            rel = st[:, :2] - after[:2]
            lon = rel @ heading
            lat = np.abs(rel[:, 0] * heading[1] - rel[:, 1] * heading[0])
            ahead = ~((lon < 0.0) & (lat < 0.5 * width + 1.0))  # behind in its lane: not a block
            st, size = st[ahead], tr.size[present[ahead]]
            times = np.asarray(FREE_PREDICT_S)  # (T,)
            xy = st[:, None, :2] + st[:, None, 3:5] * times[None, :, None]  # (M, T, 2)
            boxes = np.concatenate(
                [
                    xy,
                    np.broadcast_to(st[:, None, 2:3], (*xy.shape[:2], 1)),
                    np.broadcast_to(size[:, None, :], (*xy.shape[:2], 2)),
                ],
                axis=-1,
            ).reshape(-1, 5)
            obstacles.extend(boxes)
        if not obstacles:
            return True
        over = boxes_overlap(np.asarray(obstacles)[:, None, :], corridor[None, :, :])
        return not bool(over.any())

    def _light_ahead_stops(self, s_front: float) -> bool:
        """Whether the next signalised stop line on the route within FREE_LIGHT_M of the front
        bumper (station ``s_front`` m) shows red or yellow now: the one of the ego's own lane
        where SUMO has it on a signalised lane, else any of the next signalised route edge's
        lanes (the ego may be in any of them)."""
        lane = self.ls.vehicle.getLaneID(self.ego)
        own = self.signal_of_lane.get(lane)
        end = self.edge_end.get(edge_of(lane)) if own is not None else None
        if own is not None and end is not None and end - s_front <= FREE_LIGHT_M:
            return self._movement_state(own, now=True) in (RED, YELLOW)
        for edge, groups in self.route_signals:
            end = self.edge_end.get(edge)
            if end is None or end <= s_front - 1.0:
                continue
            if end > s_front + FREE_LIGHT_M:
                return False
            return any(self._movement_state(g, now=True) in (RED, YELLOW) for g in groups)
        return False

    def _standstill(self, t: float, after: NDArrayF64, speed: float) -> bool:
        """Account the step that ended at ``t`` s; True when a stretch at standstill with a free
        path has just grown past STUCK_S."""
        r = self.result
        if speed < STANDSTILL_MPS and self._path_free(after):
            if self.stuck_steps == 0:
                self.stuck_start = (round(t - DT, 3), float(after[0]), float(after[1]))
            self.stuck_steps += 1
            run = self.stuck_steps * DT
            r.standstill_free_s = round(r.standstill_free_s + DT, 3)
            r.stuck_longest_s = round(max(r.stuck_longest_s, run), 3)
            crossed = self.stuck_steps == STUCK_STEPS + 1
            r.stuck = r.stuck or crossed
            return crossed
        self._end_stretch()
        return False

    def _end_stretch(self) -> None:
        """Close the current stretch (an event where it was longer than STUCK_S)."""
        if self.stuck_steps > STUCK_STEPS:
            t0, x, y = self.stuck_start
            run = round(self.stuck_steps * DT, 3)
            self.result.stuck_events.append([t0, run, round(x, 2), round(y, 2)])
        self.stuck_steps = 0


def corridor_boxes(chain: Any, s0: float, s1: float, width: float, step: float = 2.5):
    """The lane chain between stations ``s0`` and ``s1`` (m) as boxes (C, 5) ``[x, y, yaw,
    length, width]``, one per ``step`` m piece (a little longer, so that pieces overlap)."""
    st = np.append(np.arange(s0, s1, step), s1)
    pts = chain.points_at(st)  # (C + 1, 2)
    d = np.diff(pts, axis=0)
    seg = np.linalg.norm(d, axis=1)
    keep = seg > 1e-6
    mid = 0.5 * (pts[1:] + pts[:-1])[keep]
    yaw = np.arctan2(d[keep, 1], d[keep, 0])
    return np.column_stack([mid, yaw, seg[keep] + 0.3, np.full(mid.shape[0], width)])
