"""Camera detection against a static background (fixed pole-mounted cameras).

The background is the per-pixel median over frames sampled across the whole bag, so the first
frames are detected as well as the last. Each frame is brightness-normalized against it (a global
gain), shadow-like darkening with unchanged chroma is ignored, and the foreground mask is cleaned
with morphology before connected components give the boxes.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from calibrefine_cli.config import CameraDetectConfig


@dataclass(frozen=True)
class CameraDetections:
    boxes: np.ndarray  # (N, 4) float64 u0, v0, u1, v1, pixels (full resolution)
    scores: np.ndarray  # (N,) float64 in [0, 1]
    labels: np.ndarray  # (N,) str ('' when unknown)

    @staticmethod
    def empty() -> CameraDetections:
        return CameraDetections(np.zeros((0, 4)), np.zeros(0), np.zeros(0, dtype="<U16"))


class BackgroundModel:
    """Median background of sampled frames at the processing scale."""

    def __init__(self, frames: list[np.ndarray], config: CameraDetectConfig) -> None:
        import cv2

        if not frames:
            raise ValueError("a background needs at least one frame")
        self.config = config
        self.full_size = (frames[0].shape[1], frames[0].shape[0])
        small = [self._shrink(frame) for frame in frames]
        self.background = np.median(np.stack(small), axis=0).astype(np.uint8)
        grey = cv2.cvtColor(self.background, cv2.COLOR_BGR2GRAY)
        self.background_grey_sample = grey[::4, ::4].astype(np.float32) + 1.0
        kernel = 3 if config.scale <= 0.5 else 5
        self.open_kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (kernel, kernel))
        self.close_kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * kernel + 1, 2 * kernel + 1))

    def _shrink(self, frame: np.ndarray) -> np.ndarray:
        import cv2

        if self.config.scale == 1.0:
            return frame
        size = (
            round(frame.shape[1] * self.config.scale),
            round(frame.shape[0] * self.config.scale),
        )
        return cv2.resize(frame, size, interpolation=cv2.INTER_AREA)

    def foreground(self, frame: np.ndarray) -> np.ndarray:
        """(h, w) uint8 mask at the processing scale (255 = foreground)."""
        import cv2

        small = self._shrink(frame)
        grey = cv2.cvtColor(small[::4, ::4], cv2.COLOR_BGR2GRAY).astype(np.float32) + 1.0
        gain = float(np.median(grey / self.background_grey_sample))
        normalized = cv2.convertScaleAbs(small, alpha=1.0 / max(gain, 1e-3))
        difference = cv2.absdiff(normalized, self.background)
        moving = difference.max(axis=2) > self.config.diff_threshold
        rows, cols = np.nonzero(moving)
        if len(rows):
            # shadow: darker by a similar factor in every channel (chroma kept) -> not foreground
            ratio = (normalized[rows, cols].astype(np.float32) + 1.0) / (
                self.background[rows, cols].astype(np.float32) + 1.0
            )
            high, low = ratio.max(axis=1), ratio.min(axis=1)
            shadow = (high < 0.92) & (low > 0.45) & (high - low < 0.06)
            moving[rows[shadow], cols[shadow]] = False
        mask = moving.astype(np.uint8) * 255
        mask = cv2.morphologyEx(mask, cv2.MORPH_OPEN, self.open_kernel)
        return cv2.morphologyEx(mask, cv2.MORPH_CLOSE, self.close_kernel)

    def detect(self, frame: np.ndarray) -> CameraDetections:
        import cv2

        mask = self.foreground(frame)
        count, _, stats, _ = cv2.connectedComponentsWithStats(mask, connectivity=8)
        scale = self.config.scale
        boxes, scores = [], []
        size_factor = self.full_size[0] / 1920.0  # size limits are stated for a 1920 px wide image
        min_area = self.config.min_area_px * (scale * size_factor) ** 2
        min_side = self.config.min_box_px * scale * size_factor
        for index in range(1, count):
            x, y, w, h, area = stats[index]
            if area < min_area or w < min_side or h < min_side:
                continue
            fill = area / float(w * h)
            boxes.append([x / scale, y / scale, (x + w) / scale, (y + h) / scale])
            scores.append(min(1.0, 0.5 + 0.5 * fill))
        if not boxes:
            return CameraDetections.empty()
        array = np.array(boxes, float)
        array[:, [0, 2]] = np.clip(array[:, [0, 2]], 0, self.full_size[0])
        array[:, [1, 3]] = np.clip(array[:, [1, 3]], 0, self.full_size[1])
        return CameraDetections(array, np.array(scores), np.full(len(boxes), "", dtype="<U16"))


def crop_boxes(frame: np.ndarray, boxes: np.ndarray, size: int) -> np.ndarray:
    """(N, size, size, 3) uint8 crops of `boxes` (padded by 10%) from a BGR frame."""
    import cv2

    height, width = frame.shape[:2]
    crops = np.zeros((len(boxes), size, size, 3), np.uint8)
    for index, (u0, v0, u1, v1) in enumerate(boxes):
        pad_u, pad_v = 0.1 * (u1 - u0), 0.1 * (v1 - v0)
        a, b = int(max(0, u0 - pad_u)), int(max(0, v0 - pad_v))
        c, d = int(min(width, np.ceil(u1 + pad_u))), int(min(height, np.ceil(v1 + pad_v)))
        if c - a < 1 or d - b < 1:
            continue
        crops[index] = cv2.resize(frame[b:d, a:c], (size, size), interpolation=cv2.INTER_AREA)
    return crops


class YoloDetector:
    """A user-supplied Ultralytics YOLO weights file (optional extra; never downloads)."""

    def __init__(self, weights: str | None) -> None:
        from pathlib import Path

        from calibrefine_cli.errors import InputError

        if weights is None:
            raise InputError("--camera-detector yolo needs --weights FILE (an Ultralytics .pt file)")
        if not Path(weights).is_file():
            raise InputError(
                f"{weights}: no such weights file; pass an existing Ultralytics .pt with --weights"
            )
        try:
            from ultralytics import YOLO
        except ImportError as error:
            raise InputError(
                "--camera-detector yolo needs the optional extra: pip install 'calibrefine[yolo]'"
            ) from error
        self.model = YOLO(weights)

    def detect(self, frame: np.ndarray) -> CameraDetections:
        result = self.model.predict(frame, verbose=False)[0]
        boxes = result.boxes.xyxy.cpu().numpy().astype(float)
        scores = result.boxes.conf.cpu().numpy().astype(float)
        names = result.names
        labels = np.array([str(names[int(c)]) for c in result.boxes.cls.cpu().numpy()], dtype="<U16")
        return CameraDetections(boxes, scores, labels)
