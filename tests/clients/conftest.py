"""Fixtures of the client tests: real services on loopback, started with the service tests'
helpers (``tests/service/service_helpers.py``, imported by path: ``tests/`` is not a package).

Every server runs the hand-set model (an empty model folder, whatever ``models/default`` holds)
with one warm-up plan and a 10 s budget, so that a busy machine does not degrade the plans.
"""

from __future__ import annotations

import importlib.util
import sys
from collections.abc import Callable, Iterator
from pathlib import Path
from types import ModuleType
from typing import Any

import pytest

HELPERS_PATH = Path(__file__).resolve().parents[1] / "service" / "service_helpers.py"


def _load_helpers() -> ModuleType:
    """``service_helpers``, the same module object the service tests import."""
    if "service_helpers" in sys.modules:
        return sys.modules["service_helpers"]
    spec = importlib.util.spec_from_file_location("service_helpers", HELPERS_PATH)
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    sys.modules["service_helpers"] = module
    spec.loader.exec_module(module)
    return module


helpers = _load_helpers()


@pytest.fixture(scope="session")
def start_server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Callable[..., Any]]:
    """``start_server(**env) -> service_helpers.Server``; every server stops with the session."""
    servers: list[Any] = []
    empty_model = tmp_path_factory.mktemp("no-model")

    def _start(**env: str) -> Any:
        settings = {
            "RISKMAP_MODEL": "handset",  # fail closed: the hand-set model only by name
            "RISKMAP_MODEL_DIR": str(empty_model),
            "RISKMAP_WARMUP_RUNS": "1",
            "RISKMAP_BUDGET_MS": "10000",
            **env,
        }
        server = helpers.start(settings, tmp_path_factory.mktemp("server") / "server.log")
        servers.append(server)
        server.wait_ready(helpers.READY_TIMEOUT_S)
        return server

    yield _start
    for server in servers:
        server.stop()


@pytest.fixture(scope="session")
def server(start_server: Callable[..., Any]) -> Any:
    """The main service (default limits)."""
    return start_server()


@pytest.fixture(scope="session")
def overload_server(start_server: Callable[..., Any]) -> Any:
    """A service that sheds a second plan in flight with 503 + ``Retry-After: 1``."""
    return start_server(RISKMAP_CONCURRENCY_LIMIT="1")


@pytest.fixture
def request_doc() -> dict[str, Any]:
    """A valid plan-v1 request (three lanes, light traffic, a city-sized map frame)."""
    return helpers.valid_request()
