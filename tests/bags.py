"""Hand-made bags for the bad-input tests: the simulator's bag writer with chosen stamps and cloud layouts."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from calibrefine_cli.io.pointcloud import array_to_cloud_fields
from calibrefine_cli.sim.simulate import _BagSink


def handmade_bag(
    path: Path,
    cloud_stamps_ns: list[int],
    image_stamps_ns: list[int],
    cloud_layout: dict[str, Any] | None = None,
    points: int = 2000,
) -> Path:
    """An mcap bag of random clouds (a ground plane and a box) and grey JPEG images at the given header stamps.

    cloud_layout: PointCloud2 fields to overwrite in every cloud message (point_step, row_step, width, height,
    fields as (name, offset, datatype) tuples), to build layouts a broken driver writes."""
    import cv2

    rng = np.random.default_rng(0)
    sink = _BagSink(path, "mcap", "jpeg", False)
    types = sink.typestore.types
    image = np.full((120, 160, 3), 90, np.uint8)
    cv2.rectangle(image, (40, 40), (80, 80), (20, 200, 20), -1)
    for index, stamp in enumerate(cloud_stamps_ns):
        xyz = np.column_stack(
            [rng.uniform(-20, 20, points), rng.uniform(-20, 20, points), rng.normal(-6.0, 0.02, points)]
        )
        columns = {
            "x": xyz[:, 0].astype(np.float32),
            "y": xyz[:, 1].astype(np.float32),
            "z": xyz[:, 2].astype(np.float32),
            "intensity": np.full(points, 0.5, np.float32),
        }
        fields, step, payload = array_to_cloud_fields(columns)
        layout = {
            "height": 1,
            "width": points,
            "point_step": step,
            "row_step": step * points,
            "fields": fields,
            **(cloud_layout or {}),
        }
        point_field = types["sensor_msgs/msg/PointField"]
        message = types["sensor_msgs/msg/PointCloud2"](
            header=sink._header(stamp, "lidar"),
            height=layout["height"],
            width=layout["width"],
            fields=[point_field(name=n, offset=o, datatype=d, count=1) for n, o, d in layout["fields"]],
            is_bigendian=False,
            point_step=layout["point_step"],
            row_step=layout["row_step"],
            data=np.frombuffer(payload, np.uint8),
            is_dense=True,
        )
        sink._write("cloud", 1_000_000_000 + index * 100_000_000, message, "sensor_msgs/msg/PointCloud2")
    for index, stamp in enumerate(image_stamps_ns):
        sink.image(1_000_000_000 + index * 66_000_000 + 1, stamp, image, 90)
    sink.close()
    return path
