"""``options.predictions`` (the agents' predicted modes in the answer, for recordings) and the
``riskmap_plan_samples`` histogram, on the in-process app with the committed learned model."""

from __future__ import annotations

import time
from collections.abc import Iterator
from typing import Any

import numpy as np
import orjson
import pytest
from fastapi.testclient import TestClient
from prometheus_client.parser import text_string_to_metric_families
from service_helpers import valid_request

from riskmap.context import DrivingContext
from riskmap.contract import PlanResponse, parse_request
from riskmap.prediction import Prediction, prediction_document
from service.app import create_app
from service.settings import Settings

JSON = {"content-type": "application/json", "accept": "application/json"}


@pytest.fixture(scope="module")
def app_client() -> Iterator[TestClient]:
    with TestClient(create_app(Settings(warmup_runs=1, budget_ms=10_000.0))) as c:
        deadline = time.monotonic() + 60.0  # the warm-up runs in the background
        while c.get("/readyz").status_code != 200:
            assert time.monotonic() < deadline, "the app did not get ready in 60 s"
            time.sleep(0.05)
        yield c


def _post(client: TestClient, doc: dict[str, Any]) -> dict[str, Any]:
    r = client.post("/v1/plan", content=orjson.dumps(doc), headers=JSON)
    assert r.status_code == 200, r.text
    return r.json()


def _covariance(sigma: np.ndarray, rho: np.ndarray) -> np.ndarray:
    """(..., 2, 2) covariance of sigma (..., 2) and rho (...)."""
    sxy = rho * sigma[..., 0] * sigma[..., 1]
    return np.stack(
        [np.stack([sigma[..., 0] ** 2, sxy], -1), np.stack([sxy, sigma[..., 1] ** 2], -1)], -2
    )


def test_predictions_are_the_models_own_in_the_map_frame(app_client: TestClient) -> None:
    doc = valid_request(predictions=True, num_samples=100)
    resp = _post(app_client, doc)
    PlanResponse.model_validate(resp)  # the contract's model knows the field
    pred = resp["predictions"]
    runtime = app_client.app.state.runtime  # type: ignore[attr-defined]
    assert runtime.model.kind == "onnx"
    ctx = DrivingContext.from_request(parse_request(doc), runtime.limits)
    ref: Prediction = runtime.model.infer(ctx).prediction
    assert pred["agent_ids"] == ctx.agent_ids == [a["id"] for a in doc["agents"]]
    n, m = ref.mu.shape[:2]
    assert m > 1  # the learned model is multi-modal
    mean, sigma, rho = (np.asarray(pred[k]) for k in ("mean", "sigma", "rho"))
    assert mean.shape == (n, m, 30, 2) and sigma.shape == (n, m, 30, 2) and rho.shape == (n, m, 30)
    np.testing.assert_allclose(np.asarray(pred["probs"]), ref.probs, atol=1e-6)
    # means: the model's (ego frame) moved into the request's map frame
    np.testing.assert_allclose(mean, ctx.pose.transform_points(ref.mu), atol=1e-4)
    # covariances: R S R^T of the model's
    c, s = np.cos(ctx.pose.yaw), np.sin(ctx.pose.yaw)
    rot = np.array([[c, -s], [s, c]])
    want = rot @ _covariance(ref.sigma, ref.rho) @ rot.T
    np.testing.assert_allclose(_covariance(sigma, rho), want, rtol=1e-5, atol=1e-8)


def test_predictions_only_when_asked_and_in_the_ego_frame(app_client: TestClient) -> None:
    assert "predictions" not in _post(app_client, valid_request(num_samples=100))
    doc = valid_request(predictions=True, output_frame="ego", num_samples=100)
    pred = _post(app_client, doc)["predictions"]
    runtime = app_client.app.state.runtime  # type: ignore[attr-defined]
    ctx = DrivingContext.from_request(parse_request(doc), runtime.limits)
    ref = runtime.model.infer(ctx).prediction
    assert pred == orjson.loads(orjson.dumps(prediction_document(ref, ctx.agent_ids, None)))
    r = app_client.post(
        "/v1/plan", content=orjson.dumps(valid_request(predictions="yes please")), headers=JSON
    )
    assert r.status_code == 422 and r.json()["errors"][0]["loc"][-1] == "predictions"


def _samples(text: str) -> dict[tuple[str, tuple[tuple[str, str], ...]], float]:
    out = {}
    for fam in text_string_to_metric_families(text):
        for s in fam.samples:
            out[(s.name, tuple(sorted(s.labels.items())))] = s.value
    return out


def test_samples_histogram_counts_requested_and_planned(app_client: TestClient) -> None:
    before = _samples(app_client.get("/metrics").text)
    counts = [
        _post(app_client, valid_request(num_samples=n))["samples"]["count"] for n in (50, 200)
    ]
    after = _samples(app_client.get("/metrics").text)

    def delta(name: str, kind: str) -> float:
        key = (name, (("kind", kind),))
        return after[key] - before.get(key, 0.0)

    assert delta("riskmap_plan_samples_count", "requested") == 2
    assert delta("riskmap_plan_samples_sum", "requested") == 250
    assert delta("riskmap_plan_samples_count", "planned") == 2
    assert delta("riskmap_plan_samples_sum", "planned") == sum(counts)
    le100 = ("riskmap_plan_samples_bucket", (("kind", "planned"), ("le", "100.0")))
    assert after[le100] - before.get(le100, 0.0) == sum(c <= 100 for c in counts)
