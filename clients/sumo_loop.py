"""Closed-loop driving in SUMO through the planning service: the command line
``python -m clients.sumo_loop`` and the names of :mod:`clients.closed_loop` (kept here for
callers of the former single module)."""

from __future__ import annotations

import sys

from clients.closed_loop import *  # noqa: F403
from clients.closed_loop import __all__  # noqa: F401
from clients.closed_loop.cli import main

if __name__ == "__main__":
    sys.exit(main())
