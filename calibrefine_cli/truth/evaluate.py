"""Truth-referenced evaluation of a work directory against the simulator's truth files."""

from __future__ import annotations

from dataclasses import asdict
from pathlib import Path
from typing import Any

import numpy as np

from calibrefine_cli.errors import InputError
from calibrefine_cli.io.artifacts import read_json, read_table
from calibrefine_cli.io.workdir import WorkDir


def locate_truth(work: Path, objects: Path | None = None) -> tuple[Path, Path]:
    """(truth.json, objects.parquet) for the work directory's bag, or a clear error."""
    from calibrefine_cli.io.workdir import bag_path_of
    from calibrefine_cli.sim.simulate import find_truth

    if objects is not None:
        truth = objects.with_name(objects.name.replace(".objects.parquet", ".truth.json"))
        if not objects.exists() or not truth.exists():
            raise InputError(
                f"{objects}: truth files not found (need <stem>.objects.parquet and <stem>.truth.json)"
            )
        return truth, objects
    bag = bag_path_of(work)
    found = find_truth(bag) if bag is not None else None
    if found is None:
        raise InputError(
            f"{work}: no simulator truth beside the extracted bag; pass --truth <stem>.objects.parquet"
        )
    return found


def truth_frames(work: Path, objects_path: Path) -> list[Any]:
    from calibrefine_cli.truth.detections import truth_by_frame

    frames = read_table(WorkDir(work).frames)
    return truth_by_frame(read_table(objects_path), frames["cloud_stamp_ns"])


def detection_truth_ids(work: Path, objects_path: Path) -> tuple[np.ndarray, np.ndarray]:
    """True object id of each camera and LiDAR detection row (-1: none)."""
    from calibrefine_cli.truth.detections import associate_camera, associate_lidar

    truth = truth_frames(work, objects_path)
    camera = read_table(WorkDir(work).camera_table)
    lidar = read_table(WorkDir(work).lidar_table)
    camera_ids = np.full(len(camera["frame"]), -1, np.int64)
    lidar_ids = np.full(len(lidar["frame"]), -1, np.int64)
    for frame, frame_truth in enumerate(truth):
        rows = np.flatnonzero(camera["frame"] == frame)
        if len(rows):
            boxes = np.column_stack([camera[k][rows] for k in ("u0", "v0", "u1", "v1")])
            camera_ids[rows] = associate_camera(boxes, frame_truth)
        rows = np.flatnonzero(lidar["frame"] == frame)
        if len(rows):
            centers = np.column_stack([lidar[k][rows] for k in ("x", "y", "z")])
            lidar_ids[rows] = associate_lidar(centers, frame_truth)
    return camera_ids, lidar_ids


def evaluate_work(work: Path, objects: Path | None = None) -> dict[str, Any]:
    from calibrefine_cli.truth.detections import score_detections

    truth_path, objects_path = locate_truth(work, objects)
    truth = truth_frames(work, objects_path)
    camera = read_table(WorkDir(work).camera_table)
    lidar = read_table(WorkDir(work).lidar_table)
    report: dict[str, Any] = {
        "truth": str(truth_path),
        "detection": asdict(score_detections(camera, lidar, truth)),
    }
    pairs_path = WorkDir(work).matched_pairs
    if pairs_path.exists():
        report["matching"] = score_matches(work, objects_path)
    calibration = WorkDir(work).calibration("refine")
    if calibration.exists():
        report["calibration"] = read_json(calibration).get("truth", {})
    return report


def true_detection_pairs(work: Path, objects_path: Path) -> set[tuple[int, int]]:
    """(camera_row, lidar_row) of the detections that are one true object in the same frame."""
    camera_ids, lidar_ids = detection_truth_ids(work, objects_path)
    camera = read_table(WorkDir(work).camera_table)
    lidar = read_table(WorkDir(work).lidar_table)
    true_pairs = set()
    for frame in np.unique(camera["frame"]) if len(camera["frame"]) else []:
        cam_rows = np.flatnonzero(camera["frame"] == frame)
        lid_rows = np.flatnonzero(lidar["frame"] == frame)
        lidar_of_id = {int(lidar_ids[r]): int(r) for r in lid_rows if lidar_ids[r] >= 0}
        for r in cam_rows:
            if camera_ids[r] >= 0 and int(camera_ids[r]) in lidar_of_id:
                true_pairs.add((int(r), lidar_of_id[int(camera_ids[r])]))
    return true_pairs


