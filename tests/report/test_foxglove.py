"""`calib report --mcap`: an MCAP that Foxglove reads, checked by reading it back with the mcap library."""

from __future__ import annotations

import base64
import json
from pathlib import Path

import cv2
import numpy as np
from mcap.reader import make_reader

from calibrefine_cli.io.artifacts import read_table
from tests.conftest import RefinedSite, run_calib


def test_the_mcap_holds_images_projected_points_pairs_and_the_tf(
    refined_site: RefinedSite, tmp_path: Path
) -> None:
    path = tmp_path / "view.mcap"
    result = run_calib(
        "report",
        "-w",
        str(refined_site.work),
        "--out",
        str(tmp_path / "report"),
        "--no-figures",
        "--mcap",
        str(path),
    )
    assert result.returncode == 0, result.stderr
    frames = len(read_table(refined_site.work / "extract" / "frames.parquet")["frame"])
    pairs = read_table(refined_site.work / "refine" / "pairs.parquet")
    with open(path, "rb") as stream:
        reader = make_reader(stream)
        summary = reader.get_summary()
        assert summary is not None and summary.statistics is not None
        schemas = {schema.id: schema.name for schema in summary.schemas.values()}
        topics = {channel.topic: schemas[channel.schema_id] for channel in summary.channels.values()}
        assert topics == {
            "/calibrefine/image": "foxglove.CompressedImage",
            "/calibrefine/lidar_points": "foxglove.ImageAnnotations",
            "/calibrefine/pairs": "foxglove.ImageAnnotations",
            "/tf": "foxglove.FrameTransform",
        }
        counts = {summary.channels[c].topic: n for c, n in summary.statistics.channel_message_counts.items()}
        assert counts == {
            "/calibrefine/image": frames, "/calibrefine/lidar_points": frames, "/calibrefine/pairs": frames, "/tf": 1,
        }  # fmt: skip
        assert all(channel.message_encoding == "json" for channel in summary.channels.values())
        messages: dict[str, list[dict[str, object]]] = {}
        for _, channel, message in reader.iter_messages():
            messages.setdefault(channel.topic, []).append(json.loads(message.data))
    image = cv2.imdecode(
        np.frombuffer(base64.b64decode(str(messages["/calibrefine/image"][5]["data"])), np.uint8), 1
    )
    assert image is not None
    height, width = image.shape[:2]
    assert (width, height) == (640, 360)
    points = messages["/calibrefine/lidar_points"][5]["points"][0]["points"]  # type: ignore[index]
    assert len(points) > 100 and all(0 <= p["x"] < width and 0 <= p["y"] < height for p in points)
    for frame in (5, 40):
        circles = messages["/calibrefine/pairs"][frame]["circles"]
        assert len(circles) == int(np.sum(np.asarray(pairs["frame"]) == frame))  # type: ignore[arg-type]
    tf = messages["/tf"][0]
    document = json.loads((tmp_path / "report" / "extrinsic.json").read_text())
    assert (tf["parent_frame_id"], tf["child_frame_id"]) == (
        document["parent_frame"],
        document["child_frame"],
    )
    np.testing.assert_allclose([tf["translation"][k] for k in "xyz"], document["translation_xyz_m"])  # type: ignore[index]
