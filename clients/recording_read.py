"""Read a recording back (the ``mcap`` reader), decode every message, draw one cycle to a PNG.

``python -m clients.recording_read FILE.mcap`` prints each channel (topic, schema, encoding,
message count, time range); ``--png OUT.png --cycle K`` also draws cycle ``K`` (0-based; -1 the
last) from the decoded messages with matplotlib, in the ego frame of that cycle: what the file
holds, not a re-plan. Protobuf payloads are decoded with the schema stored in the file (a
``FileDescriptorSet``; ``google.protobuf``), JSON ones with orjson.
"""

from __future__ import annotations

import argparse
import math
import sys
from collections import defaultdict
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import orjson
from google.protobuf import descriptor_pb2, descriptor_pool, message_factory
from google.protobuf.message import Message
from mcap.reader import make_reader

from riskmap.geometry.se2 import SE2


@dataclass
class ChannelInfo:
    topic: str
    schema_name: str
    schema_encoding: str
    message_encoding: str
    metadata: dict[str, str]


@dataclass
class Recording:
    """Every message of a file, decoded: ``messages[topic]`` is a list of ``(log_time_ns,
    message)`` in file order (protobuf messages, or dicts for JSON)."""

    channels: dict[str, ChannelInfo]
    messages: dict[str, list[tuple[int, Any]]] = field(default_factory=dict)
    metadata: dict[str, dict[str, str]] = field(default_factory=dict)

    @property
    def cycles(self) -> int:
        return len(self.messages.get("/tf", []))

    def cycle(self, k: int) -> dict[str, Any]:
        """The decoded messages of cycle ``k`` by topic (one per channel)."""
        return {topic: msgs[k][1] for topic, msgs in self.messages.items()}


class Decoders:
    """Protobuf message classes built from the schemas a file carries (one pool per schema)."""

    def __init__(self) -> None:
        self._classes: dict[tuple[str, bytes], Any] = {}

    def decode(self, schema_name: str, schema_data: bytes, encoding: str, data: bytes) -> Any:
        if encoding == "json":
            return orjson.loads(data)
        if encoding != "protobuf":
            raise ValueError(f"cannot decode message encoding {encoding!r}")
        k = (schema_name, schema_data)
        cls = self._classes.get(k)
        if cls is None:
            pool = descriptor_pool.DescriptorPool()
            for f in descriptor_pb2.FileDescriptorSet.FromString(schema_data).file:
                pool.Add(f)
            cls = message_factory.GetMessageClass(pool.FindMessageTypeByName(schema_name))
            self._classes[k] = cls
        msg: Message = cls()
        msg.ParseFromString(data)
        return msg


def read_recording(path: str | Path) -> Recording:
    """Read and decode every message of the MCAP file ``path`` (raises on a corrupt file or a
    message that does not decode)."""
    dec = Decoders()
    channels: dict[str, ChannelInfo] = {}
    messages: dict[str, list[tuple[int, Any]]] = defaultdict(list)
    metadata: dict[str, dict[str, str]] = {}
    with open(path, "rb") as f:
        reader = make_reader(f)
        for schema, channel, message in reader.iter_messages(log_time_order=False):
            if channel.topic not in channels:
                channels[channel.topic] = ChannelInfo(
                    channel.topic,
                    schema.name if schema else "",
                    schema.encoding if schema else "",
                    channel.message_encoding,
                    dict(channel.metadata),
                )
            msg = dec.decode(
                schema.name if schema else "",
                schema.data if schema else b"",
                channel.message_encoding,
                message.data,
            )
            messages[channel.topic].append((message.log_time, msg))
        for rec in reader.iter_metadata():
            metadata[rec.name] = dict(rec.metadata)
    return Recording(channels, dict(messages), metadata)


def summary(rec: Recording) -> str:
    """One line per channel: topic, schema, encoding, messages, first and last log time."""
    lines = [f"{rec.cycles} cycles, {len(rec.channels)} channels"]
    for topic, ch in rec.channels.items():
        times = [t for t, _ in rec.messages[topic]]
        lines.append(
            f"  {topic:24s} {ch.schema_name:24s} {ch.message_encoding:8s} {len(times):5d} msgs  "
            f"t {times[0] / 1e9:8.2f} .. {times[-1] / 1e9:8.2f} s"
        )
    return "\n".join(lines)


# ---------------------------------------------------------------------------------------------
# drawing
# ---------------------------------------------------------------------------------------------
def _yaw(q: Any) -> float:
    return math.atan2(2.0 * (q.w * q.z + q.x * q.y), 1.0 - 2.0 * (q.y * q.y + q.z * q.z))


def _rgba(c: Any) -> tuple[float, float, float, float]:
    return (c.r, c.g, c.b, c.a)


def _to_ego(frames: dict[str, SE2], frame: str, xy: np.ndarray) -> np.ndarray:
    """Points (..., 2) of ``frame`` in the ego frame (frames: each frame's pose in ``ego``)."""
    return frames[frame].transform_points(xy)


def _lines(entities: Any, frames: dict[str, SE2]) -> list[tuple[np.ndarray, Any]]:
    """Every line of decoded SceneEntity s: (points (P, 2) in the ego frame, rgba)."""
    out = []
    for e in entities:
        for line in e.lines:
            xy = np.array([(p.x, p.y) for p in line.points]).reshape(-1, 2)
            if line.type == 1 and len(xy):  # LINE_LOOP: close it
                xy = np.vstack([xy, xy[:1]])
            out.append((_to_ego(frames, e.frame_id, xy), _rgba(line.color)))
    return out


