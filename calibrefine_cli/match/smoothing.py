"""Same/differ scores averaged along object tracks: a camera object and a LiDAR object that are one object in
this frame are one object in the neighbouring frames too, so a pair's logit is blended with the mean logit of
the same (camera track, LiDAR track) pair over the frames around it. One frame's occlusion or split cluster
then no longer decides its match alone.
"""

from __future__ import annotations

import numpy as np

from calibrefine_cli.geometry.tracks import build_tracks
from calibrefine_cli.io.detections import DetectionSet

Scores = dict[int, tuple[np.ndarray, np.ndarray, np.ndarray]]
TRACK_GATE_PX = 90.0  # pixels at 1920 px image width: a box center moves less than this between frames
TRACK_GATE_M = 2.5  # m: a LiDAR ground center moves less than this between frames


def logit(probabilities: np.ndarray) -> np.ndarray:
    """log(p / (1 - p)) of probabilities clipped to [1e-6, 1 - 1e-6] (finite, |logit| <= 13.8); same shape."""
    clipped = np.clip(probabilities, 1e-6, 1 - 1e-6)
    return np.asarray(np.log(clipped / (1 - clipped)))


def track_ids(
    det: DetectionSet, camera_gate_px: float, lidar_gate_m: float, min_length: int = 3
) -> tuple[np.ndarray, np.ndarray]:
    """Track index of every camera row (Nc,) and LiDAR row (Nl,) (-1: on no track of `min_length` frames).

    Camera tracks follow box centers (gate in pixels), LiDAR tracks ground centers (gate in metres)."""
    camera = np.full(len(det.camera_uv), -1, np.int64)
    lidar = np.full(len(det.lidar_xy), -1, np.int64)
    for ids, rows_of, points, gate in (
        (camera, det.camera_rows, det.camera_uv, camera_gate_px),
        (lidar, det.lidar_rows, det.lidar_xy, lidar_gate_m),
    ):
        for track, members in enumerate(build_tracks([points[r] for r in rows_of], gate, min_length)):
            for frame, index in members:
                ids[rows_of[frame][index]] = track
    return camera, lidar


def lidar_track_ids(det: DetectionSet) -> np.ndarray:
    """(Nl,) the track index of every LiDAR row: ground centers linked frame to frame within TRACK_GATE_M, every
    row on a track (a row linked to none is a track of its own): the objects of a capture."""
    ids = np.full(len(det.lidar_xy), -1, np.int64)
    for track, members in enumerate(build_tracks([det.lidar_xy[r] for r in det.lidar_rows], TRACK_GATE_M, 1)):
        for frame, index in members:
            ids[det.lidar_rows[frame][index]] = track
    return ids


def smooth_along_tracks(
    scores: Scores, camera_track: np.ndarray, lidar_track: np.ndarray, window: int, own_weight: float
) -> Scores:
    """Scores (per frame: probabilities (C, L), camera rows, LiDAR rows) with each tracked pair's logit replaced by
    own_weight x its logit + (1 - own_weight) x the mean logit of its track pair over frames f - window .. f + window.
    Pairs with an untracked side keep their score, and a pair ruled out (probability 0) stays 0 and is left out of
    its track pair's mean; window 0 returns the scores unchanged."""
    if window <= 0:
        return scores
    frames_list = list(scores)
    logits: dict[int, np.ndarray] = {}
    entry_frame, entry_key, entry_logit, entry_cell = [], [], [], []
    lidar_tracks = max(int(lidar_track.max()) + 1, 1) if len(lidar_track) else 1
    for frame in frames_list:
        probabilities, rows_c, rows_l = scores[frame]
        logits[frame] = logit(probabilities)
        a, b = camera_track[rows_c], lidar_track[rows_l]
        # a pair ruled out (probability 0: outside the prior gate, never scored) takes no part in the means
        i, j = np.nonzero((a[:, None] >= 0) & (b[None, :] >= 0) & (probabilities > 0))
        entry_frame.append(np.full(len(i), frame, np.int64))
        entry_key.append(a[i] * lidar_tracks + b[j])
        entry_logit.append(logits[frame][i, j])
        entry_cell.append(i * probabilities.shape[1] + j)
    frame_of = np.concatenate(entry_frame) if entry_frame else np.zeros(0, np.int64)
    if len(frame_of) == 0:
        return scores
    key = np.concatenate(entry_key)
    value = np.concatenate(entry_logit).astype(np.float64)
    # one sortable code per (track pair, frame); a window is a contiguous run of codes within one track pair
    span = int(frame_of.max()) + 2 * window + 2
    code = key * span + frame_of + window
    order = np.argsort(code, kind="stable")
    sorted_code = code[order]
    total = np.concatenate([[0.0], np.cumsum(value[order])])
    low = np.searchsorted(sorted_code, code - window, side="left")
    high = np.searchsorted(sorted_code, code + window, side="right")
    mean = (total[high] - total[low]) / (high - low)
    blended = own_weight * value + (1 - own_weight) * mean
    smoothed: Scores = {}
    offset = 0
    for index, frame in enumerate(frames_list):
        probabilities, rows_c, rows_l = scores[frame]
        count = len(entry_cell[index])
        frame_logits = logits[frame].copy().reshape(-1)
        frame_logits[entry_cell[index]] = blended[offset : offset + count]
        offset += count
        result = 1.0 / (1.0 + np.exp(-frame_logits.reshape(probabilities.shape)))
        # keep exact zeros and ones of the input (a pair ruled out stays ruled out)
        result = np.where(probabilities <= 0, 0.0, np.where(probabilities >= 1, 1.0, result))
        smoothed[frame] = (result.astype(probabilities.dtype), rows_c, rows_l)
    return smoothed