def ambiguous_pairs(work: Path, objects_path: Path, true_pairs: set[tuple[int, int]]) -> set[tuple[int, int]]:
    """The true pairs (camera_row, lidar_row) whose cluster center also lies within the truth's association
    radius (LIDAR_DISTANCE_M, 1 m) of another true object's footprint that a camera box of the same frame
    belongs to: a cluster two seen objects share (merged neighbours), which the truth gives to the nearer one."""
    from calibrefine_cli.truth.detections import LIDAR_DISTANCE_M, distance_to_footprint

    truth = truth_frames(work, objects_path)
    camera_ids, lidar_ids = detection_truth_ids(work, objects_path)
    camera = read_table(WorkDir(work).camera_table)
    lidar = read_table(WorkDir(work).lidar_table)
    seen_by_frame: dict[int, set[int]] = {}
    for frame, object_id in zip(camera["frame"].tolist(), camera_ids.tolist(), strict=True):
        seen_by_frame.setdefault(int(frame), set()).add(int(object_id))
    out = set()
    for camera_row, lidar_row in true_pairs:
        frame = int(lidar["frame"][lidar_row])
        frame_truth = truth[frame]
        center = np.array([[lidar["x"][lidar_row], lidar["y"][lidar_row]]], float)
        near = distance_to_footprint(center, frame_truth.centers, frame_truth.sizes, frame_truth.yaws)[0]
        others = frame_truth.object_id[
            (near < LIDAR_DISTANCE_M) & (frame_truth.object_id != lidar_ids[lidar_row])
        ]
        if any(int(other) in seen_by_frame.get(frame, set()) for other in others):
            out.add((camera_row, lidar_row))
    return out


def on_own_object(work: Path, objects_path: Path, pairs: set[tuple[int, int]]) -> set[tuple[int, int]]:
    """The pairs (camera_row, lidar_row) whose cluster center lies within the truth's association radius
    (LIDAR_DISTANCE_M, 1 m) of the footprint of the camera detection's true object: a detection of that object,
    whether the one the truth pairs it with, another fragment of it, or a cluster it shares with a neighbour."""
    from calibrefine_cli.truth.detections import LIDAR_DISTANCE_M, distance_to_footprint

    truth = truth_frames(work, objects_path)
    camera_ids, _ = detection_truth_ids(work, objects_path)
    lidar = read_table(WorkDir(work).lidar_table)
    out = set()
    for camera_row, lidar_row in pairs:
        frame_truth = truth[int(lidar["frame"][lidar_row])]
        own = np.flatnonzero(frame_truth.object_id == camera_ids[camera_row])
        if camera_ids[camera_row] < 0 or not len(own):
            continue
        center = np.array([[lidar["x"][lidar_row], lidar["y"][lidar_row]]], float)
        distance = distance_to_footprint(
            center, frame_truth.centers[own], frame_truth.sizes[own], frame_truth.yaws[own]
        )
        if float(distance.min()) < LIDAR_DISTANCE_M:
            out.add((camera_row, lidar_row))
    return out


def scores_by_object(
    work: Path, objects_path: Path, predicted: set[tuple[int, int]], true_pairs: set[tuple[int, int]]
) -> dict[str, float]:
    """object_top1 (the share of the true pairs whose camera box is matched to a detection of its own object,
    `on_own_object`) and object_precision (the share of the matches that are) of matches `predicted`."""
    own_object = on_own_object(work, objects_path, predicted)
    true_cameras = {c for c, _ in true_pairs}
    return {
        "object_top1": sum(c in true_cameras for c, _ in own_object) / len(true_pairs)
        if true_pairs
        else float("nan"),
        "object_precision": len(own_object) / len(predicted) if predicted else float("nan"),
    }


def score_matches(work: Path, objects_path: Path) -> dict[str, Any]:
    """Top-1 (true pairs recovered) and precision of the match stage's pairs; top-1 also on the true pairs
    that are not `ambiguous_pairs` (and how many are); and both by object (`on_own_object`: a camera box matched
    to any detection of its own object counts, e.g. the other fragment of a far bus the truth pairs with one)."""
    true_pairs = true_detection_pairs(work, objects_path)
    pairs = read_table(WorkDir(work).matched_pairs)
    predicted = {
        (int(c), int(lidar_row)) for c, lidar_row in zip(pairs["camera_row"], pairs["lidar_row"], strict=True)
    }
    correct = len(predicted & true_pairs)
    ambiguous = ambiguous_pairs(work, objects_path, true_pairs)
    clear = true_pairs - ambiguous
    return {
        "true_pairs": len(true_pairs),
        "matches": len(predicted),
        "top1": correct / len(true_pairs) if true_pairs else float("nan"),
        "precision": correct / len(predicted) if predicted else float("nan"),
        "ambiguous_true_pairs": len(ambiguous),
        "top1_unambiguous": len(predicted & clear) / len(clear) if clear else float("nan"),
        **scores_by_object(work, objects_path, predicted, true_pairs),
    }


