"""Drawing each failed episode's failure: the moment before it, as the planner saw it.

With ``draw_failures`` set, every step of the service driver keeps a :class:`Snapshot` (the
request sent, the plan that answered it, the ego's true box) of the last ``KEEP`` steps; SUMO's
and the blind driver send no requests, and their failures are drawn at the moment itself (one
request built for the drawing). The first failure of each kind in an episode (``collision``,
``red-light``, ``stuck``) is drawn by :func:`clients.plot.draw_plans` into
``<folder>/<kind>-<seed>-<driver>-<exact|lag>-<failure>.png`` with two panels: the last decision
before the failure (the step whose executed row led into it; for ``stuck`` the step at which the
stretch passed 10 s) and the one a second earlier. The title gives the episode, the time, what
failed (the partner, the stop line and its state) and the command that reruns the episode.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from clients.closed_loop.config import EpisodeConfig
from riskmap.contract import DT
from riskmap.types import NDArrayF64

KEEP = 11  # steps kept: the last one and the one 1 s (10 steps) before it


@dataclass
class Snapshot:
    """One step's decision: ``t`` s into the episode, the request (plan-v1 document), the plan's
    rows (T, 6) or None, the ego's true box [x, y, yaw, length, width]."""

    t: float
    request: dict[str, Any]
    plan: NDArrayF64 | None
    truth: NDArrayF64


def rerun_command(cfg: EpisodeConfig) -> str:
    """The command line that reruns ``cfg``'s episode (the service's URL left out)."""
    parts = ["riskmap-client sumo", f"--kind {cfg.kind}", f"--seeds {cfg.seed}"]
    if cfg.driver != "service":
        parts.append(f"--driver {cfg.driver}")
    parts.append(f"--duration {cfg.duration_s:g}")
    if cfg.speed_from_positions:
        parts.append("--speed-from-positions")
    if cfg.position_noise_m:
        parts.append(f"--position-noise {cfg.position_noise_m:g}")
    if cfg.speed_noise_mps:
        parts.append(f"--speed-noise {cfg.speed_noise_mps:g}")
    return " ".join(parts)


class FailureDrawer:
    """Keeps the last snapshots of one episode and draws its failures (see the module
    docstring); a no-op where ``cfg.draw_failures`` is None."""

    def __init__(self, cfg: EpisodeConfig, world: str) -> None:
        self.cfg, self.world = cfg, world
        self.folder = Path(cfg.draw_failures) if cfg.draw_failures else None
        self.snapshots: deque[Snapshot] = deque(maxlen=KEEP)
        self.drawn: set[str] = set()

    @property
    def active(self) -> bool:
        return self.folder is not None

    def keep(self, snapshot: Snapshot) -> None:
        if self.active:
            self.snapshots.append(snapshot)

    def draw(
        self,
        failure: str,
        t: float,
        what: str,
        highlight: tuple[str, ...] = (),
        present: Callable[[], Snapshot] | None = None,
    ) -> str | None:
        """Draw the first ``failure`` of the episode (at ``t`` s; ``what`` says more); returns
        the PNG's path (None: not drawing or already drawn). Where no snapshot was kept (a
        driver that sends no requests), ``present()`` gives the one drawn: the moment itself."""
        if self.folder is None or failure in self.drawn:
            return None
        from clients.plot import PlanPanel, draw_plans

        if self.snapshots:
            last = self.snapshots[-1]
            earlier = [s for s in self.snapshots if s.t <= last.t - 1.0 + 0.5 * DT]
            chosen = ([earlier[-1]] if earlier else []) + [last]
        elif present is not None:
            chosen = [present()]
        else:
            return None
        self.drawn.add(failure)
        panels = [
            PlanPanel(
                s.request,
                s.plan,
                f"t = {s.t:.1f} s: the request sent and its plan"
                if s.plan is not None
                else f"t = {s.t:.1f} s: the scene (this driver sends no requests)",
                highlight,
                s.truth if self.cfg.lagged else None,
            )
            for s in chosen
        ]
        c = self.cfg
        lag = "lag" if c.lagged else "exact"
        name = f"{c.kind}-{c.seed:05d}-{c.driver}-{lag}-{failure}.png"
        title = (
            f"{self.world} seed {c.seed}, driver {c.driver} ({lag}): {failure} at t = {t:.1f} s"
            f" - {what}\n{rerun_command(c)}"
        )
        path = draw_plans(panels, self.folder / name, title=title)
        return str(path)


def ego_box(state: NDArrayF64, size: NDArrayF64) -> NDArrayF64:
    """[x, y, yaw, length, width] of box state ``state`` (5,) and ``size`` [length, width]."""
    return np.array([*state[:3], *size], dtype=np.float64)
