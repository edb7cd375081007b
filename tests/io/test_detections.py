"""The detect tables' per-frame view: the weight of box centers the image border cuts."""

from __future__ import annotations

import numpy as np

from calibrefine_cli.io.detections import DetectionSet


def test_a_box_cut_by_an_image_edge_has_no_weight_across_that_edge() -> None:
    boxes = np.array(
        [
            [100.0, 100.0, 200.0, 200.0],  # inside
            [0.0, 100.0, 50.0, 200.0],  # left edge
            [600.0, 100.0, 639.0, 200.0],  # right edge (x = width - 1)
            [100.0, 300.0, 200.0, 359.0],  # bottom edge
            [100.0, 1.5, 200.0, 40.0],  # 1.5 px from the top
            [3.5, 3.5, 635.0, 355.0],  # 3.5 px from every edge: not cut at a 2 px margin
        ]
    )
    uv = np.column_stack([boxes[:, [0, 2]].mean(1), boxes[:, [1, 3]].mean(1)])
    det = DetectionSet(
        frames=2,
        camera_rows=[np.array([0, 1, 2]), np.array([3, 4, 5])],
        lidar_rows=[np.array([0]), np.array([1])],
        camera_uv=uv,
        camera_boxes=boxes,
        lidar_xy=np.zeros((2, 2)),
        lidar_xyz=np.zeros((2, 3)),
        image_size=(640, 360),
    )
    # u weight 0 where a side edge cuts the box, v weight 0 where the top or bottom edge does
    np.testing.assert_array_equal(det.center_weights(2.0), [[1, 1], [0, 1], [0, 1], [1, 0], [1, 0], [1, 1]])
    np.testing.assert_array_equal(det.center_weights(4.0)[5], [0, 0])
