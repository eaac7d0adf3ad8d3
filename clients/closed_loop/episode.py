"""One episode (in its own process) and many (a process pool)."""

from __future__ import annotations

import multiprocessing as mp
import tempfile
import time
from collections.abc import Callable, Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import replace
from functools import partial
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from clients.closed_loop.checks import _CheckMixin
from clients.closed_loop.config import (
    STUCK_S,
    EpisodeConfig,
    EpisodeResult,
    EpisodeSetupError,
)
from clients.closed_loop.drivers import Driver, command, make_driver
from clients.closed_loop.estimation import EgoEstimator, Estimation
from clients.closed_loop.failures import FailureDrawer, Snapshot, ego_box, rerun_command
from clients.closed_loop.report import jerk_stats
from clients.closed_loop.request import _RequestMixin
from clients.closed_loop.route import polygon_box
from clients.closed_loop.world import _WorldMixin
from riskmap.contract import DT
from riskmap.scene import SceneError
from riskmap.sim._tools import SimError
from riskmap.types import NDArrayF64

if TYPE_CHECKING:
    from clients.closed_loop.recording import EpisodeRecorder


# ---------------------------------------------------------------------------------------------
# One episode (runs inside its own process)
# ---------------------------------------------------------------------------------------------
class _Episode(_WorldMixin, _RequestMixin, _CheckMixin):
    """Set-up, loop and checks of one episode (libsumo: one per process)."""

    def __init__(self, cfg: EpisodeConfig, workdir: Path, cache: Path | None = None) -> None:
        """``workdir``: this run's scratch folder; ``cache``: where worlds are kept and shared
        between episodes (None: built in ``workdir``)."""
        self.cfg = cfg
        self.work = workdir
        self.cache = cache
        self.result = EpisodeResult(
            seed=cfg.seed, driver=cfg.driver, kind=cfg.kind, estimation=cfg.estimation
        )
        self.result.steps_planned = round(cfg.duration_s / DT)

    def run(self, verbose: bool = False) -> EpisodeResult:
        self.verbose = verbose
        t_start = time.perf_counter()
        self.started = False
        self.recorder: EpisodeRecorder | None = None
        try:
            self._setup()
            self.result.setup_s = time.perf_counter() - t_start
            self.pairs: set[tuple[str, str]] = set()
            self.parked_obs = [(ob.id, polygon_box(ob.polygon)) for ob in self.parked_boxes]
            self._start_estimator()
            self.stuck_steps = 0
            self.failures = FailureDrawer(self.cfg, self.result.world)
            self.recorder = self._open_recorder()
            self._loop(make_driver(self.cfg, verbose))
        finally:
            try:
                self._close_recorder()
            finally:
                if self.started:
                    self.ls.close()
        self.result.wall_s = time.perf_counter() - t_start
        return self.result

    def _loop(self, driver: Driver) -> None:
        """Every 0.1 s: the driver's row (or SUMO's own driving), one SUMO step, the checks."""
        ls, r = self.ls, self.result
        t0 = self.t0 = ls.simulation.getTime()
        try:
            for step in range(r.steps_planned):
                t = ls.simulation.getTime() - t0
                before = self.ego_hist[-1].copy()
                order = driver.row(self, step)
                if order is not None:
                    self.commanded, self.commanded_speed = command(self, order)
                if self.recorder is not None:
                    self.recorder.step(t, step, driver, self)
                if self.failures.active and driver.request is not None:
                    plan = driver.plan if driver.plan is not None else np.zeros((0, 6))
                    truth = ego_box(before, self.ego_size)
                    self.failures.keep(Snapshot(t, driver.request, plan, truth))
                ls.simulationStep()
                self._record()
                now = self._ego_now()
                if now is None:
                    r.ego_arrived = self.ego in ls.simulation.getArrivedIDList()
                    r.ego_lost = not r.ego_arrived
                    break
                after, speed = now
                self._advance(after)
                self.speeds.append(speed)
                r.steps = step + 1
                t_after = ls.simulation.getTime() - t0
                events = self._check(t_after, before, after)
                if self._standstill(t_after, after, speed):
                    events.append(("stuck", f"{STUCK_S:.0f} s at standstill, path free", ()))
                present = partial(self._now, step)
                for failure, what, ids in events:
                    path = self.failures.draw(failure, t_after, what, ids, present)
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

    def _open_recorder(self) -> EpisodeRecorder | None:
        """The episode's recorder (``cfg.record`` / ``cfg.live``; None: not recording)."""
        cfg, r = self.cfg, self.result
        if not cfg.recording:
            return None
        from clients.closed_loop.recording import EpisodeRecorder

        meta = {
            "kind": cfg.kind,
            "seed": cfg.seed,
            "driver": cfg.driver,
            "world": r.world,
            "ego_id": r.ego_id,
            "estimation": "lag" if cfg.lagged else "exact",
            **cfg.estimation,
            "duration_s": cfg.duration_s,
            "sim_time_at_t0_s": self.ls.simulation.getTime(),
            "url": cfg.url if cfg.driver == "service" else "",
            "rerun": rerun_command(cfg),
        }
        return EpisodeRecorder(cfg, meta)

    def _close_recorder(self) -> None:
        """Finish the recording (if any) and note it in the result."""
        rec, r = self.recorder, self.result
        if rec is None:
            return
        rec.close()
        r.recorded_cycles = rec.cycles
        r.record_ms_p50 = rec.p50_ms()
        if rec.path is not None:
            r.recording = str(rec.path)

    def _start_estimator(self) -> None:
        est = Estimation(
            self.cfg.speed_from_positions, self.cfg.position_noise_m, self.cfg.speed_noise_mps
        )
        self.estimator = EgoEstimator(est, self.cfg.seed, self.ego_hist)

    def _advance(self, after: NDArrayF64) -> None:
        """The ego's history (true and reported) moves on by one step to box state ``after``."""
        self.ego_hist = np.concatenate([self.ego_hist[1:], after[None]])
        self.ego_valid = np.concatenate([self.ego_valid[1:], [True]])
        self.estimator.push(after)

    def _now(self, step: int) -> Snapshot:
        """A snapshot of the present (after the step) for drivers that send no requests."""
        t = self.ls.simulation.getTime() - self.t0
        return Snapshot(t, self.request(step + 1), None, ego_box(self.ego_hist[-1], self.ego_size))


