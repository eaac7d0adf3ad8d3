"""Shutdown state of one worker: set on SIGTERM / SIGINT, read by the probes and the plan route.

uvicorn installs its own SIGTERM / SIGINT handlers (``signal.signal``) before it runs the app's
lifespan; :func:`hook_signals`, called from the lifespan, chains a handler in front of them that
marks the worker as shutting down and then hands the signal to uvicorn, which (after
``RISKMAP_LAME_DUCK_S``) stops accepting connections, lets the requests in flight finish within
``RISKMAP_GRACEFUL_SHUTDOWN_S`` and exits (re-raising the signal: exit status -15 / 143 is the
drained case). From the signal on, ``/readyz`` answers 503; during the lame duck plans are
served as usual (a balancer that has not yet seen the readiness change still sends them), and
plans in flight are answered.
"""

from __future__ import annotations

import signal
import threading
from types import FrameType
from typing import Any

_shutting_down = threading.Event()
SIGNALS = (signal.SIGTERM, signal.SIGINT)


def shutting_down() -> bool:
    """Whether this worker received SIGTERM / SIGINT (or :func:`begin_shutdown` was called)."""
    return _shutting_down.is_set()


def begin_shutdown() -> None:
    _shutting_down.set()


def hook_signals() -> bool:
    """Chain :func:`begin_shutdown` in front of the installed SIGTERM / SIGINT handlers.

    Returns False (and does nothing) outside the main thread, where signals cannot be handled
    (an app under a test client)."""
    if threading.current_thread() is not threading.main_thread():
        return False
    for sig in SIGNALS:
        previous = signal.getsignal(sig)

        def handler(signum: int, frame: FrameType | None, previous: Any = previous) -> None:
            begin_shutdown()
            if callable(previous):
                previous(signum, frame)
            elif previous == signal.SIG_DFL:
                signal.signal(signum, signal.SIG_DFL)
                signal.raise_signal(signum)

        signal.signal(sig, handler)
    return True


__all__ = ["begin_shutdown", "hook_signals", "shutting_down"]
