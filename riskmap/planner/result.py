"""The outcome of one planning cycle (ego frame)."""

from __future__ import annotations

from dataclasses import dataclass, field

from riskmap.cost import CostBreakdown
from riskmap.lattice import (
    Lattice,
)
from riskmap.measurements import Measurements
from riskmap.types import NDArrayBool, NDArrayF64


@dataclass
class PlanResult:
    """The outcome of one cycle, ego frame.

    Attributes:
        trajectory: (30, 6) [t, x, y, yaw, v, a] at t = 0.1 ... 3.0.
        selected_index: index into the samples, -1 for the fallback stop.
        status: "ok" or "fallback" (the service adds "degraded").
        valid: (S,) bool, samples passing feasibility and the hard constraints.
        exclusions: count of samples excluded by each reason.
    """

    lattice: Lattice
    measurements: Measurements
    costs: CostBreakdown
    valid: NDArrayBool
    selected_index: int
    status: str
    trajectory: NDArrayF64
    exclusions: dict[str, int]
    warnings: list[str] = field(default_factory=list)
    timing_ms: dict[str, float] = field(default_factory=dict)
