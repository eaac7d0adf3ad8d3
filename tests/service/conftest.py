"""Fixtures of the service tests: real servers, each started once per test module."""

from __future__ import annotations

from collections.abc import Iterator
from typing import Any

import pytest
from service_helpers import READY_TIMEOUT_S, Server, start


@pytest.fixture(scope="module")
def start_server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Any]:
    """A factory ``start_server(cli=False, **env) -> Server`` (``cli``: through ``riskmap
    serve`` rather than ``python -m service``); every server it starts stops with the module."""
    servers: list[Server] = []

    def _start(cli: bool = False, **env: str) -> Server:
        server = start(env, tmp_path_factory.mktemp("server") / "server.log", cli=cli)
        servers.append(server)
        server.wait_ready(READY_TIMEOUT_S)
        return server

    yield _start
    for server in servers:
        server.stop()
