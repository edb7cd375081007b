"""Footprint completion: the ground center of an object from the part of it a LiDAR sees.

A LiDAR sees only the faces of an object that face the sensor, so the minimum-area rectangle of a cluster's
points is shorter than the object and its center lies toward the sensor (on the simulator's default site by
0.45 m on average, 0.95 m for trucks). Along a track the object shows more of itself as it moves. Its length and
width are taken as a high percentile of the visible extents along and across its heading (the direction of the
track's motion), and each frame's visible extent is then extended away from the sensor to that size.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from calibrefine_cli.geometry.tracks import build_tracks


def complete_footprints(
    rect_xy: np.ndarray,
    points_xy: np.ndarray | Callable[[np.ndarray], np.ndarray],
    frame_rows: list[np.ndarray],
    track_gate_m: float = 2.5,
    min_track: int = 3,
    heading_span: int = 3,
    min_motion_m: float = 0.5,
    size_percentile: float = 75.0,
) -> np.ndarray:
    """(N, 2) float64 completed footprint centers, m, LiDAR frame (the sensor at the origin).

    rect_xy: (N, 2) centers of the clusters' minimum-area rectangles, m.
    points_xy: (N, K, 2) a sample of each cluster's points (x, y), m; or a function of row indices (M,)
    returning their (M, K, 2) samples (so a long bag's samples need not be in memory at once).
    frame_rows: per frame, the rows of rect_xy detected in that frame.
    The heading at a track position is the direction of the track's displacement over +-heading_span
    frames; where that is shorter than min_motion_m (a waiting car) the cluster keeps its rectangle center,
    as do clusters on no track of at least min_track frames.
    """
    completed = np.array(rect_xy, dtype=np.float64, copy=True)
    tracks = build_tracks([rect_xy[rows] for rows in frame_rows], track_gate_m, min_track)
    for track in tracks:
        rows = np.array([frame_rows[frame][index] for frame, index in track])
        centers = rect_xy[rows]
        last = len(rows) - 1
        ahead = centers[np.minimum(np.arange(len(rows)) + heading_span, last)]
        behind = centers[np.maximum(np.arange(len(rows)) - heading_span, 0)]
        motion = ahead - behind
        length = np.linalg.norm(motion, axis=1)
        moving = length >= min_motion_m
        if moving.sum() < 2:
            continue
        along = motion[moving] / length[moving, None]  # (M, 2) unit heading
        across = np.column_stack([-along[:, 1], along[:, 0]])
        points = points_xy(rows[moving]) if callable(points_xy) else points_xy[rows[moving]]  # (M, K, 2)
        on_along = np.einsum("mkd,md->mk", points, along)
        on_across = np.einsum("mkd,md->mk", points, across)
        low = np.column_stack([on_along.min(1), on_across.min(1)])  # (M, 2) visible extent, near/far edges
        high = np.column_stack([on_along.max(1), on_across.max(1)])
        visible = high - low
        size = np.maximum(np.percentile(visible, size_percentile, axis=0)[None, :], visible)
        # the sensor (origin) lies on the low side of an axis when the object's center is on its high side
        center_on_axes = np.column_stack(
            [np.einsum("md,md->m", centers[moving], along), np.einsum("md,md->m", centers[moving], across)]
        )
        position = np.where(center_on_axes > 0, low + size / 2, high - size / 2)
        completed[rows[moving]] = position[:, :1] * along + position[:, 1:] * across
    return completed
