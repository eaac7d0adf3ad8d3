"""The service end to end over loopback: a real uvicorn, both encodings, every error path.

One server for the module (``RISKMAP_MAX_BODY_BYTES=262144`` so that over-limit bodies stay
small, ``RISKMAP_MAX_AGENTS=12`` for clipping, a 1 s budget so that only an explicit
``deadline_ms`` lowers the sample count).
"""

from __future__ import annotations

import copy
import math
import socket
from collections.abc import Callable, Iterable, Iterator
from typing import Any

import httpx
import msgpack
import numpy as np
import orjson
import pytest
from prometheus_client.parser import text_string_to_metric_families
from service_helpers import (
    JSON_CT,
    MSGPACK_CT,
    Server,
    decode,
    encode,
    plain,
    post_plan,
    spread_traffic,
    valid_request,
)

from riskmap.contract import RISK_COMPONENTS
from riskmap.planner import HANDSET_MODEL
from riskmap.synthetic import straight_road

BODY_LIMIT = 262_144
MAX_AGENTS = 12
STAGES = ("decode", "context", "inference", "planning", "encode", "total")


@pytest.fixture(scope="module")
def server(start_server: Callable[..., Server]) -> Server:
    # the hand-set model (asked for by name): these tests pin its documented parameters;
    # the committed learned model is served in test_service_default_model.py
    return start_server(
        RISKMAP_MODEL="handset",
        RISKMAP_MAX_BODY_BYTES=str(BODY_LIMIT),
        RISKMAP_MAX_AGENTS=str(MAX_AGENTS),
        RISKMAP_BUDGET_MS="1000",
    )


@pytest.fixture(scope="module")
def client(server: Server) -> Iterator[httpx.Client]:
    with server.client() as c:
        yield c


def assert_serves_next(client: httpx.Client) -> None:
    """A valid request right after a bad one is planned normally."""
    r = post_plan(client, valid_request())
    assert r.status_code == 200, r.text
    assert decode(r)["status"] == "ok"


def assert_error_body(body: Any) -> None:
    assert set(body) == {"detail", "errors"}
    assert isinstance(body["detail"], str) and body["detail"]
    for e in body["errors"]:
        assert set(e) == {"loc", "msg", "type"}


# ---------------------------------------------------------------------------------------------
# A valid plan, both encodings
# ---------------------------------------------------------------------------------------------
@pytest.mark.parametrize("enc", ["json", "msgpack"])
@pytest.mark.parametrize("path", ["/v1/plan", "/plan"])
def test_valid_plan_summary(client: httpx.Client, enc: str, path: str) -> None:
    doc = valid_request()
    r = post_plan(client, doc, enc, path)
    assert r.status_code == 200, r.text
    expected_ct = "application/json" if enc == "json" else "application/msgpack"
    assert r.headers["content-type"].startswith(expected_ct)
    body = decode(r)
    assert body["request_id"] == "test-1"
    assert body["status"] == "ok", body["warnings"]
    assert body["model"] == HANDSET_MODEL
    traj = np.asarray(body["trajectory"])
    assert traj.shape == (30, 6)
    np.testing.assert_allclose(traj[:, 0], np.arange(1, 31) * 0.1, atol=1e-9)
    # answered in the request's city frame: the ego starts near (4000, -1400)
    assert np.hypot(traj[0, 1] - 4000.0, traj[0, 2] + 1400.0) < 10.0
    s = body["samples"]
    assert abs(s["count"] - 400) <= 20
    for key in ("cost", "risk", "valid", "route_index"):
        assert len(s[key]) == s["count"]
    assert tuple(s["components"]) == RISK_COMPONENTS
    assert all(len(v) == s["count"] for v in s["components"].values())
    assert 0 <= body["selected_index"] < s["count"]
    assert s["valid"][body["selected_index"]]
    assert "points" not in s or s["points"] is None
    assert set(body["timing_ms"]) == set(STAGES)
    assert all(v >= 0 for v in body["timing_ms"].values())
    t = body["timing_ms"]
    assert t["total"] >= t["decode"] + t["context"] + t["inference"] + t["planning"] + t["encode"]


