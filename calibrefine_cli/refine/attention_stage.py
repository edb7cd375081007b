"""The attention stage: build per-frame inputs, train self-supervised, keep H* only when held-out frames agree.

Frames are split: every `holdout_every`-th frame is held out. The model trains on the others; the
frame-wise H*_f (the paper's online use; corrections averaged over +- `smooth_window_frames`) and one
global H* (H times the mean normalized correction) are each compared with the iterative H on the held-out
frames' matched pairs. Each is kept only if it lowers the held-out AED by at least `keep_margin` (1 %);
otherwise the iterative H stands (frame-wise: identity corrections).

Scheduling (`every_k_frames` > 0, or decalibration flags from the refine stage): the model is
(re)trained at each update frame t on the training frames before t, warm-started from the previous
model, and predicts the frames from t to the next update; frames before the first update keep H.
"""

from __future__ import annotations

import time
from typing import Any

import numpy as np

from calibrefine_cli.config import AttentionConfig, narrowed
from calibrefine_cli.errors import DegenerateError
from calibrefine_cli.geometry.homography import aed, reprojection_errors, rmse
from calibrefine_cli.geometry.sampling import block_balance_weights
from calibrefine_cli.io.detections import DetectionSet
from calibrefine_cli.io.extract import FrameStore
from calibrefine_cli.refine.iterative import frame_matches


