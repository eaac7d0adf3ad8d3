"""Recording the SUMO closed loop for Foxglove (``riskmap-client sumo --record DIR`` and
``--live``): short real episodes through a real service on loopback, read back with the
``mcap`` reader (``clients.recording_read``), and the live view's WebSocket messages compared
with the file's."""

from __future__ import annotations

import importlib.util
import itertools
import json
import socket
import struct
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest

pytest.importorskip("foxglove")
pytest.importorskip("mcap")

from mcap.reader import make_reader

from clients import sumo_loop as sl
from clients.closed_loop.recording import recording_name
from clients.recording import CHANNELS, timings_message
from clients.recording_read import Recording, read_recording

SUMO_MISSING = [
    m for m in ("libsumo", "traci", "sumo", "sumolib") if importlib.util.find_spec(m) is None
]
needs_sumo = pytest.mark.skipif(
    bool(SUMO_MISSING), reason=f"SUMO is not importable: {SUMO_MISSING}"
)
SEED = 59  # the test-split network of tests/clients/test_sumo_loop.py
DURATION_S = 4.0
STEPS = 40
PLAN_TOPICS = ("/plan/samples", "/plan/trajectory", "/scene/predictions")


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


# ---------------------------------------------------------------------------------------------
# Without SUMO
# ---------------------------------------------------------------------------------------------
def test_recording_names_and_refusals(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    cfg = sl.EpisodeConfig(seed=7, kind="turns", driver="sumo", record=str(tmp_path))
    assert recording_name(cfg) == "turns-00007-sumo-exact.mcap" and cfg.recording
    lagged = sl.EpisodeConfig(seed=19, position_noise_m=0.1, live=True)
    assert recording_name(lagged) == "generated-00019-service-lag.mcap" and lagged.recording
    assert not sl.EpisodeConfig(seed=19).recording
    # --live serves one episode at a time
    argv = ["--driver", "sumo", "--seeds", "9", "--live", "--processes", "2"]
    assert sl.main(argv) == 2
    assert "--live serves one episode at a time" in capsys.readouterr().err
    # a scene-only cycle (no plan asked for) is "none", a failed one "error"
    req = {"agents": [{}], "options": {"num_samples": 50}}
    assert timings_message(req, None)["status"] == "none"
    assert timings_message(req, None, error={"status": 503, "detail": "x"})["status"] == "error"


# ---------------------------------------------------------------------------------------------
# With SUMO and a real service
# ---------------------------------------------------------------------------------------------
def _structure(path: Path, steps: int) -> Recording:
    """Exactly the channels of :data:`CHANNELS` with one message each per step, at the scene
    times 0.0, 0.1, ... s (strictly increasing, the same on every channel), every message
    decoded with the schema the file carries."""
    with path.open("rb") as f:
        summ = make_reader(f).get_summary()
    assert summ is not None and summ.statistics is not None
    topics = {ch.id: ch.topic for ch in summ.channels.values()}
    counts = {topics[cid]: n for cid, n in summ.statistics.channel_message_counts.items()}
    assert counts == {topic: steps for topic in CHANNELS}
    rec = read_recording(path)  # raises where a message does not decode
    assert set(rec.messages) == set(CHANNELS) and rec.cycles == steps
    times = [t for t, _ in rec.messages["/tf"]]
    assert all(b > a for a, b in itertools.pairwise(times))
    assert np.allclose(np.asarray(times) / 1e9, 0.1 * np.arange(steps), atol=1e-6)
    for topic, msgs in rec.messages.items():
        assert [t for t, _ in msgs] == times, topic
    return rec


class _LiveListener(threading.Thread):
    """A Foxglove WebSocket client that (re)connects to ``port`` until stopped, subscribes to
    every channel and keeps each binary message as ``(topic, log_time_ns, payload)``."""

    def __init__(self, port: int) -> None:
        super().__init__(daemon=True)
        self.port = port
        self.stop = threading.Event()
        self.got: list[tuple[str, int, bytes]] = []
        self.connections = 0

    def run(self) -> None:
        from websockets.sync.client import connect

        url = f"ws://127.0.0.1:{self.port}"
        while not self.stop.is_set():
            try:
                with connect(url, subprotocols=["foxglove.sdk.v1"]) as ws:
                    self.connections += 1
                    self._serve(ws)
            except OSError:  # no server yet (or no longer): try again
                time.sleep(0.05)
            except Exception:  # the episode ended and its server stopped
                pass

    def _serve(self, ws: Any) -> None:
        channels: dict[int, str] = {}
        while len(channels) < len(CHANNELS):
            msg = json.loads(ws.recv(timeout=10.0))
            if msg["op"] == "advertise":
                channels.update({c["id"]: c["topic"] for c in msg["channels"]})
        subs = [{"id": i, "channelId": cid} for i, cid in enumerate(channels)]
        ws.send(json.dumps({"op": "subscribe", "subscriptions": subs}))
        while True:
            frame = ws.recv(timeout=30.0)
            if isinstance(frame, bytes):
                op, sub, ts = struct.unpack_from("<BIQ", frame)
                if op == 1:
                    self.got.append((channels[subs[sub]["channelId"]], ts, frame[13:]))


def _messages(path: Path) -> set[tuple[str, int, bytes]]:
    with path.open("rb") as f:
        return {(c.topic, m.log_time, m.data) for _, c, m in make_reader(f).iter_messages()}


@pytest.mark.slow
@needs_sumo
def test_sumo_record_and_live_through_the_service(server: Any, tmp_path: Path) -> None:
    """``riskmap-client sumo --record DIR --live --reference``: one file per episode (the
    service's and SUMO's own driver's), one message per channel per step at the scene time;
    the recorded plans are the ones executed; SUMO's own driver records the scene only; the
    live view serves the same messages while the loop drives."""
    pytest.importorskip("websockets.sync.client")
    folder, out, port = tmp_path / "rec", tmp_path / "closed_loop.json", _free_port()
    argv = ["--url", server.url, "--seeds", str(SEED), "--duration", str(DURATION_S)]
    argv += ["--samples", "60", "--reference", "--json", str(out)]
    argv += ["--record", str(folder), "--live", "--live-port", str(port)]
    listener = _LiveListener(port)
    listener.start()
    try:
        assert sl.main(argv) == 0
    finally:
        listener.stop.set()
        listener.join(timeout=15.0)
    doc = json.loads(out.read_text())
    (ep,) = doc["episodes"]
    (ref,) = doc["reference"]["episodes"]
    assert "error" not in ep and "error" not in ref
    svc_path = folder / f"generated-{SEED:05d}-service-exact.mcap"
    sumo_path = folder / f"generated-{SEED:05d}-sumo-exact.mcap"
    assert sorted(folder.iterdir()) == sorted([svc_path, sumo_path])
    assert ep["recording"] == str(svc_path) and ref["recording"] == str(sumo_path)
    for r in (ep, ref):
        assert r["steps"] == r["recorded_cycles"] == STEPS and r["record_ms_p50"] > 0

    # the service driver: the requests as sent and their answers, every step
    rec = _structure(svc_path, STEPS)
    meta = rec.metadata["riskmap"]
    assert (meta["kind"], meta["seed"], meta["driver"]) == ("generated", str(SEED), "service")
    assert meta["ego_id"] == ep["ego_id"] and meta["world"] == ep["world"]
    statuses: dict[str, int] = {}
    for k in range(STEPS):
        m = rec.cycle(k)
        req, resp, timings = m["/plan/request"], m["/plan/response"], m["/plan/timings"]
        assert req["request_id"] == f"sumo-{SEED}/{k}"
        assert req["options"]["return"] == "full" and req["options"]["predictions"] is True
        assert req["options"]["num_samples"] == 60
        assert resp["request_id"] == req["request_id"] and resp["frame"] == "map"
        statuses[resp["status"]] = statuses.get(resp["status"], 0) + 1
        assert timings["status"] == resp["status"] and timings["extra"]["step"] == k
        assert timings["latency"] > 0 and timings["extra"]["request_build_ms"] > 0
        assert len(m["/plan/trajectory"].entities) == 1
        assert len(m["/plan/samples"].entities) == resp["samples"]["count"] > 0
        assert m["/plan/risk_map"].column_count > 0
        tf, ego = m["/tf"], req["ego"]["states"][-1]
        assert (tf.translation.x, tf.translation.y) == pytest.approx((ego[1], ego[2]))
        if k + 1 < STEPS:  # the recorded plan is the one executed: its first row is where
            # the ego is told it stands at the next step (exact estimation)
            row = np.asarray(resp["trajectory"][0])
            nxt = rec.cycle(k + 1)["/plan/request"]["ego"]["states"][-1]
            assert row[0] == pytest.approx(0.1)
            assert np.hypot(row[1] - nxt[1], row[2] - nxt[2]) < 0.05, k
    assert statuses == ep["statuses"]

    # SUMO's own driver: the scene only, from the request it was never sent
    ref_rec = _structure(sumo_path, STEPS)
    assert ref_rec.metadata["riskmap"]["driver"] == "sumo"
    moved = []
    for k in range(STEPS):
        m = ref_rec.cycle(k)
        assert m["/plan/request"]["request_id"] == f"sumo-{SEED}/{k}"
        assert m["/plan/response"] == {} and m["/plan/timings"]["status"] == "none"
        assert all(not m[topic].entities for topic in PLAN_TOPICS)
        assert any(e.id.startswith("ego") for e in m["/scene/boxes"].entities)
        moved.append((m["/tf"].translation.x, m["/tf"].translation.y))
    # the same ego at the start, and SUMO drives it on
    assert moved[0] == pytest.approx(
        (rec.cycle(0)["/tf"].translation.x, rec.cycle(0)["/tf"].translation.y)
    )
    assert np.hypot(*np.subtract(moved[-1], moved[0])) > 20.0

    # the live view: what it served is what the files hold, at least one whole step of the
    # service's episode
    assert listener.connections >= 1 and listener.got
    written = _messages(svc_path) | _messages(sumo_path)
    assert set(listener.got) <= written
    svc_written = _messages(svc_path)
    served: dict[int, set[str]] = {}  # the service episode's steps: topics served live
    for topic, ts, payload in listener.got:
        if (topic, ts, payload) in svc_written:
            served.setdefault(ts, set()).add(topic)
    assert any(topics == set(CHANNELS) for topics in served.values()), served


@needs_sumo
def test_sumo_record_failed_plans(tmp_path: Path) -> None:
    """Plans that fail (no service on the port) are recorded from their requests with the
    error, as the replay records failed frames; the ego brakes without a plan."""
    cfg = sl.EpisodeConfig(
        seed=SEED,
        duration_s=1.0,
        url=f"http://127.0.0.1:{_free_port()}",
        retries=0,
        timeout_s=1.0,
        record=str(tmp_path),
    )
    (ep,) = sl.run_episodes([cfg])
    assert "error" not in ep and ep["plan_errors"] == ep["steps"] == 10
    rec = _structure(tmp_path / recording_name(cfg), 10)
    for k in range(10):
        m = rec.cycle(k)
        assert m["/plan/response"]["status"] == "connection"
        timings = m["/plan/timings"]
        assert timings["status"] == "error" and timings["error"].startswith("connection: ")
        assert timings["latency"] is None
        assert all(not m[topic].entities for topic in PLAN_TOPICS)
        assert m["/plan/request"]["options"]["return"] == "full"