def test_server_timing_header_matches_body(client: httpx.Client) -> None:
    r = post_plan(client, valid_request())
    header = dict(
        (part.split(";dur=")[0].strip(), float(part.split(";dur=")[1]))
        for part in r.headers["server-timing"].split(",")
    )
    assert list(header) == list(STAGES)
    for stage, value in decode(r)["timing_ms"].items():
        assert header[stage] == pytest.approx(value, abs=1e-3)


@pytest.mark.parametrize("enc", ["json", "msgpack"])
def test_valid_plan_full_has_points(client: httpx.Client, enc: str) -> None:
    r = post_plan(client, valid_request(**{"return": "full"}), enc)
    assert r.status_code == 200, r.text
    s = decode(r)["samples"]
    assert np.asarray(s["points"]).shape == (s["count"], 30, 2)
    assert np.asarray(s["point_risk"]).shape == (s["count"], 30)
    assert np.isfinite(np.asarray(s["point_risk"])).all()


def test_trajectory_level_and_ego_frame(client: httpx.Client) -> None:
    r = post_plan(client, valid_request(**{"return": "trajectory", "output_frame": "ego"}))
    body = decode(r)
    assert body.get("samples") is None
    assert body["frame"] == "ego"
    traj = np.asarray(body["trajectory"])
    assert abs(traj[0, 1]) < 3.0 and abs(traj[0, 2]) < 1.0  # ego frame: starts at the origin


# ---------------------------------------------------------------------------------------------
# Content negotiation
# ---------------------------------------------------------------------------------------------
@pytest.mark.parametrize(
    ("enc", "accept", "answer"),
    [
        ("json", "application/msgpack", "application/msgpack"),
        ("json", "application/x-msgpack", "application/x-msgpack"),
        ("msgpack", "application/json", "application/json"),
        ("json", "*/*", "application/json"),
        ("msgpack", "*/*", "application/msgpack"),
        ("json", "application/json;q=0.4, application/msgpack;q=0.9", "application/msgpack"),
        ("msgpack", "application/msgpack;q=0.1, application/*;q=0.5", "application/json"),
        ("json", "application/json;q=0, */*", "application/msgpack"),
        ("msgpack", "text/html", "application/msgpack"),  # matches neither: as the request
    ],
)
def test_accept_negotiation(client: httpx.Client, enc: str, accept: str, answer: str) -> None:
    r = post_plan(client, valid_request(), enc, accept=accept)
    assert r.status_code == 200
    assert r.headers["content-type"].split(";")[0] == answer
    assert len(decode(r)["trajectory"]) == 30


def test_x_msgpack_request_and_charset_parameter(client: httpx.Client) -> None:
    body = msgpack.packb(valid_request())
    r = client.post("/v1/plan", content=body, headers={"content-type": "application/x-msgpack"})
    assert r.status_code == 200
    assert r.headers["content-type"] == "application/x-msgpack"
    r = client.post(
        "/v1/plan",
        content=orjson.dumps(valid_request()),
        headers={"content-type": "application/json; charset=utf-8"},
    )
    assert r.status_code == 200


# ---------------------------------------------------------------------------------------------
# Errors: each answered with the contract's body, and the next request is served normally
# ---------------------------------------------------------------------------------------------
def _bad_json(raw: bytes) -> tuple[bytes, dict[str, str]]:
    return raw, dict(JSON_CT)


def _bad_msgpack(raw: bytes) -> tuple[bytes, dict[str, str]]:
    return raw, dict(MSGPACK_CT)


MALFORMED = {
    "json-truncated": (_bad_json(b'{"ego": {"length": 4.8'), "malformed JSON"),
    "json-nan-token": (_bad_json(b'{"ego": {"length": NaN}}'), "malformed JSON"),
    "json-infinity-token": (_bad_json(b'{"ego": {"length": Infinity}}'), "malformed JSON"),
    "json-overflow": (_bad_json(b'{"ego": {"length": 1e400}}'), "malformed JSON"),
    "msgpack-reserved-byte": (_bad_msgpack(b"\xc1"), "malformed msgpack"),
    "msgpack-truncated": (_bad_msgpack(msgpack.packb(valid_request())[:-7]), "malformed msgpack"),
    "msgpack-trailing-bytes": (
        _bad_msgpack(msgpack.packb(valid_request()) + b"\x01"),
        "after the document",
    ),
    "msgpack-ext-type": (
        _bad_msgpack(msgpack.packb({"request_id": msgpack.ExtType(42, b"\x00\x01")})),
        "extension",
    ),
    "msgpack-timestamp-ext": (
        _bad_msgpack(msgpack.packb({"request_id": msgpack.Timestamp(1, 0)})),
        "extension",
    ),
    "msgpack-int-map-key": (_bad_msgpack(msgpack.packb({1: 2})), "map key"),
}


