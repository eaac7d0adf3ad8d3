"""Where numbers come from: the machine a benchmark, a dataset or an evaluation ran on, and the
summary of a list of timings. One implementation for ``bench/``, the closed-loop report, the
dataset manifest and the evaluation (they had their own copies)."""

from __future__ import annotations

import os
import platform
import sys
from collections.abc import Sequence
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np

from riskmap import _kernels


def cpu_model() -> str:
    """The processor's model name: ``platform.processor()``, or the ``model name`` of
    /proc/cpuinfo where that is empty or only the architecture."""
    name = platform.processor()
    if name and name not in ("x86_64", "aarch64", "arm64", "i386"):
        return name
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.lower().startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return name or platform.machine()


def memory_gib() -> float | None:
    """Total memory (GiB) from /proc/meminfo, None where there is none."""
    try:
        for line in Path("/proc/meminfo").read_text().splitlines():
            if line.startswith("MemTotal"):
                return round(int(line.split()[1]) / 2**20, 1)
    except (OSError, ValueError, IndexError):
        pass
    return None


def machine_info() -> dict[str, Any]:
    """The machine and software the numbers come from (JSON-ready).

    Keys: ``platform``, ``machine`` (architecture), ``processor`` (model name), ``cpu_count``,
    ``usable_cpus`` (this process's affinity), ``memory_gib``, ``python``, ``numpy``,
    ``kernels`` (:func:`riskmap._kernels.status`: compiled or numpy), ``load_avg_1_5_15`` (now:
    above the CPU count, other jobs share the machine), ``date`` (UTC, ISO 8601).
    """
    affinity = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else None
    load = [round(x, 2) for x in os.getloadavg()] if hasattr(os, "getloadavg") else None
    return {
        "platform": platform.platform(),
        "machine": platform.machine(),
        "processor": cpu_model(),
        "cpu_count": os.cpu_count(),
        "usable_cpus": affinity,
        "memory_gib": memory_gib(),
        "python": sys.version.split()[0],
        "numpy": np.__version__,
        "kernels": _kernels.status(),
        "load_avg_1_5_15": load,
        "date": datetime.now(UTC).isoformat(timespec="seconds"),
    }


def describe_machine(info: dict[str, Any] | None = None) -> str:
    """One line for a report: CPUs, processor, platform, Python (of ``info`` or this machine)."""
    m = machine_info() if info is None else info
    return (
        f"{m['cpu_count']} CPUs ({m['processor']}), no GPU, {m['platform']}, Python {m['python']}"
    )


def latency_summary(ms: Sequence[float]) -> dict[str, float]:
    """p50 / p90 / p99 / max / mean of timings ``ms`` (N,) in milliseconds, and their count."""
    a = np.asarray(ms, dtype=np.float64)
    p50, p90, p99 = np.percentile(a, [50, 90, 99])
    return {
        "p50_ms": float(p50),
        "p90_ms": float(p90),
        "p99_ms": float(p99),
        "max_ms": float(a.max()),
        "mean_ms": float(a.mean()),
        "runs": len(a),
    }
