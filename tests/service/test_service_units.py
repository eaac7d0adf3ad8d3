"""The service's parts in process: codecs, negotiation, the sample-rate estimate, model loading
(manifest, sha256, an ONNX session through a registered adapter), readiness and the 500 path."""

from __future__ import annotations

import hashlib
import json
import math
import time
import warnings
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import msgpack
import numpy as np
import orjson
import pytest
from service_helpers import launch, stop, valid_request

from riskmap.prediction import constant_velocity
from service import codecs
from service.app import create_app
from service.inference import (
    HandsetModel,
    Inference,
    ModelLoadError,
    OnnxModel,
    load_model,
    register_adapter,
)
from service.runtime import PlanningRuntime, SampleRateEstimator, agent_class, agent_factor
from service.settings import REPO_ROOT, Settings

with warnings.catch_warnings():  # starlette asks for httpx2, which is not a dependency here
    warnings.simplefilter("ignore")
    from fastapi.testclient import TestClient

MSGPACK_LEGACY = "application/x-msgpack"


# ---------------------------------------------------------------------------------------------
# Negotiation and codecs
# ---------------------------------------------------------------------------------------------
@pytest.mark.parametrize(
    ("accept", "default", "expected"),
    [
        (None, codecs.JSON, "application/json"),
        ("", codecs.MSGPACK, "application/msgpack"),
        ("application/msgpack", codecs.JSON, "application/msgpack"),
        ("application/*", codecs.MSGPACK, "application/msgpack"),
        ("*/*;q=0.8, application/json;q=0.9", codecs.MSGPACK, "application/json"),
        ("application/json;q=0.9, */*;q=1", codecs.JSON, "application/msgpack"),
        ("application/json;q=0.5, application/x-msgpack;q=0.6", codecs.JSON, MSGPACK_LEGACY),
        ("application/json;q=0", codecs.JSON, "application/json"),  # nothing acceptable: default
        ("application/msgpack;q=0.1, application/*;q=0.5", codecs.MSGPACK, "application/json"),
        ("garbage, , ;q=1", codecs.MSGPACK, "application/msgpack"),
        ("APPLICATION/MSGPACK", codecs.JSON, "application/msgpack"),
        ("application/msgpack;q=oops, application/json", codecs.JSON, "application/json"),
    ],
)
def test_negotiate(accept: str | None, default: codecs.Negotiated, expected: str) -> None:
    assert codecs.negotiate(accept, default).media_type == expected


def test_request_encoding() -> None:
    assert codecs.request_encoding("application/json; charset=utf-8") == codecs.JSON
    assert codecs.request_encoding("Application/MsgPack").encoding is codecs.Encoding.msgpack
    assert codecs.request_encoding("application/x-msgpack").media_type == "application/x-msgpack"
    for bad in (None, "", "text/json", "application/jsonx", "multipart/form-data"):
        with pytest.raises(codecs.UnsupportedMediaTypeError):
            codecs.request_encoding(bad)


@pytest.mark.parametrize(
    "raw",
    [
        msgpack.packb({"a": msgpack.ExtType(1, b"x")}),
        b"\x81\xa1a\xd4\xfb\x00",  # {"a": ext -5 (fixext1)}: negative, reserved types
        b"\x81\xa1a\xc7\x00\x05",  # {"a": ext 5 of length 0}: reaches the ext hook
        msgpack.packb([msgpack.Timestamp(10, 5)]),
    ],
)
def test_msgpack_extension_types_are_refused(raw: bytes) -> None:
    with pytest.raises(codecs.MalformedBodyError, match="extension"):
        codecs.decode(raw, codecs.Encoding.msgpack, 1 << 20)


def test_msgpack_decode_keeps_plain_data() -> None:
    doc = {"s": "é", "f": [1.5, math.inf], "n": None, "b": True, "i": -3}
    out = codecs.decode(msgpack.packb(doc), codecs.Encoding.msgpack, 1 << 20)
    assert out == doc  # inf passes the codec; the contract rejects it (422)


