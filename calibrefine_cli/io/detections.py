"""Per-frame views of the detection tables."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from calibrefine_cli.io.artifacts import read_table, rows_by_frame
from calibrefine_cli.io.workdir import WorkDir


@dataclass
class DetectionSet:
    """Detections of all frames with row indices into the detect tables."""

    frames: int
    camera_rows: list[np.ndarray]  # per frame: rows of camera.parquet
    lidar_rows: list[np.ndarray]  # per frame: rows of lidar.parquet
    camera_uv: np.ndarray  # (Nc, 2) box centers, px
    camera_boxes: np.ndarray  # (Nc, 4)
    lidar_xy: (
        np.ndarray
    )  # (Nl, 2) footprint centers fx, fy (minimum-area rectangle of the cluster on the ground), m
    lidar_xyz: np.ndarray  # (Nl, 3)
    image_size: tuple[int, int]
    lidar_shape: np.ndarray = field(
        default_factory=lambda: np.zeros((0, 4))
    )  # (Nl, 4) sx, sy, sz [m], points

    def within(self, first: int, last: int) -> DetectionSet:
        """The same detections with every frame outside [first, last] emptied (a segment of the recording)."""
        empty = np.zeros(0, np.int64)
        keep = [first <= frame <= last for frame in range(self.frames)]
        return dataclasses.replace(
            self,
            camera_rows=[rows if k else empty for rows, k in zip(self.camera_rows, keep, strict=True)],
            lidar_rows=[rows if k else empty for rows, k in zip(self.lidar_rows, keep, strict=True)],
        )

    def center_weights(self, margin_px: float) -> np.ndarray:
        """(Nc, 2) weights of each camera box center's u and v in a fit: 0 where the image border cuts the box
        across that axis (left or right edge: u; top or bottom: v), for there the visible center is not the
        object's; 1 elsewhere (and everywhere when the set holds centers without boxes)."""
        width, height = self.image_size
        boxes = self.camera_boxes
        if len(boxes) != len(self.camera_uv):
            return np.ones((len(self.camera_uv), 2))
        cut_u = (boxes[:, 0] <= margin_px) | (boxes[:, 2] >= width - 1 - margin_px)
        cut_v = (boxes[:, 1] <= margin_px) | (boxes[:, 3] >= height - 1 - margin_px)
        return np.column_stack([~cut_u, ~cut_v]).astype(float)

    def center_regions(self, margin_px: float) -> np.ndarray:
        """(Nc, 4) u_min, v_min, u_max, v_max, pixels: where each camera box's object center may lie. The box
        center, stretched to infinity across every edge the image border cuts (the object goes on past it)."""
        width, height = self.image_size
        u, v = self.camera_uv[:, 0], self.camera_uv[:, 1]
        regions = np.column_stack([u, v, u, v]).astype(float)
        boxes = self.camera_boxes
        if len(boxes) != len(self.camera_uv):
            return regions
        regions[boxes[:, 0] <= margin_px, 0] = -np.inf
        regions[boxes[:, 1] <= margin_px, 1] = -np.inf
        regions[boxes[:, 2] >= width - 1 - margin_px, 2] = np.inf
        regions[boxes[:, 3] >= height - 1 - margin_px, 3] = np.inf
        return regions

    def paired_frames(self) -> list[int]:
        """The frames with detections in both sensors."""
        return [f for f in range(self.frames) if len(self.camera_rows[f]) and len(self.lidar_rows[f])]


def load_detections(work: Path) -> DetectionSet:
    camera = read_table(WorkDir(work).camera_table)
    lidar = read_table(WorkDir(work).lidar_table)
    frames = read_table(WorkDir(work).frames)
    count = len(frames["frame"])
    camera_frame = camera["frame"] if len(camera.get("frame", [])) else np.zeros(0, np.int64)
    lidar_frame = lidar["frame"] if len(lidar.get("frame", [])) else np.zeros(0, np.int64)
    return DetectionSet(
        frames=count,
        camera_rows=rows_by_frame(camera_frame, count),
        lidar_rows=rows_by_frame(lidar_frame, count),
        camera_uv=np.column_stack([camera["u"], camera["v"]]).astype(float)
        if len(camera_frame)
        else np.zeros((0, 2)),
        camera_boxes=np.column_stack([camera[k] for k in ("u0", "v0", "u1", "v1")]).astype(float)
        if len(camera_frame)
        else np.zeros((0, 4)),
        lidar_xy=np.column_stack([lidar["fx"], lidar["fy"]]).astype(float)
        if len(lidar_frame)
        else np.zeros((0, 2)),
        lidar_xyz=np.column_stack([lidar["x"], lidar["y"], lidar["z"]]).astype(float)
        if len(lidar_frame)
        else np.zeros((0, 3)),
        image_size=(int(frames["image_width"][0]), int(frames["image_height"][0])),
        lidar_shape=np.column_stack([lidar[k] for k in ("sx", "sy", "sz", "points")]).astype(float)
        if len(lidar_frame)
        else np.zeros((0, 4)),
    )
