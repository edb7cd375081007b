"""Scores averaged along tracks: one frame's wrong preference is outvoted by the frames around it."""

from __future__ import annotations

import numpy as np

from calibrefine_cli.io.detections import DetectionSet
from calibrefine_cli.match.smoothing import smooth_along_tracks, track_ids
from calibrefine_cli.match.train import select_matches


def two_objects(frames: int) -> DetectionSet:
    """Two objects moving side by side, each seen by both sensors in every frame (rows frame-major)."""
    uv = np.array([[[500.0 + 10 * f, 400.0], [700.0 + 10 * f, 400.0]] for f in range(frames)]).reshape(-1, 2)
    xy = np.array([[[20.0 + 0.5 * f, -2.0], [20.0 + 0.5 * f, 2.0]] for f in range(frames)]).reshape(-1, 2)
    rows = [np.array([2 * f, 2 * f + 1]) for f in range(frames)]
    return DetectionSet(
        frames, rows, rows, uv, np.zeros((0, 4)), xy, np.column_stack([xy, np.zeros(len(xy))]), (1920, 1080)
    )


def test_a_single_swapped_frame_is_outvoted_by_its_track() -> None:
    frames = 9
    det = two_objects(frames)
    camera_track, lidar_track = track_ids(det, 90.0, 2.5)
    assert len(set(camera_track)) == 2 and len(set(lidar_track)) == 2 and (camera_track >= 0).all()
    right = np.array([[0.9, 0.2], [0.2, 0.9]])
    scores = {f: (right.copy(), det.camera_rows[f], det.lidar_rows[f]) for f in range(frames)}
    scores[4] = (np.array([[0.3, 0.8], [0.8, 0.3]]), det.camera_rows[4], det.lidar_rows[4])  # swapped
    assert sorted(select_matches(scores[4][0], 0.5)) == [(0, 1), (1, 0)]
    smoothed = smooth_along_tracks(scores, camera_track, lidar_track, window=3, own_weight=0.3)
    assert sorted(select_matches(smoothed[4][0], 0.5)) == [(0, 0), (1, 1)]
    # frames far from the swap keep their preference, and window 0 changes nothing
    assert sorted(select_matches(smoothed[0][0], 0.5)) == [(0, 0), (1, 1)]
    unchanged = smooth_along_tracks(scores, camera_track, lidar_track, window=0, own_weight=0.3)
    assert np.array_equal(unchanged[4][0], scores[4][0])


def test_untracked_detections_and_ruled_out_pairs_keep_their_scores() -> None:
    det = two_objects(4)
    camera_track, lidar_track = track_ids(det, 90.0, 2.5)
    camera_track[det.camera_rows[2][1]] = -1  # camera object 1 of frame 2 on no track
    scores = {
        f: (np.array([[0.9, 0.0], [0.1, 0.6]]), det.camera_rows[f], det.lidar_rows[f]) for f in range(4)
    }
    scores[2] = (np.array([[0.9, 0.0], [0.4, 0.2]]), det.camera_rows[2], det.lidar_rows[2])
    smoothed = smooth_along_tracks(scores, camera_track, lidar_track, window=2, own_weight=0.3)
    assert np.allclose(smoothed[2][0][1], [0.4, 0.2])  # untracked row unchanged
    assert all(smoothed[f][0][0, 1] == 0.0 for f in range(4))  # a zero (ruled out) stays zero


def test_a_pair_ruled_out_in_some_frames_is_averaged_over_the_frames_it_was_scored_in() -> None:
    """Outside the prior gate a pair is not scored (probability 0): those frames do not drag its track mean."""
    det = two_objects(5)
    camera_track, lidar_track = track_ids(det, 90.0, 2.5)
    scores = {
        f: (np.array([[0.9, 0.2], [0.2, 0.9]]), det.camera_rows[f], det.lidar_rows[f]) for f in range(5)
    }
    for f in (0, 1):
        scores[f] = (np.array([[0.0, 0.2], [0.2, 0.9]]), det.camera_rows[f], det.lidar_rows[f])
    smoothed = smooth_along_tracks(scores, camera_track, lidar_track, window=4, own_weight=0.3)
    assert np.isclose(smoothed[4][0][0, 0], 0.9)  # the mean of the three scored frames, all 0.9
    assert smoothed[0][0][0, 0] == 0.0 and smoothed[1][0][0, 0] == 0.0