@pytest.mark.parametrize("enc", list(codecs.Encoding))
@pytest.mark.parametrize("doc", [{}, {"a": 1, "b": [1.25, None, "x"]}])
def test_open_document_round_trip(enc: codecs.Encoding, doc: dict[str, Any]) -> None:
    body = codecs.close_document(codecs.encode_open(doc, enc), "timing_ms", {"total": 1.5})
    decoded = orjson.loads(body) if enc is codecs.Encoding.json else msgpack.unpackb(body)
    assert decoded == {**doc, "timing_ms": {"total": 1.5}}
    assert list(decoded) == [*doc, "timing_ms"]


# ---------------------------------------------------------------------------------------------
# Sample-rate estimate
# ---------------------------------------------------------------------------------------------
def test_estimator_lowers_samples_only_when_needed() -> None:
    est = SampleRateEstimator(alpha=0.5)
    assert est.affordable(400, 10, "summary", 1.0, 50) == (400, None)  # nothing learnt yet
    est.update(plan_ms=25.0, post_ms=0.0, samples=400, agents=0, level="summary")
    assert est.plan_ms_per_unit == pytest.approx(0.0625)
    n, per = est.affordable(400, 0, "summary", 100.0, 50)
    assert (n, per) == (400, pytest.approx(0.0625))
    n, _ = est.affordable(400, 0, "summary", 16.0, 50)
    assert n == 230  # 90 % of 16 ms at 0.0625 ms per sample: 230.4
    # 4 agents (another class, not seen yet): the prior's factor 1 + ln 5 = 2.609
    n, per = est.affordable(400, 4, "summary", 16.0, 50)
    assert per == pytest.approx(0.0625 * (1 + math.log(5)))
    assert n == 88  # 14.4 ms / 0.1631 ms
    assert est.affordable(400, 0, "summary", -5.0, 50)[0] == 50  # the floor
    assert est.affordable(30, 0, "summary", 0.0, 50)[0] == 30  # never more than asked
    est.update(plan_ms=35.0, post_ms=4.0, samples=400, agents=0, level="full")
    assert est.plan_ms_per_unit == pytest.approx(0.075)  # EWMA of 0.0625 and 0.0875
    assert est.ms_per_sample(0, "full") == pytest.approx(0.075 + 0.01)


def test_estimator_learns_each_agent_class_apart() -> None:
    """Scenes whose agents cost less than the prior says (far away, gated out) are learnt in
    their own class and do not make agent-free requests look cheap, nor the reverse."""
    est = SampleRateEstimator(alpha=0.5)
    assert [agent_class(n) for n in (0, 1, 3, 4, 15, 16, 47, 48, 500)] == [
        0,
        1,
        1,
        2,
        2,
        3,
        3,
        4,
        4,
    ]
    est.update(plan_ms=20.0, post_ms=0.0, samples=400, agents=0, level="summary")  # 0.05 / sample
    # 32 agents at 60 ms per 400 samples (3x, the prior would have said 4.5x)
    est.update(plan_ms=60.0, post_ms=0.0, samples=400, agents=32, level="summary")
    assert est.ms_per_sample(32, "summary") == pytest.approx(0.15)
    assert est.ms_per_sample(0, "summary") == pytest.approx(0.05)  # unchanged by the 32s
    # an unseen class borrows its nearest learnt neighbour's rate per unit (16-47 for 48+)
    unit_32 = 0.15 / agent_factor(32)
    assert est.ms_per_sample(64, "summary") == pytest.approx(unit_32 * agent_factor(64))
    assert est.ms_per_sample(2, "summary") == pytest.approx(0.05 * agent_factor(2))
    assert est.rates() == {"0": pytest.approx(0.05), "16-47": pytest.approx(unit_32)}
    # 200 samples fit 30 ms at 0.15 ms per sample with 90 % headroom: 180
    assert est.affordable(400, 32, "summary", 30.0, 50)[0] == 180
    assert est.affordable(400, 0, "summary", 30.0, 50)[0] == 400


