"""Bring-your-own detections: documented CSV/Parquet tables matched to frames by header stamp."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from calibrefine_cli.errors import InputError

CAMERA_COLUMNS = ("stamp_ns", "x0", "y0", "x1", "y1")
LIDAR_COLUMNS = ("stamp_ns", "cx", "cy", "cz", "sx", "sy", "sz", "yaw")
STAMP_TOLERANCE_NS = 1_000_000  # 1 ms: a row belongs to the frame whose stamp is this close


def read_detection_table(path: Path, required: tuple[str, ...]) -> dict[str, np.ndarray]:
    """Read a CSV or Parquet detection table; one clear error for a missing file or column."""
    if not path.is_file():
        raise InputError(f"{path}: no such detections file")
    if path.suffix.lower() == ".parquet":
        from calibrefine_cli.io.artifacts import read_table

        try:
            columns = read_table(path)
        except Exception as error:
            raise InputError(f"{path}: not a readable Parquet table ({error})") from error
    elif path.suffix.lower() == ".csv":
        import pyarrow.csv as pacsv

        try:
            table = pacsv.read_csv(path)
        except Exception as error:
            raise InputError(f"{path}: not a readable CSV table ({str(error).splitlines()[0]})") from error
        columns = {name: table.column(name).to_numpy(zero_copy_only=False) for name in table.column_names}
    else:
        raise InputError(f"{path}: detections must be a .csv or .parquet table")
    missing = [name for name in required if name not in columns]
    if missing:
        raise InputError(f"{path}: missing column(s) {', '.join(missing)}; required: {', '.join(required)}")
    for name in required:
        try:
            values = np.asarray(columns[name], float)
        except (TypeError, ValueError) as error:
            raise InputError(f"{path}: column '{name}' must be numeric") from error
        if not np.isfinite(values).all():
            raise InputError(f"{path}: column '{name}' holds empty or non-finite values")
    return columns


def assign_frames(stamps_ns: np.ndarray, frame_stamps_ns: np.ndarray) -> np.ndarray:
    """Frame index of each row by nearest stamp within 1 ms, or -1 when no frame is that close."""
    stamps = np.asarray(stamps_ns, np.int64)
    order = np.argsort(frame_stamps_ns)
    sorted_stamps = frame_stamps_ns[order]
    position = np.clip(np.searchsorted(sorted_stamps, stamps), 0, len(sorted_stamps) - 1)
    left = np.clip(position - 1, 0, len(sorted_stamps) - 1)
    nearest = np.where(
        np.abs(sorted_stamps[left] - stamps) < np.abs(sorted_stamps[position] - stamps), left, position
    )
    close = np.abs(sorted_stamps[nearest] - stamps) <= STAMP_TOLERANCE_NS
    return np.where(close, order[nearest], -1)
