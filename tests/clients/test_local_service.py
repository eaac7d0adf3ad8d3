"""``clients.local_service``: the service launcher of the tests and benchmarks, with real
processes (the hand-set model, asked for by name: ``RISKMAP_MODEL=handset``) and with services
that cannot start."""

from __future__ import annotations

import socket
import sys
from pathlib import Path

import httpx
import pytest

from clients.local_service import (
    REPO_ROOT,
    LocalService,
    free_port,
    service_command,
    service_env,
)
from riskmap.planner import HANDSET_MODEL

HANDSET = {"RISKMAP_MODEL": "handset", "RISKMAP_WARMUP_RUNS": "1", "RISKMAP_BUDGET_MS": "10000"}
READY_S = 40.0


def test_environment_and_command(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("RISKMAP_API_KEY", "inherited")
    monkeypatch.setenv("RISKMAP_WORKERS", "7")
    monkeypatch.setenv("LOCAL_SERVICE_TEST", "kept")
    env = service_env(4321, {"RISKMAP_BUDGET_MS": "500"}, workers=2)
    assert "RISKMAP_API_KEY" not in env and env["LOCAL_SERVICE_TEST"] == "kept"
    assert {k: v for k, v in env.items() if k.startswith("RISKMAP_")} == {
        "RISKMAP_HOST": "127.0.0.1",
        "RISKMAP_PORT": "4321",
        "RISKMAP_WORKERS": "2",
        "RISKMAP_BUDGET_MS": "500",
    }
    assert env["PYTHONUNBUFFERED"] == "1"
    assert "RISKMAP_WORKERS" not in service_env(1, {})  # None: the service's default
    assert service_env(1, {"RISKMAP_WORKERS": "3"}, workers=1)["RISKMAP_WORKERS"] == "3"
    assert service_command(4321) == [sys.executable, "-m", "service"]
    assert service_command(4321, cli=True, workers=1) == [
        *(sys.executable, "-m", "service.cli", "serve"),
        *("--host", "127.0.0.1", "--port", "4321", "--workers", "1"),
    ]
    assert (REPO_ROOT / "service" / "__main__.py").is_file()
    assert 0 < free_port() < 65536


def test_start_serves_and_stop_ends_the_process(tmp_path: Path) -> None:
    log = tmp_path / "service.log"
    with LocalService.start(HANDSET, log=log, workers=1) as svc:
        assert svc.url == f"http://127.0.0.1:{svc.port}" and svc.log == log
        svc.wait_ready(READY_S)
        assert httpx.get(f"{svc.url}/healthz", timeout=5.0).json() == {"status": "alive"}
        ready = httpx.get(f"{svc.url}/readyz", timeout=5.0)
        assert ready.status_code == 200
        assert ready.json()["model"]["name"] == HANDSET_MODEL["name"]
        # a condition that never holds: the timeout's error carries the log
        with pytest.raises(RuntimeError, match=r"not ready after 0\.3 s") as info:
            svc.wait_ready(0.3, condition=lambda: False)
        assert "warm-up done" in str(info.value)
        svc.stop()
        assert svc.proc.poll() is not None
        with pytest.raises(httpx.TransportError):
            httpx.get(f"{svc.url}/healthz", timeout=2.0)
    assert svc.proc.returncode is not None
    assert "warm-up done" in svc.log_text()


def test_context_exit_stops_a_service_that_never_got_ready(tmp_path: Path) -> None:
    with (
        pytest.raises(RuntimeError, match="service exited with") as info,
        LocalService.start({**HANDSET, "RISKMAP_WORKERS": "0"}, log=tmp_path / "s.log") as svc,
    ):
        svc.wait_ready(READY_S)
    assert svc.proc.returncode not in (None, 0)
    assert "workers" in str(info.value)  # the settings error, from the log
    assert "workers" in svc.log_text()


def test_a_taken_port_makes_wait_ready_raise_with_the_log(tmp_path: Path) -> None:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as holder:
        holder.bind(("127.0.0.1", 0))
        holder.listen()  # accepts connections but never answers: /readyz times out
        port = int(holder.getsockname()[1])
        svc = LocalService.start(HANDSET, log=tmp_path / "s.log", cli=True, workers=1, port=port)
        try:
            with pytest.raises(RuntimeError, match="service exited with") as info:
                svc.wait_ready(READY_S)
        finally:
            svc.stop()
    assert svc.port == port
    assert "address already in use" in str(info.value).lower()
