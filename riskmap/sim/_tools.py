"""Where the SUMO binaries and tools live, and how they are run (subprocesses, seeded, quiet).

Everything comes from the ``eclipse-sumo`` wheel of the ``sim`` extra: binaries under
``sumo.SUMO_HOME/bin``, Python tools (``randomTrips.py``) under ``sumo.SUMO_HOME/tools``, run with
the interpreter of this process (the venv's python).
"""

from __future__ import annotations

import contextlib
import io
import os
import subprocess
import sys
from functools import cache
from pathlib import Path
from types import ModuleType
from typing import cast


class SimError(RuntimeError):
    """A SUMO tool failed or produced something unusable; the message names the step."""


@cache
def sumo_home() -> Path:
    """``sumo.SUMO_HOME`` of the installed eclipse-sumo wheel (raises SimError without it)."""
    try:
        import sumo
    except ImportError as exc:  # pragma: no cover - depends on the environment
        raise SimError("eclipse-sumo is not installed (pip install 'riskmap[sim]')") from exc
    return Path(sumo.SUMO_HOME)


def binary(name: str) -> Path:
    """Path of a SUMO binary (``netgenerate``, ``netconvert``, ``sumo``, ``duarouter``)."""
    path = sumo_home() / "bin" / name
    if not path.exists():
        raise SimError(f"SUMO binary {name!r} not found at {path}")
    return path


def tool(name: str) -> Path:
    """Path of a SUMO Python tool under ``SUMO_HOME/tools`` (e.g. ``randomTrips.py``)."""
    path = sumo_home() / "tools" / name
    if not path.exists():
        raise SimError(f"SUMO tool {name!r} not found at {path}")
    return path


def tool_env() -> dict[str, str]:
    """The environment for SUMO subprocesses: SUMO_HOME set, its bin folder first on PATH."""
    env = dict(os.environ)
    env["SUMO_HOME"] = str(sumo_home())
    env["PATH"] = f"{sumo_home() / 'bin'}{os.pathsep}{env.get('PATH', '')}"
    return env


def run(args: list[str | Path], what: str, cwd: Path) -> None:
    """Run one SUMO command to completion; SimError with its stderr tail if it fails."""
    proc = subprocess.run(
        [str(a) for a in args], cwd=cwd, env=tool_env(), capture_output=True, text=True
    )
    if proc.returncode != 0:
        tail = (proc.stderr or proc.stdout)[-2000:]
        raise SimError(f"{what} failed (exit {proc.returncode}): {tail}")


def start(args: list[str | Path], cwd: Path) -> subprocess.Popen[str]:
    """Start one SUMO command without waiting (see :func:`wait`)."""
    return subprocess.Popen(
        [str(a) for a in args],
        cwd=cwd,
        env=tool_env(),
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )


def wait(proc: subprocess.Popen[str], what: str) -> None:
    """Wait for a command from :func:`start`; SimError with its stderr tail if it failed."""
    out, err = proc.communicate()
    if proc.returncode != 0:
        raise SimError(f"{what} failed (exit {proc.returncode}): {(err or out)[-2000:]}")


def python() -> str:
    """The interpreter that runs SUMO's Python tools (this process's, i.e. the venv's)."""
    return sys.executable


def import_libsumo() -> ModuleType:
    """Import libsumo, swallowing the pyarrow-version notice it prints on stdout."""
    with contextlib.redirect_stdout(io.StringIO()):
        import libsumo
    return cast(ModuleType, libsumo)
