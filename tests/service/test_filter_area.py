"""The area constraint: polygons, projection, and filtered positions that never leave it."""

from __future__ import annotations

import numpy as np
import pytest

from service.area import Area
from service.kalman import KalmanConfig, TrackFilter

L_SHAPE = Area(((0, 0), (2, 0), (2, 1), (1, 1), (1, 2), (0, 2)))


def test_box_and_concave_polygon_contain() -> None:
    box = Area.box(-1.0, 2.0, 1.0, 3.0)
    assert box.contains(0.0, 2.5) and box.contains(1.0, 3.0)  # the boundary is inside
    assert not box.contains(1.01, 2.5)
    assert L_SHAPE.contains(0.5, 1.5) and not L_SHAPE.contains(1.5, 1.5)  # the notch


def test_projection_is_the_nearest_boundary_point() -> None:
    box = Area.box(0.0, 0.0, 1.0, 1.0)
    assert box.project(0.5, 0.5) == (0.5, 0.5)
    assert box.project(2.0, 0.5) == pytest.approx((1.0, 0.5))
    assert box.project(-1.0, -2.0) == pytest.approx((0.0, 0.0))
    assert L_SHAPE.project(1.6, 1.4) == pytest.approx((1.6, 1.0))  # out of the notch, down


@pytest.mark.parametrize(
    "vertices", [((0, 0), (1, 0)), ((0, 0), (1, 1), (2, 2)), ((0, 0), (1, 0), (float("nan"), 1))]
)
def test_degenerate_areas_refused(vertices: tuple[tuple[float, float], ...]) -> None:
    with pytest.raises(ValueError):
        Area(vertices)


def test_filtered_positions_stay_inside() -> None:
    rng = np.random.default_rng(3)
    area = Area.box(0.0, 0.0, 1.0, 1.0)
    f = TrackFilter(KalmanConfig(), 0.3**2 * np.eye(2), area=area)
    for k in range(200):
        truth = np.array([0.95, 0.5 + 0.4 * np.sin(0.05 * k)])  # hugging the right wall
        r = f.step(truth + rng.normal(0.0, 0.3, 2), 0.2 * k)
        assert area.contains(float(r.x[0]), float(r.x[1]))