@pytest.mark.parametrize("case", list(MALFORMED))
def test_malformed_body_400(client: httpx.Client, case: str) -> None:
    (raw, headers), needle = MALFORMED[case]
    r = client.post("/v1/plan", content=raw, headers=headers)
    assert r.status_code == 400, r.text
    body = decode(r)
    assert_error_body(body)
    assert needle in body["detail"]
    if headers["content-type"] == "application/msgpack":  # the error is negotiated too
        assert r.headers["content-type"] == "application/msgpack"
    assert_serves_next(client)


@pytest.mark.parametrize(
    ("content_type", "accept", "answer"),
    [
        ("text/plain", None, "application/json"),
        ("application/x-www-form-urlencoded", "application/msgpack", "application/msgpack"),
        (None, None, "application/json"),
    ],
)
def test_unsupported_content_type_415(
    client: httpx.Client, content_type: str | None, accept: str | None, answer: str
) -> None:
    headers = {}
    if content_type:
        headers["content-type"] = content_type
    if accept:
        headers["accept"] = accept
    r = client.post("/v1/plan", content=orjson.dumps(valid_request()), headers=headers)
    assert r.status_code == 415
    assert r.headers["content-type"] == answer
    body = decode(r)
    assert_error_body(body)
    assert "application/msgpack" in body["detail"]
    assert_serves_next(client)


def _raw_http(port: int, head: bytes, chunks: Iterable[bytes] = ()) -> bytes:
    """Send a request by hand; stop sending as soon as the server answers; return the answer."""
    with socket.create_connection(("127.0.0.1", port), timeout=10) as sock:
        sock.sendall(head)
        sock.setblocking(False)
        answered = False
        for chunk in chunks:
            try:
                if sock.recv(1, socket.MSG_PEEK):
                    answered = True
                    break
            except BlockingIOError:
                pass
            sock.setblocking(True)
            sock.sendall(chunk)
            sock.setblocking(False)
        sock.setblocking(True)
        sock.settimeout(10)
        data = b""
        while b"\r\n\r\n" not in data or len(data) < _expected_len(data):
            part = sock.recv(65536)
            if not part:
                break
            data += part
        assert answered or data, "no answer"
        return data


def _expected_len(data: bytes) -> int:
    head, _, _ = data.partition(b"\r\n\r\n")
    for line in head.split(b"\r\n"):
        if line.lower().startswith(b"content-length:"):
            return len(head) + 4 + int(line.split(b":")[1])
    return len(data) + 1


def _parse_raw(data: bytes) -> tuple[int, dict[str, str], bytes]:
    head, _, body = data.partition(b"\r\n\r\n")
    lines = head.decode().split("\r\n")
    status = int(lines[0].split()[1])
    headers = {k.strip().lower(): v.strip() for k, v in (ln.split(":", 1) for ln in lines[1:])}
    return status, headers, body


def test_413_from_content_length_before_the_body_is_sent(
    server: Server, client: httpx.Client
) -> None:
    # declares 10 MB and sends none of it: only a check of the header can answer
    head = (
        b"POST /v1/plan HTTP/1.1\r\nHost: test\r\nContent-Type: application/json\r\n"
        b"Content-Length: 10000000\r\n\r\n"
    )
    status, headers, body = _parse_raw(_raw_http(server.port, head))
    assert status == 413
    assert headers["content-type"] == "application/json"
    doc = orjson.loads(body)
    assert_error_body(doc)
    assert "10000000" in doc["detail"]
    assert_serves_next(client)