def _draw_boxes(ax: Any, update: Any, frames: dict[str, SE2]) -> None:
    from matplotlib.patches import Polygon

    for e in update.entities:
        for xy, rgba in _lines([e], frames):
            ax.plot(xy[:, 0], xy[:, 1], color=rgba, lw=0.8)
        for c in e.cubes:
            pose = frames[e.frame_id]
            centre = pose.transform_points(np.array([c.pose.position.x, c.pose.position.y]))
            yaw = _yaw(c.pose.orientation) + pose.yaw
            hl, hw = c.size.x / 2, c.size.y / 2
            corners = np.array([[hl, hw], [-hl, hw], [-hl, -hw], [hl, -hw]])
            corners = SE2(float(centre[0]), float(centre[1]), yaw).transform_points(corners)
            ax.add_patch(Polygon(corners, closed=True, fc=_rgba(c.color), ec="white", lw=0.6))


def _draw_grid(fig: Any, ax: Any, grid: Any) -> None:
    """The risk grid's ``log10_risk`` field (frame ``ego``, axis-aligned in it)."""
    if not grid.column_count:
        return
    cols = grid.column_count
    vals = np.frombuffer(grid.data, dtype="<f4").reshape(-1, cols, grid.cell_stride // 4)
    ox, oy, cs = grid.pose.position.x, grid.pose.position.y, grid.cell_size.x
    extent = (ox, ox + cols * cs, oy, oy + vals.shape[0] * cs)
    im = ax.imshow(vals[..., 1], origin="lower", extent=extent, cmap="inferno", alpha=0.9)
    fig.colorbar(im, ax=ax, label="log10 risk", shrink=0.8, location="right")


def draw_cycle(rec: Recording, k: int, path: str | Path, *, radius: float = 30.0) -> Path:
    """Draw cycle ``k`` of a decoded recording to the PNG ``path`` and return the path.

    Two panels in the ego frame of the cycle (from its ``/tf``): the scene (map, stop lines,
    boxes, predicted modes with their ellipses, samples coloured by cost, the chosen
    trajectory) and the risk map (``/plan/risk_map``) under the map, boxes and the trajectory.
    """
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    msgs = rec.cycle(k)
    tf = msgs["/tf"]
    ego_in_map = SE2(tf.translation.x, tf.translation.y, _yaw(tf.rotation))
    frames = {"map": ego_in_map.inverse(), "ego": SE2(0.0, 0.0, 0.0)}
    fig = Figure(figsize=(15, 5.2), dpi=100, layout="constrained")
    FigureCanvasAgg(fig)
    panels = (
        ("scene, predictions, samples by cost", False, ("/scene/predictions", "/plan/samples")),
        ("risk map (/plan/risk_map)", True, ()),
    )
    widths = {"/scene/predictions": 1.0, "/plan/samples": 0.5}
    for n, (title, with_grid, extra) in enumerate(panels):
        ax = fig.add_subplot(1, 2, n + 1)
        ax.set_facecolor("#1e1e24")
        if with_grid:
            _draw_grid(fig, ax, msgs["/plan/risk_map"])
        for topic in ("/scene/map", "/scene/traffic_lights", *extra, "/plan/trajectory"):
            width = {"/scene/traffic_lights": 3.0, "/plan/trajectory": 2.5}.get(topic, 1.0)
            for xy, rgba in _lines(msgs[topic].entities, frames):
                ax.plot(xy[:, 0], xy[:, 1], color=rgba, lw=widths.get(topic, width))
        _draw_boxes(ax, msgs["/scene/boxes"], frames)
        ax.set_xlim(-radius * 0.4, radius * 1.4)
        ax.set_ylim(-radius * 0.5, radius * 0.5)
        ax.set_aspect("equal")
        ax.set_xlabel("x, m (ego frame)")
        ax.set_ylabel("y, m")
        ax.set_title(title, fontsize=10)
    timings, resp = msgs["/plan/timings"], msgs["/plan/response"]
    t_s = rec.messages["/tf"][k][0] / 1e9
    what = (
        "the scene only (no plan was asked for)"
        if timings.get("status") == "none"
        else f"{resp.get('status')}, "
        f"{timings.get('valid_samples')} of {timings.get('samples')} samples valid, "
        f"{len(msgs['/scene/predictions'].entities)} agents predicted, "
        f"server {timings.get('total') or 0:.0f} ms ({resp.get('model', {}).get('name')})"
    )
    fig.suptitle(f"cycle {k} at scene t = {t_s:.1f} s: {what}", fontsize=11)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path)
    return path


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m clients.recording_read", description=__doc__)
    p.add_argument("file", type=Path, help="an MCAP recording")
    p.add_argument("--png", type=Path, help="draw one cycle to this PNG")
    p.add_argument("--cycle", type=int, default=-1, help="the cycle to draw (0-based; -1 last)")
    args = p.parse_args(argv)
    rec = read_recording(args.file)
    print(summary(rec))
    if args.png is not None:
        if rec.cycles == 0:
            print("no cycle to draw", file=sys.stderr)
            return 2
        k = args.cycle % rec.cycles
        print(f"cycle {k}: {draw_cycle(rec, k, args.png)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
