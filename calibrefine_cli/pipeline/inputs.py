"""What the stage runners read from a work directory for the algorithms: arrays and dataclasses."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from calibrefine_cli.config import RefineConfig
from calibrefine_cli.detect.motion import CameraMove
from calibrefine_cli.io.arrays import NpyRows
from calibrefine_cli.io.artifacts import read_json, read_table
from calibrefine_cli.io.detections import DetectionSet, load_detections
from calibrefine_cli.io.workdir import WorkDir
from calibrefine_cli.match.train import TrainingData


def training_data(work: Path, det: DetectionSet | None = None) -> TrainingData:
    """The CFD's inputs of a detected work dir: detections, crops (Nc, S, S, 3) and point samples (Nl, P, 4)
    (read by rows from their files when asked for), with no labels yet."""
    det = det or load_detections(work)
    paths = WorkDir(work)
    crops, points = NpyRows(paths.crops), NpyRows(paths.points)
    return TrainingData(
        det, crops, points, set(), np.full(len(crops), -1, np.int64), np.full(len(points), -1, np.int64)
    )


def lidar_up(work: Path) -> float:
    """+1 when the LiDAR sits above its ground plane (z = a x + b y + c with c < 0), -1 below (mounted upside
    down); +1 when the detect stage wrote no ground plane."""
    path = WorkDir(work).ground
    if not path.is_file():
        return 1.0
    c = read_json(path).get("c")
    return -1.0 if isinstance(c, (int, float)) and np.isfinite(c) and c > 0 else 1.0


def automatic_detectors(work: Path) -> bool:
    """Whether the detect stage ran a detector that learns from the bag (a background model) on either side;
    for a joint work dir, in any of its captures."""
    manifest = WorkDir(work).manifest("detect")
    params = read_json(manifest).get("params", {}) if manifest.is_file() else {}
    if "captures" in params:
        return any(automatic_detectors(Path(capture)) for capture in params["captures"])
    return any((params.get(side) or {}).get("detector") == "background" for side in ("camera", "lidar"))


def coarse_pairs(work: Path) -> list[tuple[int, int, int]]:
    """(frame, camera row, lidar row) of the matched pairs the coarse fit used (its block sample): the paper's
    initial accumulated set A of the iterative refinement."""
    paths = WorkDir(work)
    matched = read_table(paths.matched_pairs)
    used = read_table(paths.coarse_residuals)["sampled"].astype(bool)
    return [
        (int(f), int(c), int(lidar_row))
        for f, c, lidar_row, keep in zip(
            matched["frame"], matched["camera_row"], matched["lidar_row"], used, strict=True
        )
        if keep
    ]


def image_width(work: Path) -> int:
    """The camera images' width, pixels, as the detect stage recorded it."""
    return int(read_table(WorkDir(work).frames)["image_width"][0])


def recorded_camera_moves(work: Path, config: RefineConfig) -> list[CameraMove]:
    """The camera's moves that the detect stage's image registration shows (`detect.motion.camera_moves`, with
    `config`'s pixels already scaled to the image); none when `refine.image_motion` is off or the work dir has no
    registration (a joint work dir: each capture has its own)."""
    from calibrefine_cli.detect.motion import camera_moves
    from calibrefine_cli.refine.iterative import motion_settings

    path = WorkDir(work).camera_motion
    if not config.image_motion or not path.is_file():
        return []
    table = read_table(path)
    order = np.argsort(table["frame"])
    shifts = np.column_stack([table["shift_u"][order], table["shift_v"][order]])
    return camera_moves(shifts, motion_settings(config))
