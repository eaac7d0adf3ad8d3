"""Who moves the ego: the service's plan, the blind check driver, the fallback."""

from __future__ import annotations

import math
import re
import sys
import time
from typing import Any

import numpy as np

from clients.closed_loop.config import BLIND_SPEED, DT, FALLBACK_DECEL
from clients.closed_loop.route import yaw_to_compass
from riskmap.types import NDArrayF64


class _DriverMixin:
    """Control of :class:`clients.closed_loop.episode._Episode`."""

    def _command(self, row: NDArrayF64) -> None:
        """Put the ego at trajectory row [t, x, y, yaw, v, a] (box centre) for the next step."""
        ls, ego = self.ls, self.ego
        _, x, y, yaw, v, _ = (float(c) for c in row)
        half = 0.5 * float(self.ego_size[0])
        fx, fy = x + half * math.cos(yaw), y + half * math.sin(yaw)
        angle = yaw_to_compass(yaw)
        try:
            ls.vehicle.moveToXY(ego, "", -1, fx, fy, angle=angle, keepRoute=3)
        except ls.TraCIException:
            self.result.move_errors += 1
            ls.vehicle.moveToXY(ego, "", -1, fx, fy, angle=angle, keepRoute=2)
        ls.vehicle.setSpeed(ego, max(v, 0.0))
        self.commanded = np.array([x, y, yaw, v * math.cos(yaw), v * math.sin(yaw)])
        self.commanded_speed = max(v, 0.0)

    def _next_row(self, client: Any, step: int, timing: dict[str, list[float]]) -> NDArrayF64:
        """Plan (or fall back) and return the trajectory row to execute next."""
        from clients.results import PlanClientError

        t0 = time.perf_counter()
        doc = self.request(step)
        t1 = time.perf_counter()
        timing["build"].append((t1 - t0) * 1e3)
        statuses = self.result.statuses
        try:
            res = client.plan(doc)
        except PlanClientError as exc:
            self.result.plan_errors += 1
            statuses["error"] = statuses.get("error", 0) + 1
            if self.verbose:
                print(f"  seed {self.cfg.seed} step {step}: plan failed: {exc}", file=sys.stderr)
            return self._fallback_row()
        timing["latency"].append((time.perf_counter() - t1) * 1e3)
        total = res.timing_ms.get("total")
        if total is not None:
            timing["server"].append(float(total))
        statuses[res.status] = statuses.get(res.status, 0) + 1
        if res.status == "fallback":
            for w in res.warnings or ["(no warning)"]:
                key = re.sub(r"[0-9]+(\.[0-9]+)?", "#", str(w))[:160]
                self.result.fallback_reasons[key] = self.result.fallback_reasons.get(key, 0) + 1
        self.plan = np.asarray(res.trajectory, dtype=np.float64)
        self.plan_age = 0
        return self.plan[0]

    def _blind_row(self) -> NDArrayF64:
        """The "blind" driver: BLIND_SPEED m/s along the lane chain, whatever is in the way."""
        s = self.s_near + BLIND_SPEED * DT
        a, b = self.chain.points_at(np.array([s, s + 0.5]))
        yaw = math.atan2(b[1] - a[1], b[0] - a[0])
        return np.array([DT, a[0], a[1], yaw, BLIND_SPEED, 0.0])

    def _fallback_row(self) -> NDArrayF64:
        """The previous plan one step further, or a 3 m/s^2 stop along the heading."""
        if self.plan is not None and self.plan_age + 1 < self.plan.shape[0]:
            self.plan_age += 1
            return self.plan[self.plan_age]
        x, y, yaw, vx, vy = self.ego_hist[-1]
        v0 = float(np.hypot(vx, vy))
        v1 = max(v0 - FALLBACK_DECEL * DT, 0.0)
        ds = 0.5 * (v0 + v1) * DT
        return np.array([DT, x + ds * np.cos(yaw), y + ds * np.sin(yaw), yaw, v1, -FALLBACK_DECEL])

    # -- checks -------------------------------------------------------------------------------
