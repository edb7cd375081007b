"""The `detect` stage over extracted frames: camera boxes + crops, LiDAR clusters + point samples."""

from __future__ import annotations

from collections import deque
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from calibrefine_cli.config import CameraDetectConfig, LidarDetectConfig
from calibrefine_cli.detect.camera import BackgroundModel, CameraDetections, YoloDetector, crop_boxes
from calibrefine_cli.detect.footprint import complete_footprints
from calibrefine_cli.detect.imports import CAMERA_COLUMNS, LIDAR_COLUMNS, assign_frames, read_detection_table
from calibrefine_cli.detect.lidar import Clusters
from calibrefine_cli.detect.motion import ImageMotion
from calibrefine_cli.detect.sweeps import ImportedBoxes, LidarPipeline, sample_indices
from calibrefine_cli.errors import AmbiguousError, InputError
from calibrefine_cli.io.arrays import MemoryRows, Rows, RowSink
from calibrefine_cli.io.artifacts import rows_by_frame
from calibrefine_cli.io.extract import FrameStore

Progress = Callable[[int, int], None]


class _LidarRunner:
    """The LiDAR pipeline in this process, or in a worker process beside the camera (replies in order)."""

    def __init__(
        self, extract_dir: Path, config: LidarDetectConfig, imported: ImportedBoxes | None, in_worker: bool
    ) -> None:
        from calibrefine_cli.detect.worker import WorkerClient

        self.local: LidarPipeline | None = None
        self.worker: WorkerClient | None = None
        self.results: deque[Any] = deque()
        if in_worker:
            self.worker = WorkerClient()
            self.worker.send("start", extract_dir, config, imported)
        else:
            self.local = LidarPipeline(extract_dir, config, imported)
            self.results.append((self.local.background.ground, self.local.background_s))

    def request(self, frames: list[int]) -> None:
        """Queue the clusters of `frames`; `result` returns them in request order."""
        if self.worker is not None:
            self.worker.send("frames", frames)
        else:
            assert self.local is not None
            self.results.append(self.local.frames(frames))

    def result(self) -> Any:
        """The next reply: (ground, background seconds) first, then one per `request`."""
        if self.worker is not None:
            return self.worker.receive()
        return self.results.popleft()

    def close(self) -> None:
        if self.worker is not None:
            self.worker.close()


def capture_span_s(store: FrameStore) -> float:
    """Seconds from the first to the last image stamp, summed over the captures of a pooled store."""
    stamps = np.asarray(store.table["image_stamp_ns"], np.int64)
    captures = np.asarray(store.table.get("capture", np.zeros(len(stamps), np.int64)))
    return (
        float(sum(np.ptp(stamps[captures == c]) for c in np.unique(captures)) / 1e9) if len(stamps) else 0.0
    )


def require_background_capture(store: FrameStore, camera: CameraDetectConfig) -> None:
    """Refuse (exit 4) a capture too short for the camera background detector to learn the empty road."""
    frames, span = len(store), capture_span_s(store)
    if frames >= camera.min_background_frames and span >= camera.min_background_seconds:
        return
    raise AmbiguousError(
        f"{store.directory.parent}: {frames} frames over {span:.1f} s are too few for the camera background detector, "
        f"which learns the empty road from the capture itself (it needs {camera.min_background_frames} frames "
        f"over {camera.min_background_seconds:g} s of moving traffic); record longer, or give the camera's boxes "
        f"(calib detect -w {store.directory.parent} --camera-detections FILE; docs/short_captures.md)"
    )


