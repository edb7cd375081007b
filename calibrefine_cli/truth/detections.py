"""Score detections against the simulator's object table, and associate detections with truth ids.

Camera: a detection is correct when its IoU with a true object's visible box is >= 0.5; recall counts
objects at least half visible and at least 30 px tall. LiDAR: a cluster is correct when its center lies
within 1 m of a true object's footprint; recall counts objects with at least 20 hits.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from calibrefine_cli.geometry.sampling import greedy_match as greedy_assign

CAMERA_IOU = 0.5
CAMERA_MIN_VISIBILITY = 0.5
CAMERA_MIN_HEIGHT_PX = 30.0
LIDAR_DISTANCE_M = 1.0
LIDAR_MIN_HITS = 20


def box_iou(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(N, M) IoU of boxes a (N, 4) and b (M, 4), u0 v0 u1 v1."""
    if len(a) == 0 or len(b) == 0:
        return np.zeros((len(a), len(b)))
    u0 = np.maximum(a[:, None, 0], b[None, :, 0])
    v0 = np.maximum(a[:, None, 1], b[None, :, 1])
    u1 = np.minimum(a[:, None, 2], b[None, :, 2])
    v1 = np.minimum(a[:, None, 3], b[None, :, 3])
    inter = np.clip(u1 - u0, 0, None) * np.clip(v1 - v0, 0, None)
    area_a = (a[:, 2] - a[:, 0]) * (a[:, 3] - a[:, 1])
    area_b = (b[:, 2] - b[:, 0]) * (b[:, 3] - b[:, 1])
    return inter / np.maximum(area_a[:, None] + area_b[None, :] - inter, 1e-9)


def distance_to_footprint(
    points: np.ndarray, centers: np.ndarray, sizes: np.ndarray, yaws: np.ndarray
) -> np.ndarray:
    """(N, M) distance (m) from points (N, 2) to the oriented rectangles (M) of true objects (0 inside)."""
    if len(points) == 0 or len(centers) == 0:
        return np.zeros((len(points), len(centers)))
    relative = points[:, None, :] - centers[None, :, :2]
    c, s = np.cos(yaws)[None, :], np.sin(yaws)[None, :]
    local_x = np.abs(c * relative[..., 0] + s * relative[..., 1]) - sizes[None, :, 0] / 2
    local_y = np.abs(-s * relative[..., 0] + c * relative[..., 1]) - sizes[None, :, 1] / 2
    return np.hypot(np.clip(local_x, 0, None), np.clip(local_y, 0, None))


@dataclass
class TruthFrame:
    object_id: np.ndarray  # (T,)
    class_index: np.ndarray  # (T,)
    visible_boxes: np.ndarray  # (T, 4) NaN where not in the image
    visibility: np.ndarray  # (T,)
    centers: np.ndarray  # (T, 3) LiDAR frame
    sizes: np.ndarray  # (T, 3)
    yaws: np.ndarray  # (T,)
    hits: np.ndarray  # (T,)


def truth_by_frame(objects: dict[str, np.ndarray], cloud_stamps: np.ndarray) -> list[TruthFrame]:
    """Split the object table into per-frame truth, joined to extracted frames by the cloud stamp."""
    frame_of_stamp = {int(stamp): index for index, stamp in enumerate(cloud_stamps)}
    rows_by_frame: list[list[int]] = [[] for _ in cloud_stamps]
    for row, stamp in enumerate(objects["cloud_stamp_ns"]):
        frame = frame_of_stamp.get(int(stamp))
        if frame is not None:
            rows_by_frame[frame].append(row)
    out = []
    for rows in rows_by_frame:
        index = np.array(rows, np.int64)
        out.append(
            TruthFrame(
                objects["object_id"][index].astype(np.int64),
                objects["class_index"][index].astype(np.int64),
                np.column_stack(
                    [objects[k][index] for k in ("visible_u0", "visible_v0", "visible_u1", "visible_v1")]
                ).astype(float)
                if len(index)
                else np.zeros((0, 4)),
                objects["visibility"][index].astype(float),
                np.column_stack([objects[k][index] for k in ("cx", "cy", "cz")]).astype(float)
                if len(index)
                else np.zeros((0, 3)),
                np.column_stack([objects[k][index] for k in ("sx", "sy", "sz")]).astype(float)
                if len(index)
                else np.zeros((0, 3)),
                objects["yaw"][index].astype(float),
                objects["hits"][index].astype(np.int64),
            )
        )
    return out


