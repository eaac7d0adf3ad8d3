"""CircleFootprint: the circles cover the box, and their count is bounded."""

from __future__ import annotations

import numpy as np
import pytest

from riskmap.geometry.footprint import MAX_CIRCLES, CircleFootprint


@pytest.mark.parametrize(
    ("length", "width", "circles"),
    [(4.8, 2.0, 3), (2.0, 2.0, 1), (0.5, 0.5, 1), (12.0, 2.5, 5), (4.8, 1e-320, MAX_CIRCLES)],
)
def test_circles_cover_the_box(length: float, width: float, circles: int) -> None:
    fp = CircleFootprint.for_box(length, width)
    assert len(fp.offsets) == circles
    # points on the box boundary and inside it, box centred at the origin heading +x
    u = np.linspace(-0.5, 0.5, 201)
    edge = np.concatenate(
        [np.column_stack((u * length, np.full_like(u, sgn * width / 2))) for sgn in (-1.0, 1.0)]
        + [np.column_stack((np.full_like(u, sgn * length / 2), u * width)) for sgn in (-1.0, 1.0)]
    )
    centres = fp.centres(np.zeros((1, 2)), np.zeros(1))[0]  # (n, 2)
    dist = np.linalg.norm(edge[:, None] - centres[None], axis=-1).min(axis=1)
    assert np.all(dist <= fp.radius + 1e-9)
    # and no wider than needed: the radius is the half diagonal of one circle's share
    assert fp.radius == pytest.approx(np.hypot(length / (2 * circles), width / 2))
