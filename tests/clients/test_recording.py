"""Recordings (``clients/recording*.py``): read back with the ``mcap`` reader, every message
decoded with the schema the file carries, and compared with the cycles that were recorded."""

from __future__ import annotations

import itertools
import json
import math
import struct
import time
from pathlib import Path
from typing import Any

import numpy as np
import orjson
import pytest

pytest.importorskip("foxglove")
pytest.importorskip("mcap")

from foxglove.messages import (
    Color,
    KeyValuePair,
    LinePrimitive,
    LinePrimitiveLineType,
    Point3,
    Pose,
    Quaternion,
    SceneEntity,
    SceneUpdate,
    Timestamp,
    Vector3,
)
from mcap.reader import make_reader

from clients import recording_scene as scene
from clients.recording import (
    CHANNELS,
    RECORD_OPTIONS,
    Recorder,
    recorded_response,
    with_record_options,
)
from clients.recording_proto import LINE_LOOP, entity_header, line_records, scene_update
from clients.recording_read import Decoders, draw_cycle, read_recording
from riskmap.planner import plan_request
from riskmap.synthetic import LANE_WIDTH, straight_road

SCHEMAS = {
    "/tf": ("foxglove.FrameTransform", "protobuf", "protobuf"),
    "/scene/boxes": ("foxglove.SceneUpdate", "protobuf", "protobuf"),
    "/scene/map": ("foxglove.SceneUpdate", "protobuf", "protobuf"),
    "/scene/traffic_lights": ("foxglove.SceneUpdate", "protobuf", "protobuf"),
    "/scene/predictions": ("foxglove.SceneUpdate", "protobuf", "protobuf"),
    "/plan/samples": ("foxglove.SceneUpdate", "protobuf", "protobuf"),
    "/plan/trajectory": ("foxglove.SceneUpdate", "protobuf", "protobuf"),
    "/plan/risk_map": ("foxglove.Grid", "protobuf", "protobuf"),
    "/plan/request": ("riskmap.PlanRequest", "jsonschema", "json"),
    "/plan/response": ("riskmap.PlanAnswer", "jsonschema", "json"),
    "/plan/timings": ("riskmap.CycleTimings", "jsonschema", "json"),
}


def _plain(doc: Any) -> Any:
    return orjson.loads(orjson.dumps(doc, option=orjson.OPT_SERIALIZE_NUMPY))


def _scenes() -> list[dict[str, Any]]:
    """Requests of some variety: traffic, a pedestrian crossing, a red light, a parked car,
    different map-frame origins and headings, lattice sizes."""
    return [
        straight_road(
            lanes=3,
            ego_lane=1,
            agents=[
                {"id": "lead", "x": 25.0, "y": LANE_WIDTH, "vx": 8.0},
                {"id": "ped", "x": 40.0, "y": -4.0, "vx": 0.0, "vy": 1.2, "type": "pedestrian"},
            ],
            obstacles=[(60.0, -3.3, 4.5, 1.9)],
            lights=[(70.0, "red")],
            origin=(4000.0, -1400.0),
            heading=0.7,
            num_samples=200,
        ),
        straight_road(
            lanes=2,
            agents=[
                {"id": f"v{i}", "x": 15.0 * i - 20, "y": LANE_WIDTH, "vx": 9.0} for i in range(5)
            ],
            lights=[(50.0, "green"), (120.0, "yellow")],
            origin=(-250.0, 3300.0),
            heading=-2.5,
            num_samples=100,
        ),
        straight_road(lanes=1, ego_speed=4.0, origin=(12.0, 7.0), heading=3.0, num_samples=60),
    ]


def _cycles(n: int = 4) -> list[tuple[float, dict[str, Any], dict[str, Any] | None]]:
    out = []
    for k in range(n):
        req = with_record_options(_plain(_scenes()[k % 3]))
        resp = None if k == n - 1 else _plain(plan_request(req))  # the last one failed
        out.append((1.5 + 0.1 * k, req, resp))
    return out


def _xy(line: Any) -> np.ndarray:
    return np.array([(p.x, p.y) for p in line.points])


def _yaw(q: Any) -> float:
    return math.atan2(2.0 * (q.w * q.z + q.x * q.y), 1.0 - 2.0 * (q.y * q.y + q.z * q.z))


def _meta(entity: Any) -> dict[str, str]:
    return {kv.key: kv.value for kv in entity.metadata}


