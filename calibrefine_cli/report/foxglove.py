"""`calib report --mcap FILE`: an MCAP that Foxglove opens as it is, to scrub through the bag and see where the
calibration holds.

Topics (JSON messages with Foxglove's published schemas, https://docs.foxglove.dev/docs/visualization/message-schemas):
- `/calibrefine/image` (foxglove.CompressedImage): each frame's camera image, JPEG;
- `/calibrefine/lidar_points` (foxglove.ImageAnnotations): the LiDAR points projected into that image, colored
  by range (red near, blue far). With the 6-DoF extrinsic (K known) every point in front of the camera is
  projected through K and T_camera_lidar; without it, through the ground-plane H the points within
  `GROUND_BAND_M` of the ground (H maps the ground only);
- `/calibrefine/pairs` (foxglove.ImageAnnotations): the refine stage's matched pairs in that frame: a green
  circle at the camera box center, a red cross at the LiDAR center projected by H, a line between them;
- `/tf` (foxglove.FrameTransform): the calibrated transform, once, at the first frame (with K known).
Message times are the frames' image stamps.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np

from calibrefine_cli.io.workdir import WorkDir

GROUND_BAND_M = 0.3  # without K: the points this close to the ground plane are projected through H
MAX_POINTS = 20000  # LiDAR points per image, at most (evenly subsampled)
MAX_RANGE_M = 80.0

_TIME = {
    "type": "object",
    "properties": {"sec": {"type": "integer", "minimum": 0}, "nsec": {"type": "integer", "minimum": 0}},
}
_POINT2 = {"type": "object", "properties": {"x": {"type": "number"}, "y": {"type": "number"}}}
_COLOR = {
    "type": "object",
    "properties": {k: {"type": "number", "minimum": 0, "maximum": 1} for k in ("r", "g", "b", "a")},
}
_VECTOR3 = {"type": "object", "properties": {k: {"type": "number"} for k in ("x", "y", "z")}}
SCHEMAS: dict[str, dict[str, Any]] = {
    "foxglove.CompressedImage": {
        "title": "foxglove.CompressedImage",
        "type": "object",
        "properties": {
            "timestamp": _TIME,
            "frame_id": {"type": "string"},
            "data": {"type": "string", "contentEncoding": "base64"},
            "format": {"type": "string"},
        },
    },
    "foxglove.ImageAnnotations": {
        "title": "foxglove.ImageAnnotations",
        "type": "object",
        "properties": {
            "circles": {
                "type": "array",
                "items": {
                    "type": "object",
                    "properties": {
                        "timestamp": _TIME,
                        "position": _POINT2,
                        "diameter": {"type": "number"},
                        "thickness": {"type": "number"},
                        "fill_color": _COLOR,
                        "outline_color": _COLOR,
                    },
                },
            },
            "points": {
                "type": "array",
                "items": {
                    "type": "object",
                    "properties": {
                        "timestamp": _TIME,
                        "type": {
                            "type": "integer",
                            "description": "0 unknown, 1 points, 2 line loop, 3 line strip, 4 line list",
                        },
                        "points": {"type": "array", "items": _POINT2},
                        "outline_color": _COLOR,
                        "outline_colors": {"type": "array", "items": _COLOR},
                        "fill_color": _COLOR,
                        "thickness": {"type": "number"},
                    },
                },
            },
            "texts": {"type": "array", "items": {"type": "object"}},
        },
    },
    "foxglove.FrameTransform": {
        "title": "foxglove.FrameTransform",
        "type": "object",
        "properties": {
            "timestamp": _TIME,
            "parent_frame_id": {"type": "string"},
            "child_frame_id": {"type": "string"},
            "translation": _VECTOR3,
            "rotation": {
                "type": "object",
                "properties": {k: {"type": "number"} for k in ("x", "y", "z", "w")},
            },
        },
    },
}
TOPICS = {
    "/calibrefine/image": "foxglove.CompressedImage",
    "/calibrefine/lidar_points": "foxglove.ImageAnnotations",
    "/calibrefine/pairs": "foxglove.ImageAnnotations",
    "/tf": "foxglove.FrameTransform",
}


def _time(stamp_ns: int) -> dict[str, int]:
    return {"sec": int(stamp_ns // 1_000_000_000), "nsec": int(stamp_ns % 1_000_000_000)}


def _range_colors(ranges: np.ndarray) -> list[dict[str, float]]:
    """Red (near) to blue (far) over 0..MAX_RANGE_M."""
    share = np.clip(ranges / MAX_RANGE_M, 0.0, 1.0)
    return [
        {"r": float(1 - s), "g": float(0.4 * (1 - abs(2 * s - 1))), "b": float(s), "a": 1.0} for s in share
    ]


def projected_cloud(
    cloud: np.ndarray,
    image_size: tuple[int, int],
    H: np.ndarray,
    ground: tuple[float, float, float],
    K: np.ndarray | None,
    T_camera_lidar: np.ndarray | None,
) -> tuple[np.ndarray, np.ndarray]:
    """(pixels (M, 2), ranges (M,) m) of the cloud's points (N, >= 3) that land in the image: through K and T when
    given, else the points near the ground through H."""
    from calibrefine_cli.geometry.homography import project_in_front

    points = cloud[np.hypot(cloud[:, 0], cloud[:, 1]) < MAX_RANGE_M, :3].astype(float)
    if len(points) > MAX_POINTS:
        points = points[:: len(points) // MAX_POINTS + 1]
    if K is not None and T_camera_lidar is not None:
        camera = points @ T_camera_lidar[:3, :3].T + T_camera_lidar[:3, 3]
        front = camera[:, 2] > 0.1
        points, camera = points[front], camera[front]
        pixels = (camera @ K.T)[:, :2] / (camera @ K.T)[:, 2:3]
    else:
        a, b, c = ground
        near = np.abs(points[:, 2] - (a * points[:, 0] + b * points[:, 1] + c)) < GROUND_BAND_M
        points = points[near]
        pixels = project_in_front(H, points[:, :2])
    width, height = image_size
    inside = np.isfinite(pixels).all(axis=1)
    inside &= (pixels[:, 0] >= 0) & (pixels[:, 0] < width) & (pixels[:, 1] >= 0) & (pixels[:, 1] < height)
    return pixels[inside], np.linalg.norm(points[inside], axis=1)


def write_foxglove_mcap(
    path: Path,
    work: Path,
    H: np.ndarray,
    K: np.ndarray | None = None,
    T_camera_lidar: np.ndarray | None = None,
    transform: Any = None,
    jpeg_quality: int = 80,
    progress: Any = None,
) -> dict[str, int]:
    """The MCAP of the module doc at `path` (written to a temporary file, then renamed); returns the message count
    per topic. K (3, 3) and T_camera_lidar (4, 4): the 6-DoF projection, when known; transform: the exported
    `report.transforms.FrameTransform` published on /tf, or None."""
    import base64

    import cv2
    from mcap.writer import Writer

    from calibrefine_cli.io.artifacts import atomic_open, read_json, read_table
    from calibrefine_cli.io.detections import load_detections
    from calibrefine_cli.io.extract import FrameStore

    paths = WorkDir(work)
    store = FrameStore(paths.extract)
    frames = read_table(paths.frames)
    det = load_detections(work)
    ground_doc = read_json(paths.ground)
    ground = (float(ground_doc["a"]), float(ground_doc["b"]), float(ground_doc["c"]))
    pairs = read_table(paths.refined_pairs) if paths.refined_pairs.is_file() else None
    counts = dict.fromkeys(TOPICS, 0)
    with atomic_open(path) as stream:
        writer = Writer(stream)
        writer.start(profile="", library="calibrefine")
        schema_ids = {
            name: writer.register_schema(name, "jsonschema", json.dumps(schema).encode())
            for name, schema in SCHEMAS.items()
        }
        channels = {
            topic: writer.register_channel(topic, "json", schema_ids[schema])
            for topic, schema in TOPICS.items()
        }

        def emit(topic: str, stamp: int, message: dict[str, Any]) -> None:
            writer.add_message(channels[topic], stamp, json.dumps(message).encode(), stamp, counts[topic])
            counts[topic] += 1

        for frame in range(len(store)):
            stamp = int(frames["image_stamp_ns"][frame])
            if frame == 0 and transform is not None:
                emit("/tf", stamp, _frame_transform(transform, stamp))
            image = store.image(frame)
            ok, jpeg = cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, jpeg_quality])
            if not ok:
                continue
            emit(
                "/calibrefine/image",
                stamp,
                {
                    "timestamp": _time(stamp),
                    "frame_id": "camera",
                    "data": base64.b64encode(jpeg.tobytes()).decode(),
                    "format": "jpeg",
                },
            )
            pixels, ranges = projected_cloud(
                store.cloud(frame), store.image_size, H, ground, K, T_camera_lidar
            )
            emit("/calibrefine/lidar_points", stamp, _points_annotation(stamp, pixels, ranges))
            emit("/calibrefine/pairs", stamp, _pairs_annotation(stamp, frame, det, pairs, H))
            if callable(progress):
                progress(frame + 1, len(store))
        writer.finish()
    return counts


def _frame_transform(transform: Any, stamp: int) -> dict[str, Any]:
    x, y, z = transform.xyz
    qx, qy, qz, qw = transform.quaternion_xyzw
    return {
        "timestamp": _time(stamp),
        "parent_frame_id": transform.parent,
        "child_frame_id": transform.child,
        "translation": {"x": x, "y": y, "z": z},
        "rotation": {"x": qx, "y": qy, "z": qz, "w": qw},
    }


def _points_annotation(stamp: int, pixels: np.ndarray, ranges: np.ndarray) -> dict[str, Any]:
    return {
        "circles": [],
        "points": [
            {
                "timestamp": _time(stamp),
                "type": 1,
                "points": [{"x": float(u), "y": float(v)} for u, v in pixels],
                "outline_colors": _range_colors(ranges),
                "outline_color": {"r": 1.0, "g": 1.0, "b": 1.0, "a": 1.0},
                "fill_color": {"r": 1.0, "g": 1.0, "b": 1.0, "a": 1.0},
                "thickness": 2.0,
            }
        ],
        "texts": [],
    }


def _pairs_annotation(stamp: int, frame: int, det: Any, pairs: Any, H: np.ndarray) -> dict[str, Any]:
    from calibrefine_cli.geometry.homography import project_in_front

    green = {"r": 0.1, "g": 0.9, "b": 0.2, "a": 1.0}
    red = {"r": 1.0, "g": 0.15, "b": 0.1, "a": 1.0}
    circles, lines = [], []
    if pairs is not None:
        rows = np.flatnonzero(np.asarray(pairs["frame"]) == frame)
        for row in rows:
            u, v = det.camera_uv[int(pairs["camera_row"][row])]
            x, y = project_in_front(H, det.lidar_xy[[int(pairs["lidar_row"][row])]])[0]
            if not np.isfinite([x, y]).all():
                continue
            circles.append(
                {"timestamp": _time(stamp), "position": {"x": float(u), "y": float(v)}, "diameter": 14.0,
                 "thickness": 2.0, "fill_color": {**green, "a": 0.0}, "outline_color": green}
            )  # fmt: skip
            lines.append(
                {"timestamp": _time(stamp), "type": 4, "thickness": 2.0, "outline_color": red,
                 "points": [{"x": float(x) - 6, "y": float(y) - 6}, {"x": float(x) + 6, "y": float(y) + 6},
                            {"x": float(x) - 6, "y": float(y) + 6}, {"x": float(x) + 6, "y": float(y) - 6},
                            {"x": float(u), "y": float(v)}, {"x": float(x), "y": float(y)}]}
            )  # fmt: skip
    return {"circles": circles, "points": lines, "texts": []}
