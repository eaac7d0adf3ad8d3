"""Closed-loop driving in SUMO through the planning service (``riskmap-client sumo``).

Each **episode** is one seeded SUMO world of a scenario kind (:mod:`riskmap.sim.kinds`: the
training data's generator, 3-lane random and grid networks with a light at every junction of
3+ arms, signalised junctions with dedicated turn lanes, real OSM city networks shipped with
SUMO), random traffic (:func:`riskmap.sim.traffic.make_trips`: cars, trucks, buses, cyclists,
pedestrians) and parked cars (:func:`riskmap.sim.simulate.add_parked`), run by libsumo with the
options of :mod:`riskmap.sim.simulate` (plus ``--collision.mingap-factor 0``: physical contact
only). libsumo holds one simulation per process: every episode runs in its own spawned process.
The modules, in the order an episode uses them:

* :mod:`~clients.closed_loop.config`: constants, :class:`EpisodeConfig`, :class:`EpisodeResult`
  (:data:`EPISODE_KEYS`), the seeds (:func:`episode_seeds`).
* :mod:`~clients.closed_loop.world`: the world (built once per kind and seed where a workdir
  is given), the warm-up, the rolling record (:mod:`~clients.closed_loop.tracker`), the ego and
  its route (:mod:`~clients.closed_loop.routes`: 400-700 m through 1-3 signalised junctions,
  the turn mix set by the episode's ordinal; :mod:`~clients.closed_loop.route`: its lane chain).
* :mod:`~clients.closed_loop.request`: each step's plan-v1 request; the ego rows as
  :mod:`~clients.closed_loop.estimation` reports them (exact, or speed from positions, position
  and speed noise).
* :mod:`~clients.closed_loop.drivers`: the service, SUMO's own driver and two checks of the
  checks (``blind``, ``halt``) behind one protocol; how a plan's row is executed.
* :mod:`~clients.closed_loop.checks`: collisions, red-light violations, progress, standstill
  with a free path; :mod:`~clients.closed_loop.failures` draws each failure;
  :mod:`~clients.closed_loop.recording` records every step for Foxglove (an MCAP file per
  episode and/or the live view, through :class:`clients.recording.Recorder`).
* :mod:`~clients.closed_loop.episode`: the per-step loop, one episode, many (a process pool).
* :mod:`~clients.closed_loop.report` and :mod:`~clients.closed_loop.cli`: the aggregates, the
  table and the command line.

``docs/closed_loop.md`` describes the episodes, the metrics and the report. Command line
(``riskmap-client sumo ...`` or ``python -m clients.sumo_loop ...``)::

    riskmap-client sumo --url http://127.0.0.1:8000 --kind turns --episodes 5 --lag \
        [--reference] [--draw-failures DIR] [--record DIR] [--live] [--json OUT]
    riskmap-client sumo --driver sumo --kind city --episodes 5    # SUMO's own driver

Exit status: 0 done; 1 the service could not be reached (or every episode failed); 2 a usage
error.

Helpers of other modules used here (imported, not copied): ``riskmap.geometry.polyline``'s
``join_polylines``, ``project_points``, ``slice_polyline``; ``riskmap.sim.simulate``'s ``sumo_args``
(SUMO's options), ``lane_lights`` (per-lane light states), ``parked_obstacles`` (parked-car
boxes), ``LIGHT_LUT``.
"""

from __future__ import annotations

from clients.closed_loop.cli import (
    add_arguments,
    add_subparser,
    build_parser,
    check_service,
    configs_from_args,
    machine,
    main,
    run,
)
from clients.closed_loop.config import (
    DEFAULT_URL,
    DRIVERS,
    EPISODE_KEYS,
    EpisodeConfig,
    EpisodeResult,
    EpisodeSetupError,
    episode_seeds,
)
from clients.closed_loop.episode import request_trace, run_episode, run_episodes
from clients.closed_loop.report import (
    TABLE_HEADER,
    episode_line,
    progress_ratio,
    summarize,
    table_row,
)
from clients.closed_loop.route import (
    RouteChain,
    RouteLanes,
    lane_chain,
    segment_crossings,
    yaw_to_compass,
)
from clients.closed_loop.tracker import Tracker

__all__ = [
    "DEFAULT_URL",
    "DRIVERS",
    "EPISODE_KEYS",
    "TABLE_HEADER",
    "EpisodeConfig",
    "EpisodeResult",
    "EpisodeSetupError",
    "RouteChain",
    "RouteLanes",
    "Tracker",
    "add_arguments",
    "add_subparser",
    "build_parser",
    "check_service",
    "configs_from_args",
    "episode_line",
    "episode_seeds",
    "lane_chain",
    "machine",
    "main",
    "progress_ratio",
    "request_trace",
    "run",
    "run_episode",
    "run_episodes",
    "segment_crossings",
    "summarize",
    "table_row",
    "yaw_to_compass",
]
