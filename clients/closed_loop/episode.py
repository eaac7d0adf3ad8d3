"""One episode (in its own process) and many (a process pool)."""

from __future__ import annotations

import multiprocessing as mp
import tempfile
import time
from collections.abc import Callable, Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from pathlib import Path
from typing import Any

import numpy as np

from clients.closed_loop.checks import _CheckMixin
from clients.closed_loop.config import (
    DT,
    STUCK_S,
    EpisodeConfig,
    EpisodeResult,
    EpisodeSetupError,
)
from clients.closed_loop.drivers import Driver, command, make_driver
from clients.closed_loop.estimation import EgoEstimator, Estimation
from clients.closed_loop.failures import FailureDrawer, Snapshot, ego_box
from clients.closed_loop.report import jerk_stats
from clients.closed_loop.request import _RequestMixin
from clients.closed_loop.route import _polygon_box
from clients.closed_loop.world import _WorldMixin
from riskmap.scene import SceneError
from riskmap.sim._tools import SimError


# ---------------------------------------------------------------------------------------------
# One episode (runs inside its own process)
# ---------------------------------------------------------------------------------------------
class _Episode(_WorldMixin, _RequestMixin, _CheckMixin):
    """Set-up, loop and checks of one episode (libsumo: one per process)."""

    def __init__(self, cfg: EpisodeConfig, workdir: Path) -> None:
        self.cfg = cfg
        self.work = workdir
        self.result = EpisodeResult(
            seed=cfg.seed, driver=cfg.driver, kind=cfg.kind, estimation=cfg.estimation
        )
        self.result.steps_planned = round(cfg.duration_s / DT)

    def run(self, verbose: bool = False) -> EpisodeResult:
        self.verbose = verbose
        t_start = time.perf_counter()
        self.started = False
        try:
            self._setup()
            self.result.setup_s = time.perf_counter() - t_start
            self.pairs: set[tuple[str, str]] = set()
            self.parked_obs = [(ob.id, _polygon_box(ob.polygon)) for ob in self.parked_boxes]
            self.estimator = EgoEstimator(
                Estimation(
                    self.cfg.speed_from_positions,
                    self.cfg.position_noise_m,
                    self.cfg.speed_noise_mps,
                ),
                self.cfg.seed,
                self.ego_hist,
            )
            self.stuck_run = 0.0
            self.failures = FailureDrawer(self.cfg, self.result.world)
            self._loop(make_driver(self.cfg, verbose))
        finally:
            if self.started:
                self.ls.close()
        self.result.wall_s = time.perf_counter() - t_start
        return self.result

    def _loop(self, driver: Driver) -> None:
        """Every 0.1 s: the driver's row (or SUMO's own driving), one SUMO step, the checks."""
        ls, r = self.ls, self.result
        t0 = ls.simulation.getTime()
        try:
            for step in range(r.steps_planned):
                t = ls.simulation.getTime() - t0
                before = self.ego_hist[-1].copy()
                order = driver.row(self, step)
                if order is not None:
                    self.commanded, self.commanded_speed = command(self, order)
                if self.failures.active:
                    self._snapshot(t, driver, step)
                ls.simulationStep()
                self._record()
                now = self._ego_now()
                if now is None:
                    r.ego_arrived = self.ego in ls.simulation.getArrivedIDList()
                    r.ego_lost = not r.ego_arrived
                    break
                after, speed = now
                self.ego_hist = np.concatenate([self.ego_hist[1:], after[None]])
                self.ego_valid = np.concatenate([self.ego_valid[1:], [True]])
                self.estimator.push(after)
                self.speeds.append(speed)
                r.steps = step + 1
                t_after = ls.simulation.getTime() - t0
                events = self._check(t_after, before, after)
                if self._standstill(t_after, after, speed):
                    events.append(("stuck", f"{STUCK_S:.0f} s at standstill, path free", ()))
                for failure, what, ids in events:
                    path = self.failures.draw(failure, t_after, what, ids)
                    if path:
                        r.failure_drawings.append(path)
        finally:
            driver.finish(self)
        self._end_stretch()
        r.ran_all_steps = r.steps == r.steps_planned
        r.progress_m = float(max(self.s_best - self.s_start, 0.0))
        r.progress_before_collision_m = float(max(self.s_clean - self.s_start, 0.0))
        r.route_completion = float(min(r.progress_m / r.goal_m, 1.0))
        r.route_completed = r.route_completion >= 1.0 - 1e-9
        sp = np.asarray(self.speeds)
        r.mean_speed_mps = float(sp.mean())
        r.mean_abs_jerk, r.p95_abs_jerk, r.max_abs_jerk = jerk_stats(sp)

    def _snapshot(self, t: float, driver: Driver, step: int) -> None:
        """Keep this step's decision for the failure drawings (a request is built for drivers
        that do not plan)."""
        request = driver.request if driver.request is not None else self.request(step)
        plan = driver.plan if driver.request is not None else None
        self.failures.keep(Snapshot(t, request, plan, ego_box(self.ego_hist[-1], self.ego_size)))


def run_episode(cfg: EpisodeConfig, verbose: bool = False) -> dict[str, Any]:
    """Run one episode in this process (libsumo: once per process) and return its metrics
    dict (:data:`EPISODE_KEYS`), or ``{"seed", "driver", "error"}`` where it could not start."""
    with tempfile.TemporaryDirectory(prefix=f"sumo-loop-{cfg.seed}-") as tmp:
        work = Path(cfg.workdir) / f"seed-{cfg.seed:05d}" if cfg.workdir else Path(tmp)
        work.mkdir(parents=True, exist_ok=True)
        try:
            return _Episode(cfg, work).run(verbose).as_dict()
        except (SimError, SceneError, EpisodeSetupError) as exc:
            return {
                "seed": cfg.seed,
                "kind": cfg.kind,
                "driver": cfg.driver,
                "error": f"{type(exc).__name__}: {exc}",
            }


def run_episodes(
    configs: Sequence[EpisodeConfig],
    processes: int = 1,
    progress: Callable[[dict[str, Any]], None] | None = None,
    verbose: bool = False,
) -> list[dict[str, Any]]:
    """Run episodes, each in a fresh spawned process (``processes`` at once); results in the
    order of ``configs``. ``progress`` is called with each result as it arrives."""
    if not configs:
        return []
    ctx = mp.get_context("spawn")
    out: dict[int, dict[str, Any]] = {}
    with ProcessPoolExecutor(
        max_workers=max(1, processes), mp_context=ctx, max_tasks_per_child=1
    ) as pool:
        futures = {pool.submit(run_episode, c, verbose): i for i, c in enumerate(configs)}
        for fut in as_completed(list(futures)):
            i = futures[fut]
            try:
                res = fut.result()
            except Exception as exc:  # a crashed worker: report it, keep the others
                res = {
                    "seed": configs[i].seed,
                    "kind": configs[i].kind,
                    "driver": configs[i].driver,
                    "error": f"{type(exc).__name__}: {exc}",
                }
            out[i] = res
            if progress is not None:
                progress(res)
    return [out[i] for i in range(len(configs))]