def run_episode(cfg: EpisodeConfig, verbose: bool = False) -> dict[str, Any]:
    """Run one episode in this process (libsumo: once per process) and return its metrics
    dict (:data:`EPISODE_KEYS`), or ``{"seed", "driver", "error"}`` where it could not start."""
    with tempfile.TemporaryDirectory(prefix=f"sumo-loop-{cfg.seed}-") as tmp:
        cache = Path(cfg.workdir) if cfg.workdir else None
        if cache is not None:
            cache.mkdir(parents=True, exist_ok=True)
        try:
            return _Episode(cfg, Path(tmp), cache).run(verbose).as_dict()
        except (SimError, SceneError, EpisodeSetupError) as exc:
            return {
                "seed": cfg.seed,
                "kind": cfg.kind,
                "driver": cfg.driver,
                "error": f"{type(exc).__name__}: {exc}",
            }


def request_trace(cfg: EpisodeConfig, steps: int) -> list[dict[str, Any]]:
    """What the planner would be told over the first ``steps`` steps of ``cfg``'s episode, with
    the ego left to SUMO's own driver: per step ``{"request": plan-v1 document, "truth": the
    ego's true box state [x, y, yaw, vx, vy]}`` (the estimation options of ``cfg`` applied).
    No service is needed (a check of the request building, or a request to replay offline);
    one libsumo simulation, so call it in a fresh process (as :func:`run_episodes` does)."""
    out: list[dict[str, Any]] = []
    with tempfile.TemporaryDirectory(prefix=f"sumo-trace-{cfg.seed}-") as tmp:
        cache = Path(cfg.workdir) if cfg.workdir else None
        quiet = replace(cfg, driver="sumo", draw_failures=None, record=None, live=False)
        ep = _Episode(quiet, Path(tmp), cache)
        ep.started = False
        try:
            ep._setup()
            ep._start_estimator()
            for step in range(steps):
                out.append({"request": ep.request(step), "truth": ep.ego_hist[-1].tolist()})
                ep.ls.simulationStep()
                ep._record()
                now = ep._ego_now()
                if now is None:
                    break
                ep._advance(now[0])
        finally:
            if ep.started:
                ep.ls.close()
    return out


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