def truth_pairs(
    work: Path, objects_path: Path, from_frame: int = 0, min_travel_m: float = 0.0
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """True object-center pairs: LiDAR (cx, cy) of the true box <-> center of its visible image box.

    Objects at least half visible with at least 20 LiDAR hits; with `min_travel_m` > 0, only objects whose center
    moves at least that far (m, the diagonal of its track's bounding box) over the capture: a car standing in a queue
    the whole time is part of the background that the automatic detectors learn, and no detector sees it move.
    Returns frames (N,), xy (N, 2), uv (N, 2).
    """
    from calibrefine_cli.truth.detections import CAMERA_MIN_VISIBILITY, LIDAR_MIN_HITS

    table = read_table(objects_path)
    frames = read_table(WorkDir(work).frames)
    frame_of = {int(s): i for i, s in enumerate(frames["cloud_stamp_ns"])}
    frame = np.array([frame_of.get(int(s), -1) for s in table["cloud_stamp_ns"]])
    keep = (
        (frame >= from_frame)
        & table["in_image"].astype(bool)
        & (table["visibility"] >= CAMERA_MIN_VISIBILITY)
    )
    keep &= (table["hits"] >= LIDAR_MIN_HITS) & np.isfinite(table["visible_u0"])
    truth = read_json(objects_path.with_name(objects_path.name.replace(".objects.parquet", ".truth.json")))
    width, height = float(truth["image_width"]), float(truth["image_height"])
    with np.errstate(invalid="ignore"):
        inside = (
            (table["visible_u0"] > 2)
            & (table["visible_v0"] > 2)
            & (table["visible_u1"] < width - 3)
            & (table["visible_v1"] < height - 3)
        )
    keep &= inside  # a box cut by the image border has no meaningful center
    if min_travel_m > 0:
        ids = np.asarray(table["object_id"])
        _, index = np.unique(ids, return_inverse=True)
        travel = np.zeros(index.max() + 1 if len(index) else 0)
        for axis in ("cx", "cy"):
            values = np.asarray(table[axis], float)
            low = np.full(len(travel), np.inf)
            high = np.full(len(travel), -np.inf)
            np.minimum.at(low, index, values)
            np.maximum.at(high, index, values)
            travel = np.hypot(travel, high - low)
        keep &= travel[index] >= min_travel_m
    xy = np.column_stack([table["cx"][keep], table["cy"][keep]]).astype(float)
    uv = np.column_stack(
        [
            (table["visible_u0"][keep] + table["visible_u1"][keep]) / 2,
            (table["visible_v0"][keep] + table["visible_v1"][keep]) / 2,
        ]
    ).astype(float)
    return frame[keep], xy, uv


def truth_errors(
    work: Path, matrices: dict[str, np.ndarray], framewise: dict[str, np.ndarray] | None = None
) -> dict[str, Any] | None:
    """AED/RMSE of each stage's H on the true pairs, the floor (H fitted to them) and H_gt's own error.

    `framewise` maps a name to per-frame matrices (F, 3, 3): each true pair is scored under its frame's H.
    With a decalibration bump the true pairs are taken from the bump frame on (the final state).
    Returns None when the bag has no simulator truth.
    """
    import cv2

    from calibrefine_cli.geometry.homography import aed, reprojection_errors, rmse

    try:
        truth_path, objects_path = locate_truth(work)
    except InputError:
        return None
    truth = read_json(truth_path)
    bump = truth.get("bump")
    start = int(bump["frame"]) if bump else 0
    frames, xy, uv = truth_pairs(work, objects_path, start)
    if len(xy) < 8:
        return None
    floor_H, _ = cv2.findHomography(xy, uv, 0)
    H_gt = np.array(bump["H_pixel_from_lidar_ground_after"] if bump else truth["H_pixel_from_lidar_ground"])
    out: dict[str, Any] = {
        "pairs": len(xy),
        "from_frame": start,
        "definition": "true box center (x, y) <-> visible image box center; visibility >= 0.5, hits >= 20, box not cut by the image border",
    }
    for name, H in {**matrices, "floor": floor_H, "ground_plane_H_gt": H_gt}.items():
        errors = reprojection_errors(np.asarray(H), xy, uv)
        out[name] = {"aed_px": aed(errors), "rmse_px": rmse(errors)}
    for name, stack in (framewise or {}).items():
        errors = np.concatenate(
            [reprojection_errors(stack[f], xy[frames == f], uv[frames == f]) for f in np.unique(frames)]
        )
        out[name] = {"aed_px": aed(errors), "rmse_px": rmse(errors)}
    return out
