"""Closed-loop driving in SUMO through the planning service (``riskmap-client sumo``).

Each **episode** is one seeded SUMO world: a network (:func:`riskmap.sim.make_network`, the
same generator as the training data), random traffic (:func:`riskmap.sim.traffic.make_trips`)
with parked cars (:func:`riskmap.sim.traffic.choose_parking`), run by libsumo with the options
of :mod:`riskmap.sim.simulate` (plus ``--collision.mingap-factor 0``, so that SUMO reports
physical contact only, not a gap under ``minGap``). libsumo holds one simulation per process:
every episode runs in its own spawned process.

Seeds: the network seed of an episode is a **test-split seed** (``s % 10 == 9``, see
:func:`riskmap.dataset.sumo_split`): :func:`episode_seeds` ``(first, n)`` lists the first ``n``
of them at or above ``first`` (9, 19, 29, ... from 0). The training data used networks 0-35 and
trained on the ``s % 10 < 8`` ones, so no episode drives on a network the model was trained
on; 9, 19 and 29 are the dataset's test networks, 39 and above were never generated.

An episode, every 0.1 s of simulated time (synchronous: the simulation waits for the plan):

1. **Warm-up**: ``warmup_s`` (60 s) of SUMO traffic; the last 4 s are recorded.
2. **Ego**: among the passenger cars (``car_*`` vTypes) on a normal lane with 1.5 s of history
   whose next traffic light (``vehicle.getNextTLS``) is 20-150 m ahead and whose route goes on
   at least 60 m past it, one is drawn with ``numpy.random.default_rng([seed, 0x65676F])``
   (those with a route long enough not to end within the episode first). The same ego is taken
   by every driver (the simulation is deterministic up to here).
3. **Route**: the lane chain of the ego's remaining route edges (:func:`lane_chain`: through
   junction-internal lanes, on each edge the lane that leads furthest along the route); the
   goal is 25 m past the stop line of the first signalised junction on it.
4. **Request** (driver ``service``): a rolling Scene of the last 16 frames of every vehicle
   and person (box centres from SUMO's front bumper back along the front's own path and its
   compass angle, as :mod:`riskmap.sim.simulate` converts them; velocity = SUMO's speed along
   the box heading; no smoothing, which would need the future), the map from
   :func:`riskmap.sim.netmap.read_net_map` (lanes, crosswalks, stop lines with this step's light
   states as :mod:`riskmap.sim.simulate` assigns them per lane, parked cars as static
   obstacles), and :func:`riskmap.extract.extract_request` builds the plan-v1 request from it at
   the last frame (agents, lanes, crosswalks and lights within ``radius_m``, 60 m). The ego's
   future frames of that Scene are points along the lane chain ahead (10 m/s or faster), so
   the route lines that ``extract_request`` chooses follow the navigation route, as they follow
   the logged future of a recorded scene.
5. **Control**: the plan's state at t = 0.1 s becomes the ego's pose: SUMO's front bumper
   ``centre + length/2 (cos yaw, sin yaw)`` and compass angle ``90 - degrees(yaw)`` through
   ``vehicle.moveToXY(keepRoute=3)`` (exact position, mapped onto the route's edges) and
   ``vehicle.setSpeed(v)``, with ``setSpeedMode(0)`` and ``setLaneChangeMode(0)``: SUMO's car
   following and lane changing never move it. A failed plan (after the client's retries)
   follows the previous plan one step further, or brakes at 3 m/s^2 without one.
6. **Checks** after each step (the same for every driver): SUMO's collisions involving the ego
   (``simulation.getCollisions``), a box-overlap test (:func:`riskmap.metrics.boxes_overlap`)
   of the ego box against every vehicle, person and parked car within 20 m; a stop-line
   crossing of the ego's front-bumper centre (the segment it moved along this step against each
   signalled lane's stop line, forwards only) while the light of the movement it makes (the
   link from that lane to the ego's next route edge; the lane's own state where the ego left
   its route) was red when the step began (a red-light violation; yellow is counted apart);
   progress along the lane chain.

Driver ``sumo`` runs the same episode with SUMO's own driver (the ego is not controlled): the
reference for progress. Driver ``blind`` checks the checks: the ego follows its lane chain at a
constant 8 m/s through lights and traffic (it should show red-light violations and collisions).

Episode metrics (:data:`EPISODE_KEYS`; metres, seconds, m/s, m/s^3, ms): see
:class:`EpisodeResult`. :func:`summarize` aggregates episodes, :func:`progress_ratio` compares
progress with SUMO's driver on the same seeds.

Command line (``riskmap-client sumo ...`` or ``python -m clients.sumo_loop ...``)::

    riskmap-client sumo --url http://127.0.0.1:8000 --episodes 5 --seed 0 --duration 20 \
        --samples 100 [--reference] [--json OUT]
    riskmap-client sumo --driver sumo --episodes 5        # SUMO's own driver, no service

Exit status: 0 done; 1 the service could not be reached (or every episode failed); 2 a usage
error.

Private helpers of other modules used here (imported, not copied): ``riskmap.extract._concat``,
``_project``, ``_slice`` (polylines), ``riskmap.sim.simulate._sumo_args`` (SUMO's options),
``_lights`` (per-lane light states), ``_obstacles`` (parked-car boxes), ``_LIGHT_LUT``. The
parked cars are inserted with the same four libsumo calls as ``simulate._run_sumo`` (inline
there, so repeated here).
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
from clients.closed_loop.episode import run_episode, run_episodes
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
    "run",
    "run_episode",
    "run_episodes",
    "segment_crossings",
    "summarize",
    "table_row",
    "yaw_to_compass",
]
