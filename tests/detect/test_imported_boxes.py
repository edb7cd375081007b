"""Bring-your-own LiDAR boxes are detections however few points fall inside them."""

from __future__ import annotations

import numpy as np
import pytest

from calibrefine_cli.detect.lidar import clusters_from_boxes


@pytest.mark.parametrize("inside", [0, 1, 3])
def test_a_box_with_few_points_is_kept_with_its_own_center_and_size(inside: int) -> None:
    rng = np.random.default_rng(0)
    far = rng.uniform(30, 40, (50, 5))  # points nowhere near the box
    near = np.column_stack(
        [rng.uniform(9.8, 10.2, (inside, 2)), np.full(inside, -4.0), np.full(inside, 20.0), np.zeros(inside)]
    )
    cloud = np.vstack([far, near])
    box = (np.array([10.0, 2.0, -4.2]), np.array([1.5, 4.5, 1.6]), 0.3, "car", 0.9)
    clusters = clusters_from_boxes(cloud, [box], 64, rng)
    assert len(clusters.counts) == 1 and clusters.counts[0] == 0  # x 10, y 2: the near points lie at y ~ 10
    box = (np.array([10.0, 10.0, -4.2]), np.array([1.5, 4.5, 1.6]), 0.3, "car", 0.9)
    clusters = clusters_from_boxes(cloud, [box], 64, rng)
    assert clusters.counts[0] == inside
    np.testing.assert_allclose(clusters.centers[0], [10.0, 10.0, -4.2])
    np.testing.assert_allclose(clusters.footprints[0], [10.0, 10.0])
    np.testing.assert_allclose(clusters.extents[0], [4.5, 1.5, 1.6])
    assert clusters.samples.shape == (1, 64, 4) and clusters.labels[0] == "car"
    if inside == 0:
        assert not clusters.samples.any() and clusters.intensity[0, 0] == 0.0
    else:
        assert clusters.intensity[0, 0] == pytest.approx(20.0)
