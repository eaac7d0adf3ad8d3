"""Polygons: the enclosing polygon of supporting lines, and signed distances."""

from __future__ import annotations

import numpy as np
import pytest

from riskmap.context import ContextLimits, DrivingContext
from riskmap.geometry.polygon import enclosing_polygon, signed_distance
from riskmap.synthetic import straight_road


def test_enclosing_polygon_contains_the_points_and_hugs_a_circle() -> None:
    ang = np.linspace(0.0, 2 * np.pi, 2000, endpoint=False)
    circle = np.column_stack((10.0 + 2.0 * np.cos(ang), -3.0 + 2.0 * np.sin(ang)))
    poly = enclosing_polygon(circle, 32)
    assert poly.shape == (32, 2)
    d = signed_distance(circle, np.broadcast_to(poly, (len(circle), 32, 2)))
    assert np.all(d <= 1e-9)  # every point inside (or on) the 32-gon
    # no farther out than the circumscribed 32-gon: r (1 / cos(pi / 32) - 1) = 9.7 mm
    r_vertex = np.linalg.norm(poly - [10.0, -3.0], axis=1)
    assert r_vertex.max() == pytest.approx(2.0 / np.cos(np.pi / 32), abs=1e-5)
    # counter-clockwise: positive shoelace area, close to the circle's
    x, y = poly[:, 0], poly[:, 1]
    area = 0.5 * np.sum(x * np.roll(y, -1) - np.roll(x, -1) * y)
    assert np.pi * 4.0 < area < np.pi * 4.0 * 1.01


def test_enclosing_polygon_fills_a_concave_outline() -> None:
    ell = np.array([[0, 0], [4, 0], [4, 1], [1, 1], [1, 4], [0, 4]], dtype=float)
    poly = enclosing_polygon(ell, 16)
    inner = np.array([[2.0, 2.0]])  # in the L's notch: inside the hull, outside the L
    assert signed_distance(inner, ell[None])[0] > 0
    assert signed_distance(inner, poly[None])[0] < 0
    assert np.all(signed_distance(ell, np.broadcast_to(poly, (6, 16, 2))) <= 1e-9)


def test_context_replaces_a_many_vertex_obstacle_with_a_warning() -> None:
    doc = straight_road(lanes=1, obstacles=[(30.0, 0.0, 4.0, 2.0)])
    ang = np.linspace(0.0, 2 * np.pi, 500, endpoint=False)
    doc["map"]["static_obstacles"].append(
        {"id": "round", "polygon": np.column_stack((50 + np.cos(ang), np.sin(ang))).tolist()}
    )
    ctx = DrivingContext.from_request(doc, ContextLimits(max_obstacle_vertices=24))
    assert [len(p) for p in ctx.obstacles] == [4, 24]  # the box is kept as it is
    assert any("static_obstacles.1: 500 vertices" in w for w in ctx.warnings)
