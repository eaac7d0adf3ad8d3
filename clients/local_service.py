"""A planning service of this checkout on a free loopback port, in a subprocess.

The one launcher of the tests and the benchmarks: it starts ``python -m service`` (or
``python -m riskmap.cli serve`` with ``cli=True``) from the repository root with its own
``RISKMAP_*`` environment, waits until ``/readyz`` answers 200 and stops it. It only starts a
command line: it never imports the ``service`` package (nor torch, onnxruntime or fastapi), so it
works wherever the client library does, as long as the child's interpreter can serve.

Example::

    from pathlib import Path

    from clients.local_service import LocalService

    with LocalService.start({"RISKMAP_MODEL": "handset"}, log=Path("service.log")) as svc:
        svc.wait_ready(timeout=60.0)
        ...  # PlanClient(svc.url)
    # stopped here (terminate, then kill after the timeout)

The child's environment is this process's one without any inherited ``RISKMAP_*`` variable, then
``RISKMAP_HOST=127.0.0.1``, ``RISKMAP_PORT``, ``PYTHONUNBUFFERED=1``, ``RISKMAP_WORKERS`` where
``workers`` is given, and last the caller's overrides. Its stdout and stderr go to the log file,
whose text every :class:`RuntimeError` of :func:`wait_ready` carries.
"""

from __future__ import annotations

import os
import socket
import subprocess
import sys
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from types import TracebackType
from typing import Self

import httpx

REPO_ROOT = Path(__file__).resolve().parents[1]
LOOPBACK = "127.0.0.1"


def free_port() -> int:
    """A TCP port of 127.0.0.1 that is free now (bound to port 0, then released)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind((LOOPBACK, 0))
        return int(s.getsockname()[1])


def service_env(
    port: int, overrides: Mapping[str, str] | None = None, *, workers: int | None = None
) -> dict[str, str]:
    """The child's environment: this one less every ``RISKMAP_*`` variable, then the loopback
    host, ``port``, ``PYTHONUNBUFFERED=1``, ``RISKMAP_WORKERS`` (where ``workers`` is given) and
    last ``overrides``."""
    env = {k: v for k, v in os.environ.items() if not k.startswith("RISKMAP_")}
    env.update(RISKMAP_HOST=LOOPBACK, RISKMAP_PORT=str(port), PYTHONUNBUFFERED="1")
    if workers is not None:
        env["RISKMAP_WORKERS"] = str(workers)
    env.update(overrides or {})
    return env


def service_command(port: int, *, cli: bool = False, workers: int | None = None) -> list[str]:
    """``python -m service`` (settings from the environment), or where ``cli`` ``python -m
    service.cli serve --host 127.0.0.1 --port PORT`` (the ``riskmap serve`` console script; and
    ``--workers N`` where given)."""
    if not cli:
        return [sys.executable, "-m", "service"]
    cmd = [sys.executable, "-m", "service.cli", "serve", "--host", LOOPBACK, "--port", str(port)]
    if workers is not None:
        cmd += ["--workers", str(workers)]
    return cmd


def _log_text(log: Path) -> str:
    try:
        return log.read_text(errors="replace")
    except OSError as exc:
        return f"(no log: {exc})"


def wait_ready(
    proc: subprocess.Popen[bytes],
    url: str,
    log: Path,
    timeout: float = 60.0,
    *,
    interval: float = 0.1,
    request_timeout: float = 1.0,
    condition: Callable[[], bool] | None = None,
) -> None:
    """Poll ``{url}/readyz`` every ``interval`` s until it answers 200.

    ``condition``, where given, must hold too: it is checked before each request (for example
    "every worker logged its warm-up"). Raises :class:`RuntimeError` with the log's text when
    the process exits, when ``/readyz`` says the warm-up failed, or after ``timeout`` s.
    """
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise RuntimeError(f"service exited with {proc.returncode}:\n{_log_text(log)}")
        if condition is None or condition():
            try:
                r = httpx.get(f"{url}/readyz", timeout=request_timeout)
            except httpx.TransportError:
                pass
            else:
                if r.status_code == 200:
                    return
                if "warm-up failed" in r.text:
                    raise RuntimeError(f"service warm-up failed:\n{_log_text(log)}")
        time.sleep(interval)
    raise RuntimeError(f"service not ready after {timeout} s:\n{_log_text(log)}")


def stop_process(proc: subprocess.Popen[bytes], timeout: float = 10.0) -> None:
    """Terminate ``proc`` (where it still runs) and wait ``timeout`` s; kill it after that."""
    if proc.poll() is None:
        proc.terminate()
        try:
            proc.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(timeout=5)


@dataclass
class LocalService:
    """A service process on loopback: its ``url`` (``http://127.0.0.1:PORT``), ``port``,
    process and log file. Made by :meth:`start`; a context manager that stops it on exit."""

    url: str
    port: int
    proc: subprocess.Popen[bytes]
    log: Path

    @classmethod
    def start(
        cls,
        env: Mapping[str, str] | None = None,
        *,
        log: Path,
        cli: bool = False,
        workers: int | None = None,
        port: int | None = None,
    ) -> Self:
        """Start the service on ``port`` (a free one where None) with the ``env`` overrides,
        from the repository root, its output written to ``log``; returns at once (see
        :meth:`wait_ready`).

        ``cli``: through ``python -m riskmap.cli serve`` rather than ``python -m service``.
        ``workers``: sets ``RISKMAP_WORKERS`` (and ``--workers`` with ``cli``) unless ``env``
        does; None leaves it to the service's default (1).
        """
        port = free_port() if port is None else port
        cmd = service_command(port, cli=cli, workers=workers)
        child_env = service_env(port, env, workers=workers)
        with log.open("wb") as out:
            proc = subprocess.Popen(cmd, cwd=REPO_ROOT, env=child_env, stdout=out, stderr=out)
        return cls(url=f"http://{LOOPBACK}:{port}", port=port, proc=proc, log=log)

    def log_text(self) -> str:
        """The service's output so far."""
        return _log_text(self.log)

    def wait_ready(
        self,
        timeout: float = 60.0,
        *,
        interval: float = 0.1,
        request_timeout: float = 1.0,
        condition: Callable[[], bool] | None = None,
    ) -> None:
        """Wait until ``/readyz`` answers 200 (see the module's :func:`wait_ready`); raises
        :class:`RuntimeError` with the log's text on exit, failed warm-up or timeout."""
        wait_ready(
            self.proc,
            self.url,
            self.log,
            timeout,
            interval=interval,
            request_timeout=request_timeout,
            condition=condition,
        )

    def stop(self, timeout: float = 10.0) -> None:
        """Terminate the process and wait ``timeout`` s; kill it after that."""
        stop_process(self.proc, timeout)

    def __enter__(self) -> Self:
        """The service itself (already started)."""
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        """Stop the service."""
        self.stop()


__all__ = [
    "LOOPBACK",
    "REPO_ROOT",
    "LocalService",
    "free_port",
    "service_command",
    "service_env",
    "stop_process",
    "wait_ready",
]