def test_413_for_a_chunked_body_stops_reading(server: Server, client: httpx.Client) -> None:
    # an endless chunked body without Content-Length: the server must answer on its own
    chunk = b"x" * 16384
    framed = b"%x\r\n%s\r\n" % (len(chunk), chunk)
    head = (
        b"POST /v1/plan HTTP/1.1\r\nHost: test\r\nContent-Type: application/msgpack\r\n"
        b"Transfer-Encoding: chunked\r\n\r\n"
    )
    sent_limit = 8 * BODY_LIMIT // len(chunk)
    status, headers, body = _parse_raw(_raw_http(server.port, head, [framed] * sent_limit))
    assert status == 413
    assert headers["content-type"] == "application/msgpack"
    doc = msgpack.unpackb(body)  # negotiated as the request's encoding
    assert "stopped reading" in doc["detail"]
    assert_serves_next(client)


def test_413_for_a_streamed_body_via_httpx(client: httpx.Client) -> None:
    def body() -> Iterator[bytes]:
        for _ in range(6):
            yield b" " * 65536  # 384 KiB of JSON whitespace, no Content-Length

    r = client.post("/v1/plan", content=body(), headers=dict(JSON_CT))
    assert r.status_code == 413
    assert "content-length" not in {k.lower() for k in r.request.headers}
    assert_serves_next(client)


def _with(doc: dict[str, Any], edit: Callable[[dict[str, Any]], None]) -> dict[str, Any]:
    out = copy.deepcopy(doc)
    edit(out)
    return out


def _set_nan(d: dict[str, Any]) -> None:
    d["ego"]["states"][3][1] = math.nan


def _wide_row(d: dict[str, Any]) -> None:
    d["agents"][1]["states"][2] = [*d["agents"][1]["states"][2], 0.0]


def _narrow_row(d: dict[str, Any]) -> None:
    d["ego"]["states"][0] = d["ego"]["states"][0][:5]


def _t_order(d: dict[str, Any]) -> None:
    st = d["agents"][0]["states"]
    st[4], st[5] = st[5], st[4]


def _empty_route(d: dict[str, Any]) -> None:
    d["map"]["route"] = []


def _bad_agent_type(d: dict[str, Any]) -> None:
    d["agents"][2]["type"] = "truck"


def _bad_light(d: dict[str, Any]) -> None:
    d["map"]["traffic_lights"][0]["state"] = "blue"


def _bad_option(d: dict[str, Any]) -> None:
    d["options"]["return"] = "everything"


def _far_coordinate(d: dict[str, Any]) -> None:
    d["agents"][1]["states"][0][2] = 1e300  # finite, and no place on Earth


def _long_route(d: dict[str, Any]) -> None:
    x, y = d["map"]["route"][0]["centerline"][0]
    d["map"]["route"][0]["centerline"] = [[x, y], [x + 2e4, y]]  # 40 000 points at 0.5 m


INVALID = {
    "nan": (_set_nan, ["ego", "states", 3, 1], "finite_number"),
    "wide-row": (_wide_row, ["agents", 1, "states", 2], "too_long"),
    "narrow-row": (_narrow_row, ["ego", "states", 0, 5], "missing"),
    "t-out-of-order": (_t_order, ["agents", 0, "states"], "value_error"),
    "empty-route": (_empty_route, ["map", "route"], "too_short"),
    "unknown-agent-type": (_bad_agent_type, ["agents", 2, "type"], "enum"),
    "unknown-light-state": (_bad_light, ["map", "traffic_lights", 0, "state"], "enum"),
    "unknown-return-level": (_bad_option, ["options", "return"], "literal_error"),
    "coordinate-out-of-bounds": (_far_coordinate, ["agents", 1, "states", 0, 2], "less_than_equal"),
    "route-too-long": (_long_route, ["map", "route", 0, "centerline"], "value_error"),
}


# NaN travels only in msgpack: in JSON the token itself is a 400 (test_malformed_body_400)
INVALID_CASES = [(c, e) for c in INVALID for e in ("json", "msgpack") if (c, e) != ("nan", "json")]


