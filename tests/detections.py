"""Detection sets for the tests, built from per-frame arrays."""

from __future__ import annotations

import numpy as np

from calibrefine_cli.io.detections import DetectionSet


def detection_set(
    camera_uv: list[np.ndarray],
    lidar_xy: list[np.ndarray],
    image_size: tuple[int, int] = (1920, 1080),
    camera_boxes: list[np.ndarray] | None = None,
    lidar_heights: list[np.ndarray] | None = None,
) -> DetectionSet:
    """A DetectionSet of per-frame camera centers (C, 2) px and LiDAR centers (L, 2) m, optionally with the
    boxes (C, 4) px and object heights (L,) m; rows are numbered frame after frame."""
    camera_rows, lidar_rows = [], []
    camera_count = lidar_count = 0
    for uv, xy in zip(camera_uv, lidar_xy, strict=True):
        camera_rows.append(np.arange(len(uv)) + camera_count)
        lidar_rows.append(np.arange(len(xy)) + lidar_count)
        camera_count += len(uv)
        lidar_count += len(xy)
    xy_all = np.vstack(lidar_xy)
    shape = np.zeros((0, 4))
    if lidar_heights is not None:
        heights = np.concatenate(lidar_heights)
        shape = np.column_stack([np.full((len(heights), 2), 4.0), heights, np.full(len(heights), 50.0)])
    return DetectionSet(
        len(camera_uv),
        camera_rows,
        lidar_rows,
        np.vstack(camera_uv),
        np.vstack(camera_boxes) if camera_boxes is not None else np.zeros((0, 4)),
        xy_all,
        np.column_stack([xy_all, np.zeros(len(xy_all))]),
        image_size,
        shape,
    )