def build_attention_data(
    store: FrameStore, det: DetectionSet, H: np.ndarray, config: AttentionConfig, gate_px: float
) -> Any:
    """AttentionData for every frame: resized image, camera points, LiDAR points and pairs matched under H,
    with block-balance weights over the whole bag (`config.balance_block_px`, pixels at this image size)."""
    import cv2

    from calibrefine_cli.refine.attention import AttentionData, lidar_normalization

    width, height = det.image_size
    frames = det.frames
    slots_camera = max(1, min(config.tokens, max(len(r) for r in det.camera_rows)))
    slots_lidar = max(1, min(config.tokens, max(len(r) for r in det.lidar_rows)))
    size = config.image_size
    images = np.zeros((frames, 3, size, size), np.uint8)
    queries = np.zeros((frames, slots_camera, 4), np.float32)
    query_mask = np.zeros((frames, slots_camera), bool)
    lidar_xy = np.zeros((frames, slots_lidar, 2))
    lidar_z = np.zeros((frames, slots_lidar))
    key_mask = np.zeros((frames, slots_lidar), bool)
    pair_lidar = np.zeros((frames, slots_camera), np.int64)
    pair_uv = np.zeros((frames, slots_camera, 2))
    pair_mask = np.zeros((frames, slots_camera), bool)
    # decode JPEGs directly at the smallest power-of-two reduction that still covers size x size
    reduction = max([r for r in (1, 2, 4, 8) if min(width, height) // r >= size] or [1])
    for frame in range(frames):
        resized = cv2.resize(store.image(frame, reduction), (size, size), interpolation=cv2.INTER_AREA)
        images[frame] = resized[:, :, ::-1].transpose(2, 0, 1)
        camera_rows = det.camera_rows[frame][:slots_camera]
        lidar_rows = det.lidar_rows[frame][:slots_lidar]
        uv = det.camera_uv[camera_rows]
        boxes = det.camera_boxes[camera_rows] if len(det.camera_boxes) else np.zeros((len(camera_rows), 4))
        queries[frame, : len(uv), 0] = uv[:, 0] / width * 2 - 1
        queries[frame, : len(uv), 1] = uv[:, 1] / height * 2 - 1
        queries[frame, : len(uv), 2] = (boxes[:, 2] - boxes[:, 0]) / width
        queries[frame, : len(uv), 3] = (boxes[:, 3] - boxes[:, 1]) / width
        query_mask[frame, : len(uv)] = True
        lidar_xy[frame, : len(lidar_rows)] = det.lidar_xy[lidar_rows]
        lidar_z[frame, : len(lidar_rows)] = det.lidar_xyz[lidar_rows, 2]
        key_mask[frame, : len(lidar_rows)] = True
        lidar_index, camera_index = frame_matches(H, det.lidar_xy[lidar_rows], uv, gate_px)
        pair_lidar[frame, : len(lidar_index)] = lidar_index
        pair_uv[frame, : len(lidar_index)] = uv[camera_index]
        pair_mask[frame, : len(lidar_index)] = True
    pair_weight = np.zeros(pair_mask.shape)
    pair_weight[pair_mask] = block_balance_weights(
        pair_uv[pair_mask], det.image_size, config.balance_block_px
    )
    all_xy = det.lidar_xy if len(det.lidar_xy) else np.zeros((1, 2))
    return AttentionData(
        np.arange(frames),
        images,
        queries,
        query_mask,
        lidar_xy,
        lidar_z,
        key_mask,
        pair_lidar,
        pair_uv,
        pair_mask,
        det.image_size,
        lidar_normalization(all_xy),
        pair_weight,
    )


def pair_errors(data: Any, rows: np.ndarray, H_by_row: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Pixel errors (K,) of the matched pairs of `rows`, each frame under its own H (R, 3, 3), and the
    pairs' weights (K,)."""
    errors, weights = [], []
    all_weights = data.weights()
    for row, H in zip(rows, H_by_row, strict=True):
        mask = data.pair_mask[row]
        if mask.any():
            xy = data.lidar_xy[row][data.pair_lidar[row][mask]]
            errors.append(reprojection_errors(H, xy, data.pair_uv[row][mask]))
            weights.append(all_weights[row][mask])
    if not errors:
        return np.zeros(0), np.zeros(0)
    return np.concatenate(errors), np.concatenate(weights)


def weighted_aed(errors: np.ndarray, weights: np.ndarray) -> float:
    """Weighted mean of pixel errors (the block-balanced AED); nan without weight."""
    total = float(weights.sum())
    return float((errors * weights).sum() / total) if total > 0 else float("nan")


def update_frames(frames: int, every_k: int, flags: list[int]) -> list[tuple[int, str]]:
    """Frames at which the model is (re)trained, with the reason: 'end' (one update), 'every-k' or 'flag'.

    every_k <= 0: one update over the whole bag (batch use). every_k > 0 (online use): an update every
    K frames and at each decalibration flag.
    """
    if every_k <= 0:
        return [(frames, "end")]
    points = {t: "every-k" for t in range(every_k, frames, every_k)}
    for flag in flags:
        if 0 < flag < frames:
            points[int(flag)] = "flag"
    if not points:
        return [(frames, "end")]
    return sorted(points.items())


def smoothed_corrections(H: np.ndarray, framewise: np.ndarray, window: int) -> np.ndarray:
    """Frame-wise H* (F, 3, 3) whose corrections H_delta = H^-1 H* are averaged over frames f +- `window`.

    A camera or LiDAR offset that the model reads from one frame persists over the next ones, while its
    frame-to-frame scatter is noise; the mean of neighbouring corrections keeps the first and damps the second.
    Each H_delta is scaled to H_delta[2, 2] = 1 before averaging; window 0 returns `framewise` unchanged."""
    if window <= 0 or len(framewise) == 0:
        return framewise
    delta = np.linalg.inv(H)[None] @ framewise
    delta = delta / delta[:, 2:3, 2:3]
    cumulative = np.concatenate([np.zeros((1, 3, 3)), np.cumsum(delta, axis=0)])
    frames = np.arange(len(delta))
    low = np.maximum(frames - window, 0)
    high = np.minimum(frames + window + 1, len(delta))
    mean = (cumulative[high] - cumulative[low]) / (high - low)[:, None, None]
    smoothed = H[None] @ mean
    return smoothed / np.abs(smoothed[:, 2:3, 2:3])


def _train_on_schedule(
    data: Any,
    H: np.ndarray,
    config: AttentionConfig,
    gate_px: float,
    schedule: list[tuple[int, str]],
    training: np.ndarray,
    progress: Any,
) -> tuple[Any, list[dict[str, float]], list[dict[str, Any]], np.ndarray]:
    """(The model, its last training history, the updates, frame-wise H* (F, 3, 3)): at each update frame the
    model is (re)trained on the training frames before it, warm-started, and predicts up to the next update."""
    from calibrefine_cli.refine.attention import (
        AttentionModelConfig,
        AttentionSettings,
        predict_homographies,
        train_attention,
    )

    model_config = narrowed(AttentionModelConfig, config)
    settings = narrowed(AttentionSettings, config)
    frames = len(data)
    framewise = np.repeat(H[None], frames, axis=0)
    model: Any = None
    history: list[dict[str, float]] = []
    updates: list[dict[str, Any]] = []
    for index, (frame, reason) in enumerate(schedule):
        rows = np.flatnonzero(training[:frame]) if reason != "end" else np.flatnonzero(training)
        started = time.perf_counter()
        try:
            model, history = train_attention(
                data, H, model_config, settings, rows, progress, start=model, gate_px=gate_px
            )
        except DegenerateError:
            if reason == "end":
                raise
            continue  # too early in the bag for this update: the next one will have more frames
        until = schedule[index + 1][0] if index + 1 < len(schedule) else frames
        predicted_from = 0 if reason == "end" else frame
        targets = np.arange(predicted_from, until)
        framewise[targets] = predict_homographies(model, data, H, targets, config.device)
        updates.append(
            {
                "frame": int(frame),
                "reason": reason,
                "train_frames": len(rows),
                "seconds": round(time.perf_counter() - started, 2),
            }
        )
    return model, history, updates, framewise


def _judge_on_heldout(
    data: Any,
    H: np.ndarray,
    framewise: np.ndarray,
    global_H: np.ndarray,
    heldout_rows: np.ndarray,
    keep_margin: float,
) -> tuple[tuple[bool, bool], dict[str, Any]]:
    """((keep frame-wise H*, keep global H*), the held-out report): each is kept only when it lowers the
    block-balanced held-out AED of H by keep_margin."""
    base_errors, weights = pair_errors(data, heldout_rows, np.repeat(H[None], len(heldout_rows), axis=0))
    frame_errors, _ = pair_errors(data, heldout_rows, framewise[heldout_rows])
    global_errors, _ = pair_errors(data, heldout_rows, np.repeat(global_H[None], len(heldout_rows), axis=0))
    # the judge is the block-balanced held-out AED, the quantity the loss lowers; a gain within noise is no
    # gain: H* must beat H by keep_margin (a 0.07 % "gain" on 50 held-out pairs of a small bag was 3.6 %
    # worse against truth)
    bar = (1.0 - keep_margin) * weighted_aed(base_errors, weights)
    kept = (bool(weighted_aed(frame_errors, weights) < bar), bool(weighted_aed(global_errors, weights) < bar))
    report = {
        "frames": len(heldout_rows),
        "pairs": len(base_errors),
        "aed_iterative_px": aed(base_errors),
        "aed_framewise_px": aed(frame_errors),
        "aed_global_px": aed(global_errors),
        "rmse_iterative_px": rmse(base_errors),
        "rmse_framewise_px": rmse(frame_errors),
        "rmse_global_px": rmse(global_errors),
        "balanced_aed_iterative_px": weighted_aed(base_errors, weights),
        "balanced_aed_framewise_px": weighted_aed(frame_errors, weights),
        "balanced_aed_global_px": weighted_aed(global_errors, weights),
    }
    return kept, report


def refine_with_attention(
    data: Any,
    H: np.ndarray,
    config: AttentionConfig,
    gate_px: float,
    flags: list[int],
    progress: Any = None,
) -> dict[str, Any]:
    """Train on the bag itself and judge on held-out frames; returns matrices, decisions and the model."""
    from calibrefine_cli.refine.attention import predict_homographies

    frames = len(data)
    usable = data.pair_mask.any(axis=1)
    heldout = (np.arange(frames) % config.holdout_every == config.holdout_every // 2) & usable
    training = usable & ~heldout
    if int(data.pair_mask[heldout].sum()) < 5:
        raise DegenerateError(
            f"attention refinement needs matched points on held-out frames to judge H*; only {int(data.pair_mask[heldout].sum())} "
            "found; record more frames"
        )
    model, history, updates, framewise = _train_on_schedule(
        data, H, config, gate_px, update_frames(frames, config.every_k_frames, flags), training, progress
    )
    if model is None:
        raise DegenerateError("attention refinement: no update had enough matched points to train on")
    framewise = smoothed_corrections(H, framewise, config.smooth_window_frames)
    inference_started = time.perf_counter()
    all_rows = np.arange(frames)
    predicted = predict_homographies(model, data, H, all_rows, config.device)
    inference_ms = (time.perf_counter() - inference_started) * 1000 / max(frames, 1)
    theta = np.linalg.inv(H) @ predicted  # H_delta per frame
    mean_delta = theta[usable].mean(axis=0) if usable.any() else np.eye(3)
    global_H = H @ mean_delta
    global_H /= abs(global_H[2, 2])
    heldout_rows = np.flatnonzero(heldout)
    kept, report = _judge_on_heldout(data, H, framewise, global_H, heldout_rows, config.keep_margin)
    keep_framewise, keep_global = kept
    if not keep_framewise:
        framewise = np.repeat(H[None], frames, axis=0)
    return {
        "model": model,
        "history": history,
        "updates": updates,
        "framewise": framewise,
        "global_H": global_H if keep_global else H,
        "kept_framewise": bool(keep_framewise),
        "kept_global": bool(keep_global),
        "heldout": report,
        "inference_ms_per_frame": inference_ms,
    }


def attention_metrics(data: Any, outcome: dict[str, Any], train_seconds: float) -> dict[str, Any]:
    """The attention stage's metrics: the kept global H* and the frame-wise H*_f on every frame's pairs, the
    held-out comparison, the updates, training seconds and inference time."""
    all_rows = np.arange(len(data))
    final_errors, _ = pair_errors(data, all_rows, np.repeat(outcome["global_H"][None], len(data), axis=0))
    framewise_errors, _ = pair_errors(data, all_rows, outcome["framewise"])
    return {
        "aed_px": aed(final_errors),
        "rmse_px": rmse(final_errors),
        "pairs": len(final_errors),
        "framewise_aed_px": aed(framewise_errors),
        "framewise_rmse_px": rmse(framewise_errors),
        "kept_global": outcome["kept_global"],
        "kept_framewise": outcome["kept_framewise"],
        "heldout": outcome["heldout"],
        "updates": outcome["updates"],
        "train_seconds": round(train_seconds, 2),
        "inference_ms_per_frame": outcome["inference_ms_per_frame"],
    }
