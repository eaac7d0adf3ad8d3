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
from clients.closed_loop.config import DT, EpisodeConfig, EpisodeResult, EpisodeSetupError
from clients.closed_loop.drivers import _DriverMixin
from clients.closed_loop.request import _RequestMixin
from clients.closed_loop.route import _polygon_box
from clients.closed_loop.world import _WorldMixin
from riskmap.scene import SceneError
from riskmap.sim._tools import SimError
from riskmap.types import NDArrayF64


# ---------------------------------------------------------------------------------------------
# One episode (runs inside its own process)
# ---------------------------------------------------------------------------------------------
def _percentile(values: Sequence[float], q: float) -> float | None:
    return float(np.percentile(np.asarray(values, dtype=np.float64), q)) if values else None


def _jerk_stats(speed: NDArrayF64, dt: float = DT) -> tuple[float, float, float]:
    """(mean, p95, max) |jerk| m/s^3 of a speed series (T,) m/s sampled every ``dt`` s."""
    if speed.size < 3:
        return 0.0, 0.0, 0.0
    jerk = np.abs(np.diff(speed, n=2)) / dt**2
    return float(jerk.mean()), float(np.percentile(jerk, 95)), float(jerk.max())


class _Episode(_WorldMixin, _RequestMixin, _DriverMixin, _CheckMixin):
    """Set-up, loop and checks of one episode (libsumo: one per process)."""

    def __init__(self, cfg: EpisodeConfig, workdir: Path) -> None:
        self.cfg = cfg
        self.work = workdir
        self.result = EpisodeResult(seed=cfg.seed, driver=cfg.driver)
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
            self._loop()
        finally:
            if self.started:
                self.ls.close()
        self.result.wall_s = time.perf_counter() - t_start
        return self.result

    def _loop(self) -> None:
        cfg, ls, r = self.cfg, self.ls, self.result
        client = None
        if cfg.driver == "service":
            from clients.client import PlanClient

            client = PlanClient(
                cfg.url,
                encoding=cfg.encoding,  # type: ignore[arg-type]
                timeout=cfg.timeout_s,
                retries=cfg.retries,
                api_key=cfg.api_key,
                seed=cfg.seed,
            )
        timing: dict[str, list[float]] = {"build": [], "latency": [], "server": []}
        t0 = ls.simulation.getTime()
        try:
            for step in range(r.steps_planned):
                before = self.ego_hist[-1].copy()
                if client is not None:
                    self._command(self._next_row(client, step, timing))
                elif cfg.driver == "blind":
                    self._command(self._blind_row())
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
                self.speeds.append(speed)
                r.steps = step + 1
                self._check(ls.simulation.getTime() - t0, before, after)
        finally:
            if client is not None:
                client.close()
        r.ran_all_steps = r.steps == r.steps_planned
        r.progress_m = float(max(self.s_best - self.s_start, 0.0))
        r.progress_before_collision_m = float(max(self.s_clean - self.s_start, 0.0))
        r.route_completion = float(min(r.progress_m / r.goal_m, 1.0))
        r.route_completed = r.route_completion >= 1.0 - 1e-9
        sp = np.asarray(self.speeds)
        r.mean_speed_mps = float(sp.mean())
        r.mean_abs_jerk, r.p95_abs_jerk, r.max_abs_jerk = _jerk_stats(sp)
        if client is not None:
            r.latencies_ms = [round(v, 3) for v in timing["latency"]]
            r.latency_ms_p50 = _percentile(timing["latency"], 50)
            r.latency_ms_p99 = _percentile(timing["latency"], 99)
            r.server_ms_p50 = _percentile(timing["server"], 50)
            r.request_build_ms_p50 = _percentile(timing["build"], 50)


def run_episode(cfg: EpisodeConfig, verbose: bool = False) -> dict[str, Any]:
    """Run one episode in this process (libsumo: once per process) and return its metrics
    dict (:data:`EPISODE_KEYS`), or ``{"seed", "driver", "error"}`` where it could not start."""
    with tempfile.TemporaryDirectory(prefix=f"sumo-loop-{cfg.seed}-") as tmp:
        work = Path(cfg.workdir) / f"seed-{cfg.seed:05d}" if cfg.workdir else Path(tmp)
        work.mkdir(parents=True, exist_ok=True)
        try:
            return _Episode(cfg, work).run(verbose).as_dict()
        except (SimError, SceneError, EpisodeSetupError) as exc:
            return {"seed": cfg.seed, "driver": cfg.driver, "error": f"{type(exc).__name__}: {exc}"}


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
                    "driver": configs[i].driver,
                    "error": f"{type(exc).__name__}: {exc}",
                }
            out[i] = res
            if progress is not None:
                progress(res)
    return [out[i] for i in range(len(configs))]
