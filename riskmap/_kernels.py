"""Which kernels the measurements run: the compiled extension or the numpy reference.

``riskmap._kernels_c`` (C, built by ``pip install`` from ``riskmap/_kernels_c.c``; optional)
repeats the numpy arithmetic of :mod:`riskmap.measurements` exactly, in one pass without
temporaries, with an AVX2 path chosen at run time on CPUs that have it. The numpy code stays the
reference and the fallback:

- ``RISKMAP_KERNELS=numpy`` forces numpy; ``scalar`` the compiled code without AVX2; ``auto``
  (the default) the compiled code with AVX2 where the CPU has it, numpy where the extension is
  missing (no compiler at install time) or stale (built from another version of the source).
- :func:`status` says which is in use and why (the service logs it at start-up, shows it in
  ``/v1/model`` and as the ``riskmap_kernels_info`` metric).
- :func:`use` switches in-process (tests and benchmarks compare the backends side by side).
"""

from __future__ import annotations

import contextlib
import os
from collections.abc import Iterator
from types import ModuleType
from typing import Any

ENV_VAR = "RISKMAP_KERNELS"
CHOICES = ("auto", "numpy", "scalar", "avx2")
EXPECTED_VERSION = 7  # KERNELS_VERSION in riskmap/_kernels_c.c


def _load() -> tuple[ModuleType | None, str]:
    try:
        from riskmap import _kernels_c  # type: ignore[attr-defined]
    except ImportError as exc:
        return None, f"the compiled extension is not installed ({exc})"
    version = getattr(_kernels_c, "VERSION", None)
    if version != EXPECTED_VERSION:
        return None, (
            f"the compiled extension is stale (version {version}, this code needs "
            f"{EXPECTED_VERSION}): reinstall with pip install -e ."
        )
    return _kernels_c, "compiled extension loaded"


_EXT, _LOAD_NOTE = _load()
_state: dict[str, Any] = {}


def _resolve(choice: str) -> None:
    """Set the backend for ``choice`` (one of ``CHOICES``)."""
    if choice not in CHOICES:
        raise ValueError(f"{ENV_VAR} must be one of {', '.join(CHOICES)}; got {choice!r}")
    features = _EXT.cpu_features() if _EXT is not None else {}
    if choice == "numpy":
        backend, why = "numpy", f"{ENV_VAR}=numpy"
    elif _EXT is None:
        backend, why = "numpy", _LOAD_NOTE
    elif choice == "scalar":
        backend, why = "c-scalar", f"{ENV_VAR}=scalar"
    elif features.get("compiled_avx2") and features.get("avx2"):
        backend, why = "c-avx2", "compiled extension, AVX2 detected at run time"
    elif choice == "avx2":
        raise RuntimeError(f"{ENV_VAR}=avx2, but this build or CPU has no AVX2 ({features})")
    else:
        backend, why = "c-scalar", "compiled extension, no AVX2 on this CPU or build"
    _state.clear()
    _state.update(choice=choice, backend=backend, reason=why, cpu=features)


_resolve(os.environ.get(ENV_VAR, "auto").strip().lower() or "auto")


def backend() -> str:
    """``"c-avx2"``, ``"c-scalar"`` or ``"numpy"``."""
    return str(_state["backend"])


def compiled() -> ModuleType | None:
    """The extension module when a compiled backend is in use, else None."""
    return _EXT if _state["backend"] != "numpy" else None


def simd() -> bool:
    """Whether the compiled kernels take their AVX2 path."""
    return bool(_state["backend"] == "c-avx2")


def status() -> dict[str, Any]:
    """``{"backend", "choice", "reason", "cpu", "extension"}``: what runs and why."""
    return {**_state, "extension": _LOAD_NOTE if _EXT is None else "loaded"}


@contextlib.contextmanager
def use(choice: str) -> Iterator[str]:
    """Run a block with another backend (``CHOICES``); yields the backend in use."""
    before = _state["choice"]
    _resolve(choice)
    try:
        yield backend()
    finally:
        _resolve(before)


__all__ = ["CHOICES", "ENV_VAR", "backend", "compiled", "simd", "status", "use"]
