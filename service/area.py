"""The area a robot moves in: a convex or concave polygon (a box is four corners), in metres.

A filtered position outside the area is projected onto its nearest point inside (the estimate
projection of a constrained Kalman filter): the robot cannot be where the walls are, so the
projection can only bring the estimate closer to the truth when the area is right.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Area:
    """A simple polygon, vertices ``[[x, y], ...]`` in order (either orientation), metres."""

    vertices: tuple[tuple[float, float], ...]

    def __post_init__(self) -> None:
        v = np.asarray(self.vertices, dtype=float)
        if v.ndim != 2 or v.shape[1] != 2 or len(v) < 3:
            raise ValueError("an area needs at least three [x, y] vertices")
        if not np.isfinite(v).all():
            raise ValueError("area vertices must be finite")
        if abs(_signed_area(v)) < 1e-12:
            raise ValueError("the area's vertices enclose no surface")

    @classmethod
    def box(cls, x_min: float, y_min: float, x_max: float, y_max: float) -> Area:
        if not (x_max > x_min and y_max > y_min):
            raise ValueError(f"a box needs min < max, got x {x_min}..{x_max}, y {y_min}..{y_max}")
        return cls(((x_min, y_min), (x_max, y_min), (x_max, y_max), (x_min, y_max)))

    def contains(self, x: float, y: float) -> bool:
        """Inside or on the boundary (even-odd ray casting)."""
        v = self.vertices
        inside = False
        j = len(v) - 1
        for i in range(len(v)):
            (xi, yi), (xj, yj) = v[i], v[j]
            if (yi > y) != (yj > y) and x < (xj - xi) * (y - yi) / (yj - yi) + xi:
                inside = not inside
            j = i
        return inside or self._nearest_on_boundary(x, y)[1] < 1e-12

    def _nearest_on_boundary(self, x: float, y: float) -> tuple[tuple[float, float], float]:
        best, best_d2 = (x, y), float("inf")
        v = self.vertices
        for i in range(len(v)):
            (ax, ay), (bx, by) = v[i - 1], v[i]
            dx, dy = bx - ax, by - ay
            u = ((x - ax) * dx + (y - ay) * dy) / (dx * dx + dy * dy)
            u = min(1.0, max(0.0, u))
            px, py = ax + u * dx, ay + u * dy
            d2 = (x - px) ** 2 + (y - py) ** 2
            if d2 < best_d2:
                best, best_d2 = (px, py), d2
        return best, best_d2

    def project(self, x: float, y: float) -> tuple[float, float]:
        """(x, y) itself when inside, else the nearest point of the boundary."""
        if self.contains(x, y):
            return x, y
        return self._nearest_on_boundary(x, y)[0]


def _signed_area(v: np.ndarray) -> float:
    x, y = v[:, 0], v[:, 1]
    return float(0.5 * (x @ np.roll(y, -1) - y @ np.roll(x, -1)))