@pytest.mark.parametrize(("case", "enc"), INVALID_CASES)
def test_invalid_request_422_locates_the_field(client: httpx.Client, case: str, enc: str) -> None:
    edit, loc, err_type = INVALID[case]
    r = post_plan(client, _with(valid_request(), edit), enc)
    assert r.status_code == 422, r.text
    body = decode(r)
    assert_error_body(body)
    assert [e["loc"] for e in body["errors"]] == [loc], body
    assert body["errors"][0]["type"] == err_type
    assert_serves_next(client)


def test_422_names_every_bad_field(client: httpx.Client) -> None:
    doc = valid_request()
    for edit in (_set_nan, _bad_agent_type, _empty_route, _bad_option):
        edit(doc)
    r = post_plan(client, doc, "msgpack")
    assert r.status_code == 422
    locs = [e["loc"] for e in decode(r)["errors"]]
    for loc in (
        ["ego", "states", 3, 1],
        ["agents", 2, "type"],
        ["map", "route"],
        ["options", "return"],
    ):
        assert loc in locs
    assert_serves_next(client)


def test_422_for_a_body_that_is_not_an_object(client: httpx.Client) -> None:
    r = client.post("/v1/plan", content=b"[1, 2, 3]", headers=dict(JSON_CT))
    assert r.status_code == 422
    assert decode(r)["errors"][0]["loc"] == []
    assert_serves_next(client)


def test_unknown_path_and_method_use_the_error_body(client: httpx.Client) -> None:
    r = client.get("/v1/plan")
    assert r.status_code == 405
    assert_error_body(r.json())
    r = client.get("/v2/plan")
    assert r.status_code == 404
    assert_error_body(r.json())


# ---------------------------------------------------------------------------------------------
# Degraded answers
# ---------------------------------------------------------------------------------------------
@pytest.mark.parametrize("enc", ["json", "msgpack"])
def test_tiny_deadline_plans_fewer_samples_and_says_so(client: httpx.Client, enc: str) -> None:
    r = post_plan(client, valid_request(num_samples=900, deadline_ms=1.0), enc)
    assert r.status_code == 200
    body = decode(r)
    assert body["status"] == "degraded"
    assert body["samples"]["count"] < 100  # the floor (50), far below the 900 asked for
    (warning,) = [w for w in body["warnings"] if w.startswith("deadline")]
    assert "of the 900 requested samples" in warning
    assert len(body["trajectory"]) == 30
    assert_serves_next(client)


def test_clipped_agents_degrade_with_a_warning(client: httpx.Client) -> None:
    doc = plain(straight_road(lanes=3, ego_lane=1, agents=spread_traffic(20)))
    r = post_plan(client, doc, "msgpack")
    assert r.status_code == 200
    body = decode(r)
    assert body["status"] == "degraded"
    assert f"agents: 20 given, the {MAX_AGENTS} nearest to the ego were kept" in body["warnings"]
    assert_serves_next(client)


# ---------------------------------------------------------------------------------------------
# Health, readiness, metrics, model, OpenAPI
# ---------------------------------------------------------------------------------------------
def test_health_and_ready(client: httpx.Client) -> None:
    r = client.get("/healthz")
    assert r.status_code == 200 and r.json() == {"status": "alive"}
    r = client.get("/readyz")
    assert r.status_code == 200
    assert r.json() == {"status": "ready", "model": HANDSET_MODEL}


def _samples(text: str) -> dict[tuple[str, tuple[tuple[str, str], ...]], float]:
    out = {}
    for fam in text_string_to_metric_families(text):
        for s in fam.samples:
            out[(s.name, tuple(sorted(s.labels.items())))] = s.value
    return out