def check_structure(path: Path, times_s: list[float]) -> Any:
    """The file holds exactly the channels of :data:`SCHEMAS` with their schemas, one message
    each per cycle at the cycle's scene time (``times_s``, increasing), and every message
    decodes with the schema the file carries. Returns the decoded recording."""
    with path.open("rb") as f:
        reader = make_reader(f)
        summ = reader.get_summary()
        assert summ is not None and summ.statistics is not None
        topics = {ch.id: ch.topic for ch in summ.channels.values()}
        counts = {topics[cid]: n for cid, n in summ.statistics.channel_message_counts.items()}
        assert counts == {topic: len(times_s) for topic in SCHEMAS}
        for ch in summ.channels.values():
            sch = summ.schemas[ch.schema_id]
            assert (sch.name, sch.encoding, ch.message_encoding) == SCHEMAS[ch.topic]
    rec = read_recording(path)  # mcap reader + google.protobuf from the file's own schemas
    assert rec.cycles == len(times_s) and set(rec.messages) == set(SCHEMAS)
    want_ns = [round(t * 1e9) for t in times_s]
    assert all(b > a for a, b in itertools.pairwise(want_ns))
    for topic, msgs in rec.messages.items():
        assert [t for t, _ in msgs] == want_ns, topic
    return rec


def check_recording(path: Path, cycles: list[tuple[float, dict[str, Any], Any]]) -> None:
    """:func:`check_structure`, and every message decodes to what its cycle drew."""
    rec = check_structure(path, [t for t, _, _ in cycles])
    for k, (_, request, response) in enumerate(cycles):
        _check_cycle(rec.cycle(k), request, response)


