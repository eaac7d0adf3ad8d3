"""The service on its defaults serves the committed learned model (models/default)."""

from __future__ import annotations

import json
from collections.abc import Callable

import pytest
from service_helpers import ROOT, Server, decode, post_plan, valid_request

MODEL = ROOT / "models" / "default"


@pytest.fixture(scope="module")
def default_server(start_server: Callable[..., Server]) -> Server:
    return start_server()  # no RISKMAP_MODEL_DIR: the default folder


def test_default_server_reports_the_committed_model(default_server: Server) -> None:
    manifest = json.loads((MODEL / "manifest.json").read_text())
    entry = next(f for f in manifest["files"] if f["path"] == manifest["entry"])
    with default_server.client() as c:
        info = c.get("/v1/model").json()
    assert info["kind"] == "onnx" and info["format"] == manifest["format"]
    assert (info["name"], info["version"], info["sha256"]) == (
        manifest["name"], manifest["version"], entry["sha256"],
    )  # fmt: skip
    assert info["manifest"]["training"]["data_manifest_sha256"]
    # the learned predictor with the hand-set cost: the risk heads are withheld (docs/model.md)
    assert info["cost"]["learned"] is False


@pytest.mark.parametrize("enc", ["json", "msgpack"])
def test_default_server_plans_with_the_learned_predictor(default_server: Server, enc: str) -> None:
    with default_server.client() as c:
        r = post_plan(c, valid_request(), enc)
    assert r.status_code == 200, r.text
    body = decode(r)
    assert len(body["trajectory"]) == 30
    assert body["model"]["name"] == json.loads((MODEL / "manifest.json").read_text())["name"]
    assert body["timing_ms"]["inference"] > 0