def test_metrics_count_requests(client: httpx.Client) -> None:
    before = _samples(client.get("/metrics").text)
    for _ in range(3):
        post_plan(client, valid_request(), "json")
    post_plan(client, valid_request(), "msgpack")
    client.post("/v1/plan", content=b"{", headers=dict(JSON_CT))
    client.post("/v1/plan", content=b"{}", headers={"content-type": "text/plain"})
    r = client.get("/metrics")
    assert r.status_code == 200
    assert r.headers["content-type"].startswith("text/plain")
    after = _samples(r.text)

    def delta(name: str, **labels: str) -> float:
        key = (name, tuple(sorted(labels.items())))
        return after.get(key, 0.0) - before.get(key, 0.0)

    req = "riskmap_plan_requests_total"
    assert delta(req, code="200", encoding="json") == 3
    assert delta(req, code="200", encoding="msgpack") == 1
    assert delta(req, code="400", encoding="json") == 1
    assert delta(req, code="415", encoding="other") == 1
    for stage in ("decode", "context", "inference", "planning", "encode", "total"):
        assert delta("riskmap_plan_stage_seconds_count", stage=stage) == 4
        assert after[("riskmap_plan_stage_seconds_bucket", (("le", "+Inf"), ("stage", stage)))]
    assert delta("riskmap_plan_status_total", status="ok") == 4
    assert ("riskmap_plan_in_flight", ()) in after
    assert ("riskmap_plan_over_budget_total", ()) in after
    assert after[("riskmap_ready", ())] == 1.0
    assert after[("riskmap_planning_ms_per_sample", ())] > 0


def test_metrics_count_overruns(client: httpx.Client) -> None:
    def overruns() -> float:
        return _samples(client.get("/metrics").text)[("riskmap_plan_over_budget_total", ())]

    before = overruns()
    post_plan(client, valid_request(deadline_ms=0.5))  # nothing finishes in half a millisecond
    assert overruns() == before + 1


def test_model_info(client: httpx.Client) -> None:
    r = client.get("/v1/model")
    assert r.status_code == 200
    info = r.json()
    assert {k: info[k] for k in ("name", "version", "sha256")} == HANDSET_MODEL
    assert info["kind"] == "handset"
    assert "no learned model" in info["note"]
    assert info["cost"]["channels"]["reference_lane"] == {"beta": 1.0, "lambda": 0.6}
    assert info["cost"]["w_col"] == 20.0
    assert info["ready"] is True
    assert len(info["warmup"]["total_ms"]) == 3
    assert info["limits"]["max_agents"] == MAX_AGENTS
    # the deadline estimate: learnt from the warm-up scene (4 agents) at least
    rates = info["planning_ms_per_sample_unit_by_agents"]
    assert "4-15" in rates and all(v > 0 for v in rates.values())
    assert info["agent_factor"] == "1 + 1 * ln(1 + agents)"


def test_openapi_has_the_plan_schemas(client: httpx.Client) -> None:
    spec = client.get("/openapi.json").json()
    for path in ("/v1/plan", "/plan"):
        op = spec["paths"][path]["post"]
        content = op["requestBody"]["content"]
        for mt in ("application/json", "application/msgpack", "application/x-msgpack"):
            assert content[mt]["schema"]["$ref"] == "#/components/schemas/PlanRequest"
            ok = op["responses"]["200"]["content"][mt]["schema"]["$ref"]
            assert ok == "#/components/schemas/PlanResponse"
        for code in ("400", "413", "415", "422", "503"):
            assert code in op["responses"]
    schemas = spec["components"]["schemas"]
    assert {"ego", "agents", "map", "options"} <= set(schemas["PlanRequest"]["properties"])
    assert "trajectory" in schemas["PlanResponse"]["properties"]
    for name in ("EgoState", "Agent", "MapContext", "PlanOptions", "ErrorResponse"):
        assert name in schemas
    refs = orjson.dumps(spec).decode()
    assert "$defs" not in refs  # every reference resolves inside components
    assert client.get("/docs").status_code == 200


def test_encodings_give_the_same_plan(client: httpx.Client) -> None:
    doc = valid_request()
    a = decode(post_plan(client, doc, "json"))
    b = decode(post_plan(client, doc, "msgpack"))
    assert a["selected_index"] == b["selected_index"]
    np.testing.assert_allclose(a["trajectory"], b["trajectory"], rtol=0, atol=1e-9)
    np.testing.assert_allclose(a["samples"]["cost"], b["samples"]["cost"], rtol=1e-12)


def test_body_just_under_the_limit_is_read(client: httpx.Client) -> None:
    raw, headers = encode(valid_request(), "json")
    padded = raw + b" " * (BODY_LIMIT - len(raw))  # JSON allows trailing whitespace
    assert len(padded) == BODY_LIMIT
    assert client.post("/v1/plan", content=padded, headers=headers).status_code == 200
    assert client.post("/v1/plan", content=padded + b" ", headers=headers).status_code == 413