def _check_cycle(m: dict[str, Any], request: dict[str, Any], response: Any) -> None:
    ego = request["ego"]["states"][-1]
    tf = m["/tf"]
    assert (tf.parent_frame_id, tf.child_frame_id) == ("map", "ego")
    assert (tf.translation.x, tf.translation.y) == pytest.approx((ego[1], ego[2]), abs=1e-9)
    assert math.remainder(_yaw(tf.rotation) - ego[3], 2 * math.pi) == pytest.approx(0, abs=1e-9)
    # boxes: the ego and every agent at its last row
    ents = {e.id: e for e in m["/scene/boxes"].entities}
    agent_ids = {f"agent/{a['id']}" for a in request["agents"]}
    if any(len(a["states"]) > 1 for a in request["agents"]):
        agent_ids.add("agents/history")
    assert set(ents) == {"ego", "ego/history"} | agent_ids
    assert ents["ego"].frame_id == "ego" and ents["ego"].cubes[0].size.x == request["ego"]["length"]
    for a in request["agents"]:
        cube = ents[f"agent/{a['id']}"].cubes[0]
        assert (cube.pose.position.x, cube.pose.position.y) == pytest.approx(a["states"][-1][1:3])
        assert cube.size.y == a["width"]
    assert m["/scene/boxes"].deletions[0].type == 1  # ALL: agents that left disappear
    # map: the route lines in order, their points exactly
    routes = [e for e in m["/scene/map"].entities if e.id.startswith("route/")]
    assert len(routes) == len(request["map"]["route"])
    for e, r in zip(routes, request["map"]["route"], strict=True):
        xy = _xy(e.lines[0])
        n = len(r["centerline"])
        np.testing.assert_array_equal(xy[:n], np.asarray(r["centerline"]))
        assert (xy[n:] == xy[n - 1]).all()  # padding repeats the last point
    lights = {e.id: e for e in m["/scene/traffic_lights"].entities}
    for light in request["map"]["traffic_lights"]:
        c = lights[f"light/{light['id']}"].lines[0].color
        assert (c.r, c.g, c.b, c.a) == pytest.approx(scene.LIGHT_RGBA[light["state"]])
    assert m["/plan/request"] == request
    timings = m["/plan/timings"]
    if response is None:  # a failed cycle: the scene, an empty plan, the error
        assert not m["/plan/samples"].entities and not m["/plan/trajectory"].entities
        assert not m["/scene/predictions"].entities and m["/plan/risk_map"].column_count == 0
        assert m["/plan/response"] == {"status": 503, "detail": "overloaded"}
        assert timings["status"] == "error" and timings["error"] == "503: overloaded"
        return
    assert m["/plan/response"] == recorded_response(response)
    assert timings["total"] == response["timing_ms"]["total"] and timings["latency"] == 12.5
    s = response["samples"]
    # samples: one entity each, from the ego through the answered points, cost in metadata
    samples = {int(_meta(e)["index"]): e for e in m["/plan/samples"].entities}
    assert sorted(samples) == list(range(s["count"]))
    for i in (0, s["count"] // 2, s["count"] - 1, response["selected_index"]):
        xy = _xy(samples[i].lines[0])
        np.testing.assert_array_equal(xy[0], ego[1:3])
        np.testing.assert_array_equal(xy[1:], np.asarray(s["points"][i]))
        assert float(_meta(samples[i])["cost"]) == pytest.approx(s["cost"][i], rel=1e-5)
        assert _meta(samples[i])["valid"] == str(s["valid"][i])
    traj = m["/plan/trajectory"].entities[0]
    np.testing.assert_array_equal(
        _xy(traj.lines[0])[1:], np.asarray(response["trajectory"])[:, 1:3]
    )
    assert _meta(traj)["status"] == response["status"]
    # predictions: every agent, its modes from its box, the ellipses of likely modes
    pred = response["predictions"]
    ents = {e.id: e for e in m["/scene/predictions"].entities}
    assert set(ents) == {f"prediction/{a}" for a in pred["agent_ids"]}
    for i, aid in enumerate(pred["agent_ids"]):
        lines = ents[f"prediction/{aid}"].lines
        modes = len(pred["probs"][i])
        likely = sum(p >= scene.MIN_MODE_PROB for p in pred["probs"][i])
        assert len(lines) == modes + likely * len(scene.ELLIPSE_TIMES_S)
        np.testing.assert_allclose(_xy(lines[0])[1:], np.asarray(pred["mean"][i][0]), atol=1e-9)
        ring = _xy(lines[modes])  # the first mode's 1 s ellipse, around its 1 s mean
        np.testing.assert_allclose(ring.mean(axis=0), pred["mean"][i][0][9], atol=1e-6)
    # the risk map: every valid sample's largest per-point risk is in the grid
    grid = m["/plan/risk_map"]
    assert grid.frame_id == "ego" and grid.column_count > 0 and grid.cell_stride == 8
    data = np.frombuffer(grid.data, dtype="<f4").reshape(-1, grid.column_count, 2)
    valid = np.asarray(s["valid"])
    risk = np.asarray(s["point_risk"])[valid]
    assert np.nanmax(data[..., 0]) == pytest.approx(risk.max(), rel=1e-6)
    assert np.nanmin(data[..., 0]) >= risk.min() * (1 - 1e-6)


def test_recording_reads_back(tmp_path: Path) -> None:
    cycles = _cycles(4)
    path = tmp_path / "rec.mcap"
    with Recorder(path, metadata={"scene_id": "synthetic"}) as rec:
        for t, req, resp in cycles:
            err = {"status": 503, "detail": "overloaded"} if resp is None else None
            rec.cycle(t, req, resp, latency_ms=None if resp is None else 12.5, error=err)
    check_recording(path, cycles)
    assert read_recording(path).metadata["riskmap"] == {"scene_id": "synthetic"}
    png = draw_cycle(read_recording(path), 0, tmp_path / "cycle.png")
    assert png.read_bytes().startswith(b"\x89PNG") and png.stat().st_size > 30_000


def test_a_fallback_answer_without_a_valid_sample_records(tmp_path: Path) -> None:
    """An answer whose samples are all excluded (a fallback, the ego boxed in by a wall) is a
    cycle like any other: a closed-loop episode in a city network stopped at its first one
    (the encoder could not infer the width of no lines)."""
    doc = straight_road(lanes=1, ego_speed=10.0, obstacles=[(6.0, 0.0, 2.0, 3.5)])
    doc["options"] = {"return": "full", "num_samples": 60}
    resp = _plain(plan_request(doc))
    assert resp["status"] == "fallback" and not any(resp["samples"]["valid"])
    path = tmp_path / "fallback.mcap"
    with Recorder(path) as rec:
        rec.cycle(0.0, doc, resp, latency_ms=3.0)
    m = read_recording(path).cycle(0)
    entities = m["/plan/samples"].entities
    assert len(entities) == resp["samples"]["count"]
    assert all(_meta(e)["valid"] == "False" for e in entities)


def test_recorder_refuses_time_going_back_and_a_recorder_without_sinks(tmp_path: Path) -> None:
    (_, req, resp), *_ = _cycles(1)
    with Recorder(tmp_path / "a.mcap") as rec:
        rec.cycle(2.0, req, resp)
        with pytest.raises(ValueError, match="not after the previous"):
            rec.cycle(2.0, req, resp)
        with pytest.raises(ValueError, match="finite"):
            rec.cycle(float("nan"), req, resp)
        assert rec.cycles == 1
    with pytest.raises(FileExistsError):
        Recorder(tmp_path / "a.mcap")
    with pytest.raises(ValueError, match="file, the live view"):
        Recorder(None)


def test_an_ego_frame_answer_is_drawn_in_the_ego_frame(tmp_path: Path) -> None:
    req = _plain(_scenes()[0])
    req["options"] = {**RECORD_OPTIONS, "output_frame": "ego"}
    resp = _plain(plan_request(req))
    schema = SceneUpdate.get_schema()
    dec = Decoders()
    for build, starts_at_ego in (
        (scene.samples_scene, True),
        (scene.trajectory_scene, True),
        (scene.predictions_scene, False),
    ):
        out = dec.decode(schema.name, schema.data, "protobuf", build(0.5, req, resp))
        assert out.entities and {e.frame_id for e in out.entities} == {"ego"}
        if starts_at_ego:  # the ego is at the origin of its frame
            assert _xy(out.entities[0].lines[0])[0] == pytest.approx((0.0, 0.0))


def test_line_records_equal_the_sdk_encoding() -> None:
    """The vectorised encoder's bytes (and the hand-written entity header) decode to the
    message the SDK builds point by point."""
    rng = np.random.default_rng(3)
    xy = rng.normal(scale=3000.0, size=(4, 7, 2))
    rgba = rng.uniform(size=(4, 4))
    width = rng.uniform(0.01, 1.0, size=4)
    point_rgba = rng.uniform(size=(4, 7, 4))
    recs = line_records(
        xy, rgba, thickness=width, line_type=LINE_LOOP, z=0.3, point_rgba=point_rgba
    )
    meta = (("cost", "1.25"), ("valid", "True"))
    head = entity_header(1, 500_000_000, "map", "sample/7", meta)
    mine = scene_update(b"", [head + recs.tobytes()])

    def color(c: np.ndarray) -> Color:
        return Color(r=c[0], g=c[1], b=c[2], a=c[3])

    lines = [
        LinePrimitive(
            type=LinePrimitiveLineType.LineLoop,
            pose=Pose(position=Vector3(), orientation=Quaternion(w=1.0)),
            thickness=float(width[i]),
            points=[Point3(x=float(x), y=float(y), z=0.3) for x, y in xy[i]],
            color=color(rgba[i]),
            colors=[color(c) for c in point_rgba[i]],
        )
        for i in range(4)
    ]
    entity = SceneEntity(
        timestamp=Timestamp(sec=1, nsec=500_000_000),
        frame_id="map",
        id="sample/7",
        metadata=[KeyValuePair(key=k, value=v) for k, v in meta],
        lines=lines,
    )
    sdk = SceneUpdate(entities=[entity]).encode()
    schema = SceneUpdate.get_schema()
    dec = Decoders()
    a = dec.decode(schema.name, schema.data, "protobuf", mine)
    b = dec.decode(schema.name, schema.data, "protobuf", sdk)
    assert a == b and len(a.entities[0].lines) == 4
    assert a.entities[0].lines[2].points[5].x == xy[2, 5, 0]  # float64 kept exactly


def test_risk_raster_takes_the_largest_risk_per_cell() -> None:
    pts = np.array([[[0.0, 0.0], [0.2, 0.1], [3.0, 0.0]], [[0.1, 0.2], [1.0, 1.0], [3.0, 0.1]]])
    risk = np.array([[1.0, 5.0, 2.0], [4.0, 0.5, 7.0]])
    origin, cell, grid = scene.risk_raster(pts, risk, cell=0.5)
    assert cell == 0.5 and origin == pytest.approx((-1.0, -1.0))
    assert grid.shape == (6, 10)  # y in [-1, 2], x in [-1, 4]: the points plus 1 m

    def at(x: float, y: float) -> float:
        return grid[int((y - origin[1]) // cell), int((x - origin[0]) // cell)]

    assert at(0.1, 0.1) == 5.0  # three points of two samples share the cell: the largest
    assert at(3.0, 0.05) == 7.0
    # the path between (0.2, 0.1) and (3.0, 0.0) is filled, its risk interpolated
    assert 2.0 <= at(1.6, 0.05) <= 5.0
    assert np.isnan(at(0.1, 1.9))  # nothing passes there
    # a far-flung sample grows the cell instead of the grid
    _, cell, grid = scene.risk_raster(np.array([[[0.0, 0.0], [1000.0, 0.0]]]), np.ones((1, 2)))
    assert cell == pytest.approx(1002.0 / scene.RISK_MAX_CELLS) and max(grid.shape) <= 256


def test_live_view_serves_the_same_messages(tmp_path: Path) -> None:
    """A Foxglove WebSocket client subscribed to every channel gets each cycle's messages,
    byte for byte those written to the file, at the scene time."""
    sync_client = pytest.importorskip("websockets.sync.client")
    (t, req, resp), *_ = _cycles(1)
    path = tmp_path / "live.mcap"
    with (
        Recorder(path, live=True, port=0) as rec,
        sync_client.connect(
            f"ws://127.0.0.1:{rec.live_port}", subprotocols=["foxglove.sdk.v1"]
        ) as ws,
    ):
        channels: dict[int, str] = {}
        deadline = time.monotonic() + 10.0
        while len(channels) < len(CHANNELS) and time.monotonic() < deadline:
            msg = json.loads(ws.recv(timeout=5.0))
            if msg["op"] == "advertise":
                channels.update({c["id"]: c["topic"] for c in msg["channels"]})
        assert sorted(channels.values()) == sorted(CHANNELS)
        subs = [{"id": i, "channelId": cid} for i, cid in enumerate(channels)]
        ws.send(json.dumps({"op": "subscribe", "subscriptions": subs}))
        time.sleep(0.3)  # the server applies the subscription
        rec.cycle(t, req, resp, latency_ms=12.5)
        got: dict[str, tuple[int, bytes]] = {}
        while len(got) < len(CHANNELS):
            frame = ws.recv(timeout=5.0)
            if isinstance(frame, bytes):
                op, sub, ts = struct.unpack_from("<BIQ", frame)
                assert op == 1
                got[channels[subs[sub]["channelId"]]] = (ts, frame[13:])
    with path.open("rb") as f:
        written = {c.topic: (m.log_time, m.data) for _, c, m in make_reader(f).iter_messages()}
    assert got == written and {ts for ts, _ in got.values()} == {round(t * 1e9)}


@pytest.fixture(scope="module")
def learned_server(start_server: Any) -> Any:
    """A service with the committed learned model (multi-modal predictions)."""
    return start_server(
        RISKMAP_MODEL="learned",  # the clients' servers default to the hand-set model by name
        RISKMAP_MODEL_DIR=str(Path(__file__).resolve().parents[2] / "models" / "default"),
    )


def test_replay_records_the_av2_scenario(
    learned_server: Any, av2_scenario_dir: Path, tmp_path: Path
) -> None:
    """``riskmap-client replay --record`` over the shared AV2 scenario against a real service:
    one message per channel per frame at the frame's scene time, the learned model's modes
    drawn, the answers' samples and risk map in the file."""
    pytest.importorskip("pyarrow")
    from clients.cli import main
    from clients.replay import read_scene

    out, report = tmp_path / "av2.mcap", tmp_path / "replay.json"
    argv = ["replay", "--source", "av2-motion", str(av2_scenario_dir), "--url", learned_server.url]
    argv += ["--frames", "6", "--rate", "0", "--num-samples", "150"]
    assert main([*argv, "--record", str(out), "--json", str(report)]) == 0
    rep = json.loads(report.read_text())
    assert rep["frames"] == 6 and rep["errors"] == {} and rep["recording"]["cycles"] == 6
    scn = read_scene("av2-motion", av2_scenario_dir)
    frames = rep["per_frame"]
    rec = check_structure(out, [float(scn.timestamps[f["k"]]) for f in frames])
    assert rec.metadata["riskmap"]["scene_id"] == scn.scene_id
    for k, f in enumerate(frames):
        m = rec.cycle(k)
        req, resp = m["/plan/request"], m["/plan/response"]
        assert req["options"]["return"] == "full" and req["options"]["predictions"] is True
        assert req["options"]["num_samples"] == 150
        assert resp["status"] == f["status"] and resp["model"]["name"] == "riskmap-default"
        count = resp["samples"]["count"]
        assert len(m["/plan/samples"].entities) == count == m["/plan/timings"]["samples"]
        assert m["/plan/risk_map"].column_count > 0
        preds = m["/scene/predictions"].entities
        assert len(preds) >= 3  # the scenario's agents near the ego
        modes = [len(_meta(e)["probs"].split(",")) for e in preds]
        assert min(modes) > 1  # the learned model's modes, not one constant-velocity line
        agents = {f"agent/{a['id']}" for a in req["agents"]}
        assert agents <= {e.id for e in m["/scene/boxes"].entities}
        tf = m["/tf"]
        ego = req["ego"]["states"][-1]
        assert (tf.translation.x, tf.translation.y) == pytest.approx((ego[1], ego[2]))