def test_agent_factor_saturates() -> None:
    assert agent_factor(0) == 1.0
    assert agent_factor(64) / agent_factor(32) < 1.2  # the bench: 64 agents ~1.16x 32 agents
    assert agent_factor(8) == pytest.approx(1 + math.log(9))


# ---------------------------------------------------------------------------------------------
# Model folder: manifest, sha256, ONNX sessions
# ---------------------------------------------------------------------------------------------
def _pb(field: int, value: int | str | bytes) -> bytes:
    def varint(n: int) -> bytes:
        out = bytearray()
        while True:
            b, n = n & 0x7F, n >> 7
            out.append(b | 0x80 if n else b)
            if not n:
                return bytes(out)

    if isinstance(value, int):
        return varint(field << 3) + varint(value)
    data = value.encode() if isinstance(value, str) else value
    return varint(field << 3 | 2) + varint(len(data)) + data


def identity_onnx(n: int = 3) -> bytes:
    """A minimal ONNX model ``y = Identity(x)``, float32[n], written as protobuf by hand."""
    tensor_type = _pb(1, 1) + _pb(2, _pb(1, _pb(1, n)))  # FLOAT, shape [n]
    value_info = lambda name: _pb(1, name) + _pb(2, _pb(1, tensor_type))  # noqa: E731
    node = _pb(1, "x") + _pb(2, "y") + _pb(3, "id") + _pb(4, "Identity")
    graph = _pb(1, node) + _pb(2, "g") + _pb(11, value_info("x")) + _pb(12, value_info("y"))
    return _pb(1, 8) + _pb(2, "riskmap-test") + _pb(7, graph) + _pb(8, _pb(1, "") + _pb(2, 13))


def write_model(folder: Path, fmt: str = "test-identity", corrupt: bool = False) -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    data = identity_onnx()
    (folder / "model.onnx").write_bytes(data)
    digest = hashlib.sha256(data).hexdigest()
    if corrupt:
        (folder / "model.onnx").write_bytes(data + b"\x00")
    manifest = {
        "name": "identity",
        "version": "1.0",
        "format": fmt,
        "entry": "model.onnx",
        "files": [{"path": "model.onnx", "sha256": digest}],
        "trained_on": "nothing",
    }
    (folder / "manifest.json").write_text(json.dumps(manifest))
    return folder


def test_missing_model_folder_or_manifest_fails_closed(tmp_path: Path) -> None:
    """(Issue 20: this used to fall back to the hand-set model.) A missing folder, a folder
    without a manifest and an unreadable manifest are start-up errors naming the way out; the
    hand-set model comes only by name."""
    with pytest.raises(ModelLoadError, match=r"does not exist.*RISKMAP_MODEL=handset"):
        load_model(Settings(model_dir=tmp_path / "absent"))
    (tmp_path / "empty").mkdir()
    with pytest.raises(ModelLoadError, match=r"has no manifest\.json"):
        load_model(Settings(model_dir=tmp_path / "empty"))
    (tmp_path / "bad").mkdir()
    (tmp_path / "bad" / "manifest.json").write_text("{not json")
    with pytest.raises(ModelLoadError, match="cannot read the model manifest"):
        load_model(Settings(model_dir=tmp_path / "bad"))
    model = load_model(Settings(model="handset", model_dir=tmp_path / "absent"))
    assert isinstance(model, HandsetModel)
    assert model.describe()["kind"] == "handset"
    assert "RISKMAP_MODEL=handset" in model.describe()["note"]
    assert Settings().model_dir == REPO_ROOT / "models" / "default"
    assert Settings().model == "learned"


def test_sha256_mismatch_is_refused(tmp_path: Path) -> None:
    folder = write_model(tmp_path / "m", corrupt=True)
    with pytest.raises(ModelLoadError, match=r"sha256 mismatch for 'model\.onnx'"):
        load_model(Settings(model_dir=folder))