LIDAR_ROW_COLUMNS = (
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


@dataclass
class Detections:
    """The detect stage's output (detect/*.parquet, crops.npy, points.npy, ground.json)."""

    camera: dict[
        str, np.ndarray
    ]  # camera.parquet: frame, det, box u0 v0 u1 v1, center u v (px), label, score
    lidar: dict[str, np.ndarray]  # lidar.parquet: LIDAR_ROW_COLUMNS and rect_x, rect_y
    crops: RowSink  # (Nc, S, S, 3) uint8 BGR box crops (in memory, or streamed to a file)
    points: RowSink  # (Nl, P, 4) float32 point samples of the clusters (likewise)
    ground: tuple[float, float, float]  # z = a x + b y + c, LiDAR frame, m
    counts: dict[str, Any]
    # camera_motion.parquet: frame, shift_u, shift_v (the image's shift from the first frame, full-resolution
    # pixels), response (detect/motion.py)
    motion: dict[str, np.ndarray]


def _imported_boxes(
    store: FrameStore, camera: CameraDetectConfig, lidar: LidarDetectConfig
) -> tuple[dict[int, CameraDetections] | None, ImportedBoxes | None, dict[str, int]]:
    """The box files of the import detectors (None where a side detects), and their rows on no frame."""
    imported_lidar: ImportedBoxes | None = None
    unmatched = {"camera": 0, "lidar": 0}
    if lidar.detector == "import":
        if lidar.detections_file is None:
            raise InputError("--lidar-detector import needs --lidar-detections FILE")
        imported_lidar, unmatched["lidar"] = _import_lidar(Path(lidar.detections_file), store)
    elif lidar.detector != "background":
        raise InputError(f"unknown LiDAR detector '{lidar.detector}'; choose background or import")
    imported_camera: dict[int, CameraDetections] | None = None
    if camera.detector == "import":
        if camera.detections_file is None:
            raise InputError("--camera-detector import needs --camera-detections FILE")
        imported_camera, unmatched["camera"] = _import_camera(Path(camera.detections_file), store)
    elif camera.detector not in ("yolo", "background"):
        raise InputError(f"unknown camera detector '{camera.detector}'; choose background, yolo or import")
    if camera.detector == "background":
        require_background_capture(store, camera)
    return imported_camera, imported_lidar, unmatched


def _camera_model(store: FrameStore, camera: CameraDetectConfig, reduction: int) -> Any:
    """The camera detector: YOLO weights, the background model of sampled frames, or None (imported boxes)."""
    if camera.detector == "yolo":
        return YoloDetector(camera.weights)
    if camera.detector == "background":
        with ThreadPoolExecutor(2) as decoders:  # JPEG decoding releases the GIL
            sampled = list(
                decoders.map(
                    lambda frame: store.image(frame, reduction),
                    sample_indices(len(store), camera.background_frames),
                )
            )
        return BackgroundModel(sampled, camera, store.image_size)
    return None


@dataclass
class _FrameRows:
    """What the frame loop gathers, frame by frame (crops and point samples go straight to their sinks)."""

    crops: RowSink
    samples: RowSink
    camera: dict[str, list[np.ndarray]] = field(
        default_factory=lambda: {
            k: [] for k in ("frame", "det", "u0", "v0", "u1", "v1", "u", "v", "label", "score")
        }
    )
    lidar: dict[str, list[np.ndarray]] = field(default_factory=lambda: {k: [] for k in LIDAR_ROW_COLUMNS})
    # per frame, the image's shift from the first frame (detect/motion.py)
    motion: dict[str, list[float]] = field(
        default_factory=lambda: {k: [] for k in ("frame", "shift_u", "shift_v", "response")}
    )


def _detect_loop(
    store: FrameStore,
    camera: CameraDetectConfig,
    camera_model: Any,
    imported_camera: dict[int, CameraDetections] | None,
    runner: _LidarRunner,
    requests: tuple[list[list[int]], int],
    reduction: int,
    timings: dict[str, float],
    progress: Progress | None,
    rows: _FrameRows,
) -> None:
    """Camera detection of every frame here (the next image decoded on a thread), LiDAR clusters from the
    runner, whose requests are topped up as replies are consumed (requests: all, and the next to send)."""
    import time

    count = len(store)
    ready: deque[Clusters] = deque()
    pending, next_request = requests

    motion: list[ImageMotion] = []  # the registration to the first frame, made from it

    def decode(frame: int) -> tuple[np.ndarray, float, tuple[float, float, float], float]:
        """The frame's image and its shift from the first frame, with the seconds each took (one frame at a time:
        the next is submitted once this one is taken)."""
        tick = time.perf_counter()
        image = store.image(frame, reduction)
        decoded = time.perf_counter()
        if not motion:
            motion.append(ImageMotion(image, store.image_size[0]))
        shift = motion[0].shift(image)
        return image, decoded - tick, shift, time.perf_counter() - decoded

    with ThreadPoolExecutor(1) as decoder:
        next_image = decoder.submit(decode, 0) if count else None
        for frame in range(count):
            assert next_image is not None
            image, seconds, shift, motion_s = next_image.result()
            timings["decode_s"] += seconds
            timings["motion_s"] += motion_s
            for key, value in zip(rows.motion, (frame, *shift), strict=True):
                rows.motion[key].append(value)
            if frame + 1 < count:
                next_image = decoder.submit(decode, frame + 1)
            tick = time.perf_counter()
            if imported_camera is not None:
                detections = imported_camera.get(frame, CameraDetections.empty())
            else:
                detections = camera_model.detect(image)
            rows.crops.append(
                crop_boxes(image, detections.boxes, camera.crop_px, image.shape[1] / store.image_size[0])
            )
            _append_boxes(rows.camera, frame, detections)
            timings["camera_s"] += time.perf_counter() - tick
            if not ready:
                clusters_of_frames, read_s, detect_s = runner.result()
                ready.extend(clusters_of_frames)
                timings["decode_s"] += read_s
                timings["lidar_s"] += detect_s
                if next_request < len(pending):
                    runner.request(pending[next_request])
                    next_request += 1
            clusters = ready.popleft()
            rows.samples.append(clusters.samples)
            _append_clusters(rows.lidar, frame, clusters)
            if progress:
                progress(frame + 1, count)


def detect_frames(
    store: FrameStore,
    camera: CameraDetectConfig,
    lidar: LidarDetectConfig,
    progress: Progress | None = None,
    crops: RowSink | None = None,
    samples: RowSink | None = None,
) -> Detections:
    """Detect objects in every frame: camera and LiDAR tables, crops, point samples, the ground plane.

    crops, samples: where the (S, S, 3) uint8 crops and (P, 4) float32 point samples go as they are made
    (an `io.arrays.NpyRowWriter` keeps a long bag's out of memory); in memory when not given.

    Bags of at least `lidar.parallel_min_frames` frames detect LiDAR objects in a second (spawned)
    process while this one detects camera objects, with the next image decoded on a thread; on 2 cores
    the two detectors then take about the time of the slower one. The results are the same either way
    (each frame's point samples come from a generator seeded by the frame index)."""
    import time

    count = len(store)
    timings = {"camera_s": 0.0, "lidar_s": 0.0, "decode_s": 0.0, "motion_s": 0.0}
    started = time.perf_counter()
    imported_camera, imported_lidar, unmatched = _imported_boxes(store, camera, lidar)
    in_worker = 0 <= lidar.parallel_min_frames <= count
    # the background detector works at half size or less: decode large JPEGs at half size (DCT scaling,
    # ~2x cheaper). Crops then come from the half-size image too, which costs matching accuracy below
    # ~1600 px width (measured on 640x360: truth-pair AED 6.25 -> 6.44 px), so smaller images decode whole.
    reduction = (
        2 if camera.detector == "background" and camera.scale <= 0.5 and store.image_size[0] >= 1600 else 1
    )
    runner = _LidarRunner(store.directory, lidar, imported_lidar, in_worker)
    try:
        # up to `ahead` requests stay in flight from the start: the worker detects sweeps while the camera
        # background is still being built, and its queued replies stay bounded (~0.4 MB per request)
        chunk, ahead = 16, 8  # sweeps per request, requests in flight
        requests = [list(range(start, min(start + chunk, count))) for start in range(0, count, chunk)]
        for frames in requests[:ahead]:
            runner.request(frames)
        camera_model = _camera_model(store, camera, reduction)
        ground, lidar_background_s = runner.result()
        background_s = time.perf_counter() - started
        loop_started = time.perf_counter()
        rows = _FrameRows(
            crops if crops is not None else MemoryRows((camera.crop_px, camera.crop_px, 3), np.uint8),
            samples if samples is not None else MemoryRows((lidar.sample_points, 4), np.float32),
        )
        pending = (requests, min(ahead, len(requests)))
        _detect_loop(
            store, camera, camera_model, imported_camera, runner, pending, reduction, timings, progress, rows
        )
        frames_wall_s = time.perf_counter() - loop_started
    finally:
        runner.close()
    camera_table, lidar_table = _table(rows.camera), _table(rows.lidar)
    lidar_table["rect_x"], lidar_table["rect_y"] = lidar_table["fx"].copy(), lidar_table["fy"].copy()
    if lidar.detector == "background" and lidar.footprint_completion and len(lidar_table["frame"]):
        lidar_table["fx"], lidar_table["fy"] = _completed_footprints(
            lidar_table, rows.samples, count, lidar.footprint_size_percentile
        ).T
    counts = {
        "frames": count,
        "camera_detections": len(camera_table["frame"]),
        "lidar_detections": len(lidar_table["frame"]),
        "imported_rows_without_frame": unmatched,
        "lidar_worker_process": in_worker,
        # busy seconds of each part (they overlap: LiDAR in the worker, decoding on a thread) ...
        "timings_s": {k: round(v, 3) for k, v in timings.items()},
        # ... and the wall time of the background models (built side by side) and of the frame loop
        "wall_s": {
            "background_s": round(background_s, 3),
            "lidar_background_s": round(lidar_background_s, 3),
            "frames_s": round(frames_wall_s, 3),
        },
    }
    plane = (float(ground[0]), float(ground[1]), float(ground[2]))
    motion = {
        "frame": np.asarray(rows.motion["frame"], np.int64),
        **{k: np.asarray(rows.motion[k], np.float64) for k in ("shift_u", "shift_v", "response")},
    }
    return Detections(camera_table, lidar_table, rows.crops, rows.samples, plane, counts, motion)


def _completed_footprints(
    table: dict[str, np.ndarray], samples: Rows, frames: int, size_percentile: float
) -> np.ndarray:
    """(N, 2) completed footprint centers of the N clusters of `table` (see detect/footprint.py), m.

    samples: (N, K, 4) point samples relative to each cluster's mean point (x, y, z, intensity), read by rows."""
    means = np.column_stack([table["x"], table["y"]])

    def points_xy(rows: np.ndarray) -> np.ndarray:
        return samples[rows][:, :, :2].astype(np.float64) + means[rows][:, None, :]

    rect = np.column_stack([table["fx"], table["fy"]]).astype(np.float64)
    return complete_footprints(
        rect, points_xy, rows_by_frame(table["frame"], frames), size_percentile=size_percentile
    )


def _append_boxes(rows: dict[str, list[np.ndarray]], frame: int, detections: CameraDetections) -> None:
    """One frame's boxes as column arrays (float64 pixels; centers computed in the boxes' own dtype)."""
    boxes = np.asarray(detections.boxes).reshape(-1, 4)
    count = len(boxes)
    rows["frame"].append(np.full(count, frame, np.int64))
    rows["det"].append(np.arange(count, dtype=np.int64))
    for index, key in enumerate(("u0", "v0", "u1", "v1")):
        rows[key].append(boxes[:, index].astype(np.float64))
    rows["u"].append(((boxes[:, 0] + boxes[:, 2]) / 2).astype(np.float64))
    rows["v"].append(((boxes[:, 1] + boxes[:, 3]) / 2).astype(np.float64))
    rows["label"].append(np.asarray(detections.labels).astype(str).reshape(-1))
    rows["score"].append(np.asarray(detections.scores, np.float64).reshape(-1))


def _append_clusters(rows: dict[str, list[np.ndarray]], frame: int, clusters: Clusters) -> None:
    """One frame's clusters as column arrays (float64 metres; point counts int64)."""
    count = len(clusters.counts)
    rows["frame"].append(np.full(count, frame, np.int64))
    rows["det"].append(np.arange(count, dtype=np.int64))
    centers = np.asarray(clusters.centers).reshape(-1, 3)
    extents = np.asarray(clusters.extents).reshape(-1, 3)
    footprints = np.asarray(clusters.footprints).reshape(-1, 2)
    intensity = np.asarray(clusters.intensity).reshape(-1, 2)
    for index, key in enumerate(("x", "y", "z")):
        rows[key].append(centers[:, index].astype(np.float64))
    for index, key in enumerate(("sx", "sy", "sz")):
        rows[key].append(extents[:, index].astype(np.float64))
    rows["fx"].append(footprints[:, 0].astype(np.float64))
    rows["fy"].append(footprints[:, 1].astype(np.float64))
    rows["points"].append(np.asarray(clusters.counts).astype(np.int64).reshape(-1))
    rows["intensity_mean"].append(intensity[:, 0].astype(np.float64))
    rows["intensity_std"].append(intensity[:, 1].astype(np.float64))
    rows["label"].append(np.asarray(clusters.labels).astype(str).reshape(-1))
    rows["score"].append(np.asarray(clusters.scores, np.float64).reshape(-1))


def _table(columns: dict[str, list[np.ndarray]]) -> dict[str, np.ndarray]:
    """The frames' column arrays joined into one table (labels as plain strings, one column per key)."""
    table = {key: np.concatenate(parts) if parts else np.zeros(0) for key, parts in columns.items()}
    if "label" in table:
        table["label"] = table["label"].astype(str)
    return table


def require_rows_on_frames(
    path: Path, table: dict[str, np.ndarray], frames: np.ndarray, frame_stamps: np.ndarray, kind: str
) -> None:
    """An InputError when a detections table has no rows, or none of them lands on a frame of this capture."""
    if len(frames) == 0:
        raise InputError(f"{path}: holds no boxes (a header only); give one row per detected object")
    if np.all(frames < 0):
        stamps = np.asarray(table["stamp_ns"], np.int64)
        raise InputError(
            f"{path}: none of its {len(stamps)} rows has a stamp within 1 ms of a paired {kind} "
            f"(rows {stamps.min()}..{stamps.max()} ns, {kind}s {int(frame_stamps.min())}..{int(frame_stamps.max())} ns); "
            f"stamp_ns must be the {kind} message's header stamp in nanoseconds, from this capture"
        )


def _import_camera(path: Path, store: FrameStore) -> tuple[dict[int, CameraDetections], int]:
    table = read_detection_table(path, CAMERA_COLUMNS)
    frames = assign_frames(np.asarray(table["stamp_ns"], np.int64), store.table["image_stamp_ns"])
    require_rows_on_frames(path, table, frames, store.table["image_stamp_ns"], "image")
    width, height = store.image_size
    x0, y0, x1, y1 = (np.asarray(table[k], float) for k in ("x0", "y0", "x1", "y1"))
    if not np.any((x1 > 0) & (x0 < width) & (y1 > 0) & (y0 < height)):
        raise InputError(
            f"{path}: none of its {len(x0)} boxes overlaps the {width} x {height} image; the boxes must be in "
            "pixels of this camera's full-resolution image (x0, y0 the top-left corner)"
        )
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
    require_rows_on_frames(path, table, frames, store.table["cloud_stamp_ns"], "sweep")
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
