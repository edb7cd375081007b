"""sensor_msgs/PointCloud2 <-> numpy, for any field layout (padding, endianness, float64, organized)."""

from __future__ import annotations

from typing import Any

import numpy as np

from calibrefine_cli.errors import InputError

# PointField datatype codes 1..8 -> numpy type characters
DATATYPES = {1: "i1", 2: "u1", 3: "i2", 4: "u2", 5: "i4", 6: "u4", 7: "f4", 8: "f8"}
DATATYPE_CODES = {"i1": 1, "u1": 2, "i2": 3, "u2": 4, "i4": 5, "u4": 6, "f4": 7, "f8": 8}


def cloud_dtype(fields: list[Any], point_step: int, big_endian: bool) -> np.dtype:
    """The structured dtype of one point from a message's `fields` (names, offsets, datatypes)."""
    order = ">" if big_endian else "<"
    names, formats, offsets = [], [], []
    if point_step <= 0:
        raise InputError(f"PointCloud2 point_step is {point_step}; a point needs at least one byte")
    for item in fields:
        if item.datatype not in DATATYPES:
            raise InputError(f"PointCloud2 field '{item.name}' has unknown datatype {item.datatype}")
        if item.name in names:
            raise InputError(f"PointCloud2 names the field '{item.name}' twice")
        count = max(int(getattr(item, "count", 1) or 1), 1)
        code = order + DATATYPES[item.datatype]
        end = int(item.offset) + count * np.dtype(code).itemsize
        if item.offset < 0 or end > point_step:
            raise InputError(
                f"PointCloud2 field '{item.name}' spans bytes {item.offset}-{end} of a {point_step}-byte point "
                "(point_step smaller than its fields): the driver's cloud layout is inconsistent"
            )
        names.append(item.name)
        formats.append(code if count == 1 else (code, (count,)))
        offsets.append(item.offset)
    try:
        return np.dtype({"names": names, "formats": formats, "offsets": offsets, "itemsize": point_step})
    except ValueError as error:  # overlapping fields
        raise InputError(f"PointCloud2 fields do not fit a {point_step}-byte point ({error})") from error


def cloud_to_array(message: Any) -> tuple[np.ndarray, int]:
    """Convert a PointCloud2 to an (N, 5) float32 array of x, y, z (m), intensity, ring.

    Missing intensity/ring fields become 0 and -1. Non-finite points are dropped.

    Returns:
        The array and the number of dropped non-finite points.
    """
    count = int(message.width) * int(message.height)
    if count == 0:
        return np.zeros((0, 5), np.float32), 0
    dtype = cloud_dtype(list(message.fields), int(message.point_step), bool(message.is_bigendian))
    data = np.asarray(message.data, dtype=np.uint8)
    width, height, point_step = int(message.width), int(message.height), int(message.point_step)
    row_step = int(message.row_step) or point_step * width
    if row_step < point_step * width:
        raise InputError(
            f"PointCloud2 row_step {row_step} is shorter than a row of {width} points of {point_step} bytes: "
            "the driver's cloud layout is inconsistent"
        )
    if height > 1 and row_step != point_step * width:
        if data.size < height * row_step:
            raise InputError(
                f"PointCloud2 holds {data.size} bytes, {height * row_step} expected for {height} rows of "
                f"{row_step} bytes: the message is truncated or its height/row_step are wrong"
            )
        rows = data[: height * row_step].reshape(height, row_step)[:, : point_step * width]
        data = np.ascontiguousarray(rows).reshape(-1)
    needed = count * dtype.itemsize
    if data.size < needed:
        raise InputError(
            f"PointCloud2 holds {data.size} bytes, {needed} expected for {width} x {height} points of "
            f"{point_step} bytes: the message is truncated or its width/height are wrong"
        )
    points = np.frombuffer(data[:needed].tobytes(), dtype=dtype, count=count)
    names = dtype.names or ()
    for axis in ("x", "y", "z"):
        if axis not in names:
            raise InputError(f"PointCloud2 has no '{axis}' field (fields: {', '.join(names)})")
    out = np.empty((count, 5), np.float32)
    out[:, 0] = points["x"]
    out[:, 1] = points["y"]
    out[:, 2] = points["z"]
    intensity_name = next((n for n in ("intensity", "reflectivity", "i") if n in names), None)
    out[:, 3] = points[intensity_name] if intensity_name else 0.0
    ring_name = next((n for n in ("ring", "channel", "laser_id") if n in names), None)
    out[:, 4] = points[ring_name] if ring_name else -1.0
    finite = np.isfinite(out[:, :3]).all(axis=1)
    dropped = int(count - finite.sum())
    return (out[finite] if dropped else out), dropped


def array_to_cloud_fields(columns: dict[str, np.ndarray]) -> tuple[list[tuple[str, int, int]], int, bytes]:
    """Pack named 1-D columns into PointCloud2 payload.

    Returns:
        [(name, offset, datatype)], point_step (bytes), data (bytes).
    """
    names = list(columns)
    dtype = np.dtype([(name, columns[name].dtype.newbyteorder("<")) for name in names])
    packed = np.empty(len(next(iter(columns.values()))), dtype=dtype)
    for name in names:
        packed[name] = columns[name]
    fields = []
    for name in names:
        offset = dtype.fields[name][1] if dtype.fields else 0
        fields.append((name, int(offset), DATATYPE_CODES[columns[name].dtype.str[1:]]))
    return fields, dtype.itemsize, packed.tobytes()
