"""Rigid transforms in the plane (SE(2)).

A pose ``(x, y, yaw)`` of frame B expressed in frame A maps points from B into A:
``p_A = R(yaw) @ p_B + (x, y)``. The planner works in the ego frame at t = 0 (origin at the ego's
box centre, +x along its heading); requests and answers are in the client's map frame.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from riskmap.types import NDArrayF64


def wrap_angle(a: NDArrayF64 | float) -> NDArrayF64:
    """Wrap angles into [-pi, pi).

    Args:
        a: angles, rad, any shape (a float is a 0-d array).

    Returns:
        the wrapped angles, rad, the shape of ``a``.
    """
    return (np.asarray(a, dtype=np.float64) + np.pi) % (2.0 * np.pi) - np.pi


@dataclass(frozen=True)
class SE2:
    """Pose of a child frame in a parent frame: translation (m) and yaw (rad, CCW)."""

    x: float
    y: float
    yaw: float

    def inverse(self) -> SE2:
        c, s = np.cos(self.yaw), np.sin(self.yaw)
        return SE2(-(c * self.x + s * self.y), s * self.x - c * self.y, -self.yaw)

    def transform_points(self, pts: NDArrayF64) -> NDArrayF64:
        """Map points (..., 2) from the child frame into the parent frame (metres)."""
        pts = np.asarray(pts, dtype=np.float64)
        c, s = np.cos(self.yaw), np.sin(self.yaw)
        x, y = pts[..., 0], pts[..., 1]
        return np.stack((c * x - s * y + self.x, s * x + c * y + self.y), axis=-1)

    def inverse_transform_points(self, pts: NDArrayF64) -> NDArrayF64:
        """Map points (..., 2) from the parent frame into the child frame (metres).

        The translation is subtracted before rotating, so map coordinates in the thousands of
        metres keep their precision in float64.
        """
        pts = np.asarray(pts, dtype=np.float64)
        c, s = np.cos(self.yaw), np.sin(self.yaw)
        dx, dy = pts[..., 0] - self.x, pts[..., 1] - self.y
        return np.stack((c * dx + s * dy, -s * dx + c * dy), axis=-1)

    def rotate_vectors(self, v: NDArrayF64) -> NDArrayF64:
        """Rotate free vectors (..., 2) (velocities) from the child into the parent frame."""
        v = np.asarray(v, dtype=np.float64)
        c, s = np.cos(self.yaw), np.sin(self.yaw)
        return np.stack((c * v[..., 0] - s * v[..., 1], s * v[..., 0] + c * v[..., 1]), axis=-1)

    def inverse_rotate_vectors(self, v: NDArrayF64) -> NDArrayF64:
        """Rotate free vectors (..., 2) from the parent into the child frame."""
        v = np.asarray(v, dtype=np.float64)
        c, s = np.cos(self.yaw), np.sin(self.yaw)
        return np.stack((c * v[..., 0] + s * v[..., 1], -s * v[..., 0] + c * v[..., 1]), axis=-1)