@pytest.mark.parametrize(
    ("edit", "message"),
    [
        (lambda m: m["files"].append({"path": "extra.bin", "sha256": "0" * 64}), "not exist"),
        (lambda m: m["files"].append({"path": "../x.onnx", "sha256": "0" * 64}), "leaves"),
        (lambda m: m.update(files=[{"path": "model.onnx", "sha256": "abc"}]), "sha256"),
        (lambda m: m.update(files=[]), "files"),
        (lambda m: m.pop("version"), "version"),
        (lambda m: m.update(entry="other.onnx"), "entry"),
    ],
)
def test_bad_manifest_is_refused(tmp_path: Path, edit: Any, message: str) -> None:
    folder = write_model(tmp_path / "m")
    manifest = json.loads((folder / "manifest.json").read_text())
    edit(manifest)
    (folder / "manifest.json").write_text(json.dumps(manifest))
    with pytest.raises(ModelLoadError, match=message):
        load_model(Settings(model_dir=folder))


def test_unknown_format_is_refused(tmp_path: Path) -> None:
    folder = write_model(tmp_path / "m", fmt="riskmap-onnx-v99")
    with pytest.raises(ModelLoadError, match="no adapter"):
        load_model(Settings(model_dir=folder))


def test_onnx_model_plugs_in_through_an_adapter(tmp_path: Path) -> None:
    calls: list[np.ndarray] = []

    def adapter(sessions: dict[str, Any], manifest: Any) -> Any:
        session = sessions["model.onnx"]

        def infer(ctx: Any) -> Inference:
            (y,) = session.run(None, {"x": np.full(3, ctx.num_agents, dtype=np.float32)})
            calls.append(y)
            return Inference(constant_velocity(ctx), None)

        return infer

    register_adapter("test-identity", adapter)
    folder = write_model(tmp_path / "m")
    with TestClient(create_app(Settings(model_dir=folder, threads=2))) as client:
        _wait_ready(client)
        info = client.get("/v1/model").json()
        assert info["kind"] == "onnx"
        assert info["sha256"] == hashlib.sha256(identity_onnx()).hexdigest()
        assert info["manifest"]["trained_on"] == "nothing"
        r = client.post(
            "/v1/plan",
            content=orjson.dumps(valid_request()),
            headers={"content-type": "application/json"},
        )
        assert r.status_code == 200
        assert r.json()["model"] == {"name": "identity", "version": "1.0", "sha256": info["sha256"]}
    assert len(calls) >= 4  # three warm-up plans and the request
    assert calls[-1].tolist() == [3.0, 3.0, 3.0]  # the request's three agents went through
    assert isinstance(load_model(Settings(model_dir=folder)), OnnxModel)


def test_server_refuses_to_start_on_a_bad_model(tmp_path: Path) -> None:
    folder = write_model(tmp_path / "m", corrupt=True)
    log = tmp_path / "server.log"
    proc, _ = launch({"RISKMAP_MODEL_DIR": str(folder)}, log)
    try:
        rc = proc.wait(timeout=30)
    finally:
        stop(proc)
    assert rc != 0
    text = log.read_text()
    assert "sha256 mismatch" in text and "refusing to serve an unverified model" in text


# ---------------------------------------------------------------------------------------------
# Readiness and unexpected errors, in process
# ---------------------------------------------------------------------------------------------
def _wait_ready(client: TestClient, timeout: float = 30.0) -> None:
    deadline = time.monotonic() + timeout
    while client.get("/readyz").status_code != 200:
        assert time.monotonic() < deadline, "not ready"
        time.sleep(0.02)


def test_not_ready_before_the_warm_up() -> None:
    client = TestClient(create_app(Settings()))  # no lifespan: the model is never loaded
    r = client.get("/readyz")
    assert r.status_code == 503 and r.headers["retry-after"] == "1"
    assert client.get("/healthz").status_code == 200
    headers = {"content-type": "application/json"}
    r = client.post("/v1/plan", content=orjson.dumps(valid_request()), headers=headers)
    assert r.status_code == 503 and "warming up" in r.json()["detail"]