def associate_camera(boxes: np.ndarray, truth: TruthFrame) -> np.ndarray:
    """True object id of each camera box (IoU >= 0.5 with a visible box, one-to-one), else -1."""
    ids = np.full(len(boxes), -1, np.int64)
    valid = np.isfinite(truth.visible_boxes).all(axis=1)
    iou = box_iou(boxes, np.where(valid[:, None], truth.visible_boxes, 0.0))
    iou[:, ~valid] = 0.0
    for row, col in greedy_assign(1.0 - iou, 1.0 - CAMERA_IOU):
        ids[row] = truth.object_id[col]
    return ids


def associate_lidar(centers: np.ndarray, truth: TruthFrame) -> np.ndarray:
    """True object id of each cluster (center within 1 m of a footprint, one-to-one), else -1."""
    ids = np.full(len(centers), -1, np.int64)
    distance = distance_to_footprint(centers[:, :2], truth.centers, truth.sizes, truth.yaws)
    # break ties inside a footprint by distance to the object center
    if distance.size:
        distance = distance + 1e-3 * np.linalg.norm(centers[:, None, :2] - truth.centers[None, :, :2], axis=2)
    for row, col in greedy_assign(distance, LIDAR_DISTANCE_M):
        ids[row] = truth.object_id[col]
    return ids


@dataclass(frozen=True)
class DetectionScore:
    camera_recall: float
    camera_precision: float
    lidar_recall: float
    lidar_precision: float
    camera_required: int
    camera_detections: int
    lidar_required: int
    lidar_detections: int


def score_detections(
    camera: dict[str, np.ndarray], lidar: dict[str, np.ndarray], truth: list[TruthFrame]
) -> DetectionScore:
    """Recall and precision of both detectors over all frames (definitions in the module doc)."""
    camera_found = camera_required = camera_correct = camera_total = 0
    lidar_found = lidar_required = lidar_correct = lidar_total = 0
    for frame, frame_truth in enumerate(truth):
        rows = np.flatnonzero(camera["frame"] == frame) if len(camera["frame"]) else np.zeros(0, np.int64)
        boxes = (
            np.column_stack([camera[k][rows] for k in ("u0", "v0", "u1", "v1")])
            if len(rows)
            else np.zeros((0, 4))
        )
        ids = associate_camera(boxes, frame_truth)
        heights = frame_truth.visible_boxes[:, 3] - frame_truth.visible_boxes[:, 1]
        required = (frame_truth.visibility >= CAMERA_MIN_VISIBILITY) & (
            np.nan_to_num(heights) >= CAMERA_MIN_HEIGHT_PX
        )
        camera_required += int(required.sum())
        camera_found += int(np.isin(frame_truth.object_id[required], ids[ids >= 0]).sum())
        camera_correct += int((ids >= 0).sum())
        camera_total += len(rows)
        rows = np.flatnonzero(lidar["frame"] == frame) if len(lidar["frame"]) else np.zeros(0, np.int64)
        centers = (
            np.column_stack([lidar[k][rows] for k in ("x", "y", "z")]) if len(rows) else np.zeros((0, 3))
        )
        ids = associate_lidar(centers, frame_truth)
        required = frame_truth.hits >= LIDAR_MIN_HITS
        lidar_required += int(required.sum())
        lidar_found += int(np.isin(frame_truth.object_id[required], ids[ids >= 0]).sum())
        lidar_correct += int((ids >= 0).sum())
        lidar_total += len(rows)

    def ratio(a: int, b: int) -> float:
        return float(a / b) if b else float("nan")

    return DetectionScore(
        ratio(camera_found, camera_required),
        ratio(camera_correct, camera_total),
        ratio(lidar_found, lidar_required),
        ratio(lidar_correct, lidar_total),
        camera_required,
        camera_total,
        lidar_required,
        lidar_total,
    )
