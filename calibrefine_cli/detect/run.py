"""The `detect` stage over extracted frames: camera boxes + crops, LiDAR clusters + point samples."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from calibrefine_cli.config import CameraDetectConfig, LidarDetectConfig
from calibrefine_cli.detect.camera import BackgroundModel, CameraDetections, YoloDetector, crop_boxes
from calibrefine_cli.detect.imports import CAMERA_COLUMNS, LIDAR_COLUMNS, assign_frames, read_detection_table
from calibrefine_cli.detect.lidar import Clusters, RangeBackground, points_in_box, summarize_clusters
from calibrefine_cli.errors import InputError
from calibrefine_cli.io.artifacts import write_json, write_npz, write_table
from calibrefine_cli.io.extract import FrameStore

Progress = Callable[[int, int], None]


def _sample_indices(count: int, wanted: int) -> list[int]:
    return sorted(set(np.linspace(0, count - 1, min(wanted, count)).round().astype(int).tolist()))


def detect_frames(
    store: FrameStore,
    out_dir: Path,
    camera: CameraDetectConfig,
    lidar: LidarDetectConfig,
    progress: Progress | None = None,
) -> dict[str, Any]:
    """Detect objects in every frame and write camera/lidar tables, crops, point samples, ground."""
    import time

    count = len(store)
    rng = np.random.default_rng(0)
    timings = {"camera_s": 0.0, "lidar_s": 0.0, "decode_s": 0.0, "background_s": 0.0}
    started = time.perf_counter()
    imported_camera: dict[int, CameraDetections] | None = None
    unmatched_camera_rows = 0
    camera_model: Any = None
    if camera.detector == "import":
        if camera.detections_file is None:
            raise InputError("--camera-detector import needs --camera-detections FILE")
        imported_camera, unmatched_camera_rows = _import_camera(Path(camera.detections_file), store)
    elif camera.detector == "yolo":
        camera_model = YoloDetector(camera.weights)
    elif camera.detector == "background":
        camera_model = BackgroundModel(
            [store.image(i) for i in _sample_indices(count, camera.background_frames)], camera
        )
    else:
        raise InputError(f"unknown camera detector '{camera.detector}'; choose background, yolo or import")
    background = RangeBackground(
        [np.array(store.cloud(i)) for i in _sample_indices(count, lidar.background_frames)], lidar
    )
    imported_lidar: dict[int, list[tuple[np.ndarray, np.ndarray, float, str, float]]] | None = None
    unmatched_lidar_rows = 0
    if lidar.detector == "import":
        if lidar.detections_file is None:
            raise InputError("--lidar-detector import needs --lidar-detections FILE")
        imported_lidar, unmatched_lidar_rows = _import_lidar(Path(lidar.detections_file), store)
    elif lidar.detector != "background":
        raise InputError(f"unknown LiDAR detector '{lidar.detector}'; choose background or import")
    timings["background_s"] = time.perf_counter() - started

    camera_rows: dict[str, list[Any]] = {
        k: [] for k in ("frame", "det", "u0", "v0", "u1", "v1", "u", "v", "label", "score")
    }
    lidar_rows: dict[str, list[Any]] = {
        k: []
        for k in (
            "frame",
            "det",
            "x",
            "y",
            "z",
            "fx",
            "fy",
            "sx",
            "sy",
            "sz",
            "points",
            "intensity_mean",
            "intensity_std",
            "label",
            "score",
        )
    }
    crops: list[np.ndarray] = []
    samples: list[np.ndarray] = []
    for frame in range(count):
        tick = time.perf_counter()
        image = store.image(frame)
        cloud = np.array(store.cloud(frame))
        timings["decode_s"] += time.perf_counter() - tick
        tick = time.perf_counter()
        if imported_camera is not None:
            detections = imported_camera.get(frame, CameraDetections.empty())
        else:
            detections = camera_model.detect(image)
        crops.append(crop_boxes(image, detections.boxes, camera.crop_px))
        for index, (box, score, label) in enumerate(
            zip(detections.boxes, detections.scores, detections.labels, strict=True)
        ):
            for key, value in zip(("u0", "v0", "u1", "v1"), box, strict=True):
                camera_rows[key].append(float(value))
            camera_rows["frame"].append(frame)
            camera_rows["det"].append(index)
            camera_rows["u"].append(float((box[0] + box[2]) / 2))
            camera_rows["v"].append(float((box[1] + box[3]) / 2))
            camera_rows["label"].append(str(label))
            camera_rows["score"].append(float(score))
        timings["camera_s"] += time.perf_counter() - tick
        tick = time.perf_counter()
        if imported_lidar is not None:
            boxes = imported_lidar.get(frame, [])
            groups = [points_in_box(cloud, center, size, yaw) for center, size, yaw, _, _ in boxes]
            clusters = summarize_clusters(
                cloud, groups, lidar, rng, [b[3] for b in boxes], [b[4] for b in boxes]
            )
        else:
            clusters = background.detect(cloud, rng)
        samples.append(clusters.samples)
        _append_clusters(lidar_rows, frame, clusters)
        timings["lidar_s"] += time.perf_counter() - tick
        if progress:
            progress(frame + 1, count)
    sample_shape = (0, lidar.sample_points, 4)
    write_table(out_dir / "camera.parquet", {k: np.array(v) for k, v in camera_rows.items()})
    write_table(out_dir / "lidar.parquet", {k: np.array(v) for k, v in lidar_rows.items()})
    write_npz(
        out_dir / "crops.npz",
        {
            "crops": np.concatenate(crops)
            if crops
            else np.zeros((0, camera.crop_px, camera.crop_px, 3), np.uint8)
        },
    )
    write_npz(
        out_dir / "points.npz",
        {"points": np.concatenate(samples) if samples else np.zeros(sample_shape, np.float32)},
    )
    write_json(
        out_dir / "ground.json",
        {
            "equation": "z = a*x + b*y + c (LiDAR frame, m)",
            "a": background.ground[0],
            "b": background.ground[1],
            "c": background.ground[2],
        },
    )
    return {
        "frames": count,
        "camera_detections": len(camera_rows["frame"]),
        "lidar_detections": len(lidar_rows["frame"]),
        "imported_rows_without_frame": {"camera": unmatched_camera_rows, "lidar": unmatched_lidar_rows},
        "timings_s": {k: round(v, 3) for k, v in timings.items()},
    }


def _append_clusters(rows: dict[str, list[Any]], frame: int, clusters: Clusters) -> None:
    for index in range(len(clusters.counts)):
        rows["frame"].append(frame)
        rows["det"].append(index)
        for key, value in zip(("x", "y", "z"), clusters.centers[index], strict=True):
            rows[key].append(float(value))
        rows["fx"].append(float(clusters.footprints[index, 0]))
        rows["fy"].append(float(clusters.footprints[index, 1]))
        for key, value in zip(("sx", "sy", "sz"), clusters.extents[index], strict=True):
            rows[key].append(float(value))
        rows["points"].append(int(clusters.counts[index]))
        rows["intensity_mean"].append(float(clusters.intensity[index, 0]))
        rows["intensity_std"].append(float(clusters.intensity[index, 1]))
        rows["label"].append(str(clusters.labels[index]))
        rows["score"].append(float(clusters.scores[index]))


def _import_camera(path: Path, store: FrameStore) -> tuple[dict[int, CameraDetections], int]:
    table = read_detection_table(path, CAMERA_COLUMNS)
    frames = assign_frames(np.asarray(table["stamp_ns"], np.int64), store.table["image_stamp_ns"])
    out: dict[int, CameraDetections] = {}
    labels = table.get("label")
    scores = table.get("score")
    for frame in np.unique(frames[frames >= 0]):
        rows = np.flatnonzero(frames == frame)
        boxes = np.column_stack([np.asarray(table[k], float)[rows] for k in ("x0", "y0", "x1", "y1")])
        if np.any(boxes[:, 2] <= boxes[:, 0]) or np.any(boxes[:, 3] <= boxes[:, 1]):
            raise InputError(
                f"{path}: a box has x1 <= x0 or y1 <= y0 (frame stamp {int(store.table['image_stamp_ns'][frame])})"
            )
        out[int(frame)] = CameraDetections(
            boxes,
            np.asarray(scores, float)[rows] if scores is not None else np.ones(len(rows)),
            np.asarray(labels, dtype="<U16")[rows]
            if labels is not None
            else np.full(len(rows), "", dtype="<U16"),
        )
    return out, int(np.sum(frames < 0))


def _import_lidar(
    path: Path, store: FrameStore
) -> tuple[dict[int, list[tuple[np.ndarray, np.ndarray, float, str, float]]], int]:
    table = read_detection_table(path, LIDAR_COLUMNS)
    frames = assign_frames(np.asarray(table["stamp_ns"], np.int64), store.table["cloud_stamp_ns"])
    labels = table.get("label")
    scores = table.get("score")
    out: dict[int, list[tuple[np.ndarray, np.ndarray, float, str, float]]] = {}
    for row in np.flatnonzero(frames >= 0):
        center = np.array([float(table[k][row]) for k in ("cx", "cy", "cz")])
        size = np.array([float(table[k][row]) for k in ("sx", "sy", "sz")])
        if np.any(size <= 0):
            raise InputError(f"{path}: row {row} has a non-positive box size")
        out.setdefault(int(frames[row]), []).append(
            (
                center,
                size,
                float(table["yaw"][row]),
                str(labels[row]) if labels is not None else "",
                float(scores[row]) if scores is not None else 1.0,
            )
        )
    return out, int(np.sum(frames < 0))