def test_a_warm_up_after_close_never_marks_ready(caplog: pytest.LogCaptureFixture) -> None:
    """uvicorn runs the lifespan before it binds: when the bind fails it shuts the app down
    while the warm-up thread still runs, and that thread must not report the worker ready."""
    runtime = PlanningRuntime(Settings(warmup_runs=2))
    runtime.load()
    runtime.close()
    with caplog.at_level("INFO", logger="service"):
        runtime.warm_up()
    assert not runtime.ready and runtime.warmup_ms == []
    assert "shutting down" in caplog.text and "ready" not in caplog.text.replace("not ready", "")


@pytest.fixture
def app_client() -> Iterator[TestClient]:
    with TestClient(create_app(Settings(warmup_runs=1)), raise_server_exceptions=False) as c:
        _wait_ready(c)
        yield c


def test_unexpected_error_is_500_and_the_worker_keeps_serving(
    app_client: TestClient, caplog: pytest.LogCaptureFixture
) -> None:
    runtime = app_client.app.state.runtime  # type: ignore[attr-defined]
    real = runtime.model.infer

    def broken(ctx: Any) -> Inference:
        runtime.model.infer = real  # fail once
        raise RuntimeError("boom")

    runtime.model.infer = broken
    headers = {"content-type": "application/msgpack"}
    body = msgpack.packb(valid_request())
    r = app_client.post("/v1/plan", content=body, headers=headers)
    assert r.status_code == 500
    doc = msgpack.unpackb(r.content)
    assert doc == {"detail": "internal error while planning; the request was dropped", "errors": []}
    assert "boom" not in r.text
    assert "planning failed" in caplog.text and "boom" in caplog.text  # logged, with the cause
    r = app_client.post("/v1/plan", content=body, headers=headers)
    assert r.status_code == 200
    assert (
        'riskmap_plan_requests_total{code="500",encoding="msgpack"} 1.0'
        in app_client.get("/metrics").text
    )


# ---------------------------------------------------------------------------------------------
# The adaptive concurrency limit
# ---------------------------------------------------------------------------------------------
def test_concurrency_limit_adapts_to_the_budget() -> None:
    from service.pipeline import ConcurrencyLimiter

    lim = ConcurrencyLimiter(4, budget_ms=100.0)
    assert lim.current == 4
    for _ in range(3):  # over budget: a quarter fewer each time, never below 1
        lim.record(180.0)
    assert lim.current == 1 and lim.allowed == pytest.approx(4 * 0.75**3)
    with lim.slot() as first, lim.slot() as second:
        assert first and not second  # one in flight: the next is shed
    for _ in range(200):  # plans in time: back up to the setting, not beyond
        lim.record(40.0)
    assert lim.current == 4 and lim.allowed == 4.0
    held = [lim.slot() for _ in range(5)]
    assert [h.__enter__() for h in held] == [True, True, True, True, False]
    unbounded = ConcurrencyLimiter(2)  # no budget: a fixed limit
    unbounded.record(1e9)
    assert unbounded.current == 2


@pytest.mark.parametrize(
    ("doc", "limit"),
    [
        ([0] * 2001, "max_array_len"),
        ({f"k{i}": i for i in range(17)}, "max_map_len"),
        ("x" * 1025, "max_str_len"),
        (b"\x00", "max_bin_len"),
    ],
)
def test_generic_msgpack_decoder_has_the_contracts_limits(doc: Any, limit: str) -> None:
    raw = msgpack.packb(doc, use_bin_type=True)
    with pytest.raises(codecs.MalformedBodyError, match=limit):
        codecs.decode(raw, codecs.Encoding.msgpack, 1 << 20)
    assert codecs.DECODE_LIMITS[limit] >= 0


def test_orjson_limits_nesting() -> None:
    deep = b"[" * 100_000 + b"]" * 100_000
    with pytest.raises(codecs.MalformedBodyError, match="malformed JSON"):
        codecs.decode(deep, codecs.Encoding.json, 1 << 20)
