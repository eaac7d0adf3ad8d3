"""The on-disk training dataset: featurised windows of scenes, sharded ``.npy`` arrays.

A *window* is one planning cycle of one ego in one scene: frame ``k`` of a scene with the ego
valid on the 16 history frames ``k-15 ... k`` and the 30 future frames ``k+1 ... k+30``. Each
window goes through the code the service runs: :func:`riskmap.extract.extract_request` (the
plan-v1 document the vehicle would have sent) -> :meth:`DrivingContext.from_request` ->
:func:`riskmap.features.featurize`; :func:`riskmap.extract.extract_truth` gives the targets.

Layout of a dataset directory::

    manifest.json                      schema version, sources, counts, statistics, ...
    train/<shard>/<key>.npy            one array per key, leading axis = windows of the shard
    train/<shard>/requests.xz.bin      stored plan-v1 requests + truth (a subset of the windows)
    train/<shard>/requests_index.npy   (R, 3) int64 [window, block offset, line in block]
    train/<shard>/requests_blocks.npy  (B + 1,) int64 byte offsets of the xz blocks
    val/...  test/...

A shard holds windows of one source only (one SUMO network, one log) and is named
``<source name>-<chunk:03d>``; shards are listed in the manifest sorted by name, which fixes the
global window order of a split. Inside a shard the windows are permuted by a generator seeded
with the shard name (so a contiguous slice is a random sample of the source, and the bytes do not
depend on the order in which simulations finish); the ``window`` array gives each row's position
in the source's (ego, frame) order. Arrays are saved with :func:`numpy.save` and are memory-mapped
by :class:`DatasetReader` (``np.load(mmap_mode="r")``).

Arrays per window (A = 32 agents, H = 16 history steps, F = 30 future steps, P = 128 polylines,
K = 20 points; all positions/velocities in the ego frame at t = 0: origin at the ego box centre,
+x along its heading; metres, m/s, radians):

======================  ================  ========  ===========================================
key                     shape             dtype     meaning
======================  ================  ========  ===========================================
ego                     (H, 6)            float16   [x, y, cos yaw, sin yaw, vx, vy] history
ego_mask                (H,)              bool      history step valid
agents                  (A, H, 6)         float16   same for the A nearest agents
agents_mask             (A, H)            bool
agent_type              (A,)              int8      ``AGENT_TYPES`` code (0 also for padding)
agent_size              (A, 2)            float16   [length, width] m
agent_index             (A,)              int16     row in the context's agents, -1 padding
map                     (P, K, 2)         float16   polylines, routes first
map_mask                (P,)              bool
map_type                (P,)              int8      ``MAP_TYPES`` code
map_attr                (P, 5)            float16   light one-hot (4) / speed limit / 20 m/s
agent_future            (A, F, 2)         float32   [x, y] of agent row a at t = 0.1 ... 3.0 s
agent_future_mask       (A, F)            bool
ego_future              (F, 5)            float32   [x, y, yaw, vx, vy] at t = 0.1 ... 3.0 s
ego_future_mask         (F,)              bool
source_id               ()                int32     index into ``manifest["sources"]``
frame                   ()                int32     k, the scene frame of t = 0
ego_track               ()                int32     the ego's row in the scene's tracks
window                  ()                int32     position in the source's window order
ego_speed               ()                float32   m/s at t = 0 (``DrivingContext.ego_speed``)
ego_accel               ()                float32   m/s^2 at t = 0 (``DrivingContext.ego_accel``)
num_agents              ()                int16     agents in the context (before the A cap)
red_light_ahead         ()                bool      red/yellow stop line <= 40 m ahead on route[0]
obstacle_near           ()                bool      a static obstacle within 30 m of the ego
lane_change             ()                bool      future leaves route[0] by > 1.75 m laterally
======================  ================  ========  ===========================================

The feature arrays are exactly ``featurize(ctx)`` cast to the storage dtypes (float16 values are
clipped to +-65504 first). The stored requests are xz-compressed JSON lines (orjson, which
round-trips float64 exactly), in blocks of consecutive windows: each line holds the plan-v1
document, its :class:`~riskmap.extract.FrameTruth` (map frame, agents whose future comes within
``truth_radius`` of the ego) and the window's meta data, so the cost-imitation stage and the
evaluation rebuild the exact ``DrivingContext`` with ``DrivingContext.from_request``.
"""

from __future__ import annotations

from riskmap.dataset.reader import (
    DatasetReader,
    StoredRequest,
    hash_arrays,
)
from riskmap.dataset.schema import (
    ARRAY_DTYPES,
    DEFAULT_REQUEST_EVERY,
    DEFAULT_SHARD_SIZE,
    F16_MAX,
    FEATURE_DTYPES,
    FLOAT_FEATURES,
    LANE_CHANGE_M,
    LANE_CROP_M,
    META_DTYPES,
    OBSTACLE_NEAR_M,
    RED_LIGHT_AHEAD_M,
    RED_LIGHT_TOUCH_M,
    ROUTE_AHEAD_S,
    ROUTE_MARGIN_M,
    SCHEMA,
    SCHEMA_VERSION,
    SPLITS,
    SUMO_SPLIT_RULE,
    TARGET_DTYPES,
    DatasetError,
    RetargetFn,
    WindowConfig,
    array_shapes,
    store_features,
    sumo_split,
)
from riskmap.dataset.stats import (
    STAT_KEYS,
    compute_statistics,
    split_statistics,
)
from riskmap.dataset.tasks import (
    Task,
    TaskResult,
    make_tasks,
    run_task,
)
from riskmap.dataset.windows import (
    MapIndex,
    Window,
    crop_scene,
    make_window,
    set_ego,
    truth_from_json,
    truth_to_json,
    vehicle_tracks,
    window_flags,
)
from riskmap.dataset.writer import (
    DatasetWriter,
    SourceScene,
    directory_size,
    write_scenes,
)

__all__ = [
    "ARRAY_DTYPES",
    "DEFAULT_REQUEST_EVERY",
    "DEFAULT_SHARD_SIZE",
    "F16_MAX",
    "FEATURE_DTYPES",
    "FLOAT_FEATURES",
    "LANE_CHANGE_M",
    "LANE_CROP_M",
    "META_DTYPES",
    "OBSTACLE_NEAR_M",
    "RED_LIGHT_AHEAD_M",
    "RED_LIGHT_TOUCH_M",
    "ROUTE_AHEAD_S",
    "ROUTE_MARGIN_M",
    "SCHEMA",
    "SCHEMA_VERSION",
    "SPLITS",
    "STAT_KEYS",
    "SUMO_SPLIT_RULE",
    "TARGET_DTYPES",
    "DatasetError",
    "DatasetReader",
    "DatasetWriter",
    "MapIndex",
    "RetargetFn",
    "SourceScene",
    "StoredRequest",
    "Task",
    "TaskResult",
    "Window",
    "WindowConfig",
    "array_shapes",
    "compute_statistics",
    "crop_scene",
    "directory_size",
    "hash_arrays",
    "make_tasks",
    "make_window",
    "run_task",
    "set_ego",
    "split_statistics",
    "store_features",
    "sumo_split",
    "truth_from_json",
    "truth_to_json",
    "vehicle_tracks",
    "window_flags",
    "write_scenes",
]
