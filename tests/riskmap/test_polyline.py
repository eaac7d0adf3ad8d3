"""Polyline resampling: one polyline and many at once."""

from __future__ import annotations

import numpy as np

from riskmap.geometry.polyline import arc_length, resample_polyline, resample_polylines


def test_resampling_spaces_points_equally_along_the_arc() -> None:
    pts = np.array([[0.0, 0.0], [3.0, 0.0], [3.0, 4.0]])  # 7 m, a corner at 3 m
    out = resample_polyline(pts, 8)
    np.testing.assert_allclose(out[0], [0.0, 0.0])
    np.testing.assert_allclose(out[-1], [3.0, 4.0])
    np.testing.assert_allclose(out[3], [3.0, 0.0], atol=1e-12)  # 3 m along
    np.testing.assert_allclose(np.diff(arc_length(out)), 1.0, atol=1e-12)


def test_resampling_many_polylines_matches_one_at_a_time() -> None:
    rng = np.random.default_rng(7)
    polys = [np.cumsum(rng.normal(0, 3, (k, 2)), axis=0) for k in (2, 3, 9, 40)]
    polys.append(np.vstack((polys[2], polys[2][:1])))  # closed ring
    polys.append(np.vstack((polys[1], polys[1][-1:])))  # a repeated last point
    polys.append(np.array([[1.0, 2.0]]))  # a single point
    many = resample_polylines(polys, 20)
    assert many.shape == (len(polys), 20, 2)
    for got, p in zip(many, polys, strict=True):
        np.testing.assert_allclose(got, resample_polyline(p, 20), atol=1e-9)
    assert resample_polylines([], 20).shape == (0, 20, 2)
    single = resample_polylines([np.array([[1.0, 2.0]])], 5)
    np.testing.assert_allclose(single, np.tile([1.0, 2.0], (1, 5, 1)))
