"""The multi-circle footprint of a vehicle (paper III-D).

A box of length L and width W is covered by ``n`` equal circles whose centres lie on the box's
long axis: n = ceil(L / W) (at least 1, at most ``MAX_CIRCLES``: a needle-thin box is not
measured with thousands of circles), centres at offsets ``-L/2 + L/(2n) * (2i + 1)`` from the
box centre, radius ``sqrt((L / (2n))^2 + (W / 2)^2)``, so the union of the circles contains the
box. Distances measured with the footprint are distances from the circles' boundaries.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from riskmap.types import NDArrayF64

MAX_CIRCLES = 8


@dataclass(frozen=True)
class CircleFootprint:
    """Circles covering a box: ``offsets`` (n,) along the heading from the centre, ``radius``."""

    offsets: NDArrayF64
    radius: float
    length: float
    width: float

    @classmethod
    def for_box(cls, length: float, width: float) -> CircleFootprint:
        n = min(max(1, math.ceil(length / max(width, 1e-3) - 1e-9)), MAX_CIRCLES)
        half = length / (2 * n)
        offsets = -length / 2 + half * (2 * np.arange(n) + 1)
        return cls(offsets=offsets, radius=math.hypot(half, width / 2), length=length, width=width)

    def centres(self, xy: NDArrayF64, yaw: NDArrayF64) -> NDArrayF64:
        """Circle centres for poses xy (..., 2), yaw (...,) -> (..., n, 2), same frame."""
        c, s = np.cos(yaw)[..., None], np.sin(yaw)[..., None]
        return np.stack(
            (xy[..., None, 0] + self.offsets * c, xy[..., None, 1] + self.offsets * s), axis=-1
        )
