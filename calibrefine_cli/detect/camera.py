"""Camera detection against a static background (fixed pole-mounted cameras).

The background is the per-pixel median over frames sampled across the whole bag, so the first
frames are detected as well as the last; where traffic covers a spot most of the time, the median of the
frames that agree most (`traffic_robust_background`). Each frame is brightness-normalized against it (a global
gain), shadow-like darkening with unchanged chroma is ignored, and the foreground mask is cleaned
with morphology before connected components give the blobs. Fragments of one object cut apart by a
pole are merged back (same rows, small gap, same chroma); a blob of two occluding objects of clearly
different chroma is split in two. A monochrome camera (a background with no chroma: mono8, or a grey JPEG)
has no chroma to tell a shadow from a dark object or two objects apart, so neither rule runs there: a dark
vehicle on a lighter road is kept, and shadows stay in its blob.
"""

from __future__ import annotations

import os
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


def temporal_median(frames: np.ndarray, bands: int = 32) -> np.ndarray:
    """Per-pixel median over axis 0 of (F, H, W, ...) frames, equal to np.median(frames, axis=0).

    Computed in horizontal bands on a thread pool: numpy's partition releases the GIL, and bands that
    fit in cache are faster even on one thread (40 frames of 960x540x3: 1.3 s -> 0.35 s on 2 cores)."""
    from concurrent.futures import ThreadPoolExecutor

    rows = frames.shape[1]
    edges = np.linspace(0, rows, min(bands, rows) + 1).astype(int)
    with ThreadPoolExecutor(max(1, min(4, os.cpu_count() or 1))) as pool:
        parts = list(
            pool.map(lambda k: np.median(frames[:, edges[k] : edges[k + 1]], axis=0), range(len(edges) - 1))
        )
    return np.concatenate(parts, axis=0)


def connected_components(mask: np.ndarray) -> tuple[int, np.ndarray, np.ndarray]:
    """8-connected components of an (H, W) uint8 mask: (count with the background, (H, W) labels, (count, 5)
    int32 stats x, y, w, h, area), as `cv2.connectedComponentsWithStats`.

    The labels are 16-bit whenever they fit (OpenCV raises past 65,534 components; then 32-bit): the same labels
    and stats, measured 3x faster on 960 x 540 masks."""
    import cv2

    try:
        count, labels, stats, _ = cv2.connectedComponentsWithStats(mask, connectivity=8, ltype=cv2.CV_16U)
    except cv2.error:
        count, labels, stats, _ = cv2.connectedComponentsWithStats(mask, connectivity=8, ltype=cv2.CV_32S)
    return count, labels, stats


def channel_max(image: np.ndarray) -> np.ndarray:
    """(H, W) uint8 largest of the three channels of an (H, W, 3) uint8 image (numpy's max over axis 2 is ~10x
    slower than OpenCV's)."""
    import cv2

    blue, green, red = cv2.split(image)
    return cv2.max(cv2.max(blue, green), red)


def traffic_robust_background(
    frames: np.ndarray, support: float = 0.5, tolerance: float = 16.0, bin_width: int = 16
) -> np.ndarray:
    """(H, W, 3) uint8 background of (F, H, W, 3) uint8 BGR frames.

    Where at least `support` of the frames lie within `tolerance` levels of the per-pixel median in every channel,
    the median. Elsewhere (a stop line or crosswalk that traffic covers most of the time, where the median mixes
    vehicles and is no frame's content) the median of the frames in the most populated grey window, three
    `bin_width` bins wide, then of those within `tolerance` of that in every channel: the free road looks alike
    whenever it is seen, and outnumbers any one vehicle's colour. support 0: the plain median."""
    import cv2

    from calibrefine_cli.detect.lidar import nan_percentile

    median = temporal_median(frames).astype(np.uint8)
    if support <= 0 or len(frames) < 3:
        return median
    near_median = np.zeros(median.shape[:2], np.int32)
    for frame in frames:  # frame by frame: no (F, H, W, 3) temporary
        near_median += channel_max(cv2.absdiff(frame, median)) <= tolerance
    rows, cols = np.nonzero(near_median < support * len(frames))
    if rows.size == 0:
        return median
    grey = [cv2.cvtColor(frame, cv2.COLOR_BGR2GRAY)[rows, cols] for frame in frames]
    samples = np.stack(grey).astype(np.int16)  # (F, N)
    bins = samples // bin_width
    counts = np.stack([(bins == b).sum(axis=0) for b in range(256 // bin_width)])  # (B, N)
    windowed = counts.copy()
    windowed[1:] += counts[:-1]
    windowed[:-1] += counts[1:]
    inside = np.abs(bins - windowed.argmax(axis=0)[None]) <= 1  # (F, N)
    colours = frames[:, rows, cols].astype(np.float32)  # (F, N, 3)
    estimate = nan_percentile(np.where(inside[..., None], colours, np.nan), 50.0)
    # then only the frames whose colour (not just grey) agrees with that estimate: a vehicle of the road's grey
    # but another hue is left out
    agrees = np.abs(colours - estimate[None]).max(axis=2) <= tolerance
    refined = nan_percentile(np.where(agrees[..., None], colours, np.nan), 50.0)
    background = median.copy()
    background[rows, cols] = np.clip(np.where(np.isfinite(refined), refined, estimate) + 0.5, 0, 255).astype(
        np.uint8
    )
    return background


class BackgroundModel:
    """Traffic-robust median background (`traffic_robust_background`) of sampled frames at the processing scale."""

    def __init__(
        self, frames: list[np.ndarray], config: CameraDetectConfig, full_size: tuple[int, int] | None = None
    ) -> None:
        """frames: BGR images at full resolution or already reduced (e.g. decoded at half size);
        full_size: (width, height) of the full-resolution image, pixels (default: the first frame's)."""
        import cv2

        if not frames:
            raise ValueError("a background needs at least one frame")
        self.config = config
        self.full_size = full_size or (frames[0].shape[1], frames[0].shape[0])
        self.size = (round(self.full_size[0] * config.scale), round(self.full_size[1] * config.scale))
        small = [self._shrink(frame) for frame in frames]
        self.background = traffic_robust_background(np.stack(small), config.background_support)
        grey = cv2.cvtColor(self.background, cv2.COLOR_BGR2GRAY)
        self.monochrome = is_monochrome(self.background)
        self.diff_threshold = config.mono_diff_threshold if self.monochrome else config.diff_threshold
        self.background_grey_sample = grey[::4, ::4].astype(np.float32) + 1.0
        kernel = 3 if config.scale <= 0.5 else 5
        self.open_kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (kernel, kernel))
        self.close_kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * kernel + 1, 2 * kernel + 1))

    def _shrink(self, frame: np.ndarray) -> np.ndarray:
        """The frame at the processing scale (a frame already at that size is returned as is)."""
        import cv2

        if (frame.shape[1], frame.shape[0]) == self.size:
            return frame
        return cv2.resize(frame, self.size, interpolation=cv2.INTER_AREA)

    def foreground(self, frame: np.ndarray) -> np.ndarray:
        """(h, w) uint8 mask at the processing scale (255 = foreground)."""
        return self._foreground(frame)[0]

    def _foreground(self, frame: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Foreground mask and the brightness-normalized frame, both at the processing scale."""
        import cv2

        small = self._shrink(frame)
        grey = cv2.cvtColor(small[::4, ::4], cv2.COLOR_BGR2GRAY).astype(np.float32) + 1.0
        gain = float(np.median(grey / self.background_grey_sample))
        normalized = cv2.convertScaleAbs(small, alpha=1.0 / max(gain, 1e-3))
        difference = cv2.absdiff(normalized, self.background)
        _, mask = cv2.threshold(channel_max(difference), self.diff_threshold, 255, cv2.THRESH_BINARY)
        moving = cv2.findNonZero(mask)  # int32 x, y of the moving pixels; faster than np.nonzero
        if moving is not None and not self.monochrome:
            cols, rows = moving.reshape(-1, 2).T
            flat = rows * mask.shape[1] + cols  # take() by flat index: ~6x faster than [rows, cols]
            # shadow: darker by a similar factor in every channel (chroma kept) -> not foreground
            ratio = (np.take(normalized.reshape(-1, 3), flat, axis=0).astype(np.float32) + 1.0) / (
                np.take(self.background.reshape(-1, 3), flat, axis=0).astype(np.float32) + 1.0
            )
            high = np.maximum(np.maximum(ratio[:, 0], ratio[:, 1]), ratio[:, 2])
            low = np.minimum(np.minimum(ratio[:, 0], ratio[:, 1]), ratio[:, 2])
            shadow = (high < 0.92) & (low > 0.45) & (high - low < 0.06)
            np.put(mask, flat[shadow], 0)
        mask = cv2.morphologyEx(mask, cv2.MORPH_OPEN, self.open_kernel)
        return cv2.morphologyEx(mask, cv2.MORPH_CLOSE, self.close_kernel), normalized

    def detect(self, frame: np.ndarray) -> CameraDetections:
        """Boxes of the foreground blobs: side-by-side fragments of one object merged, blobs of two
        differently colored objects split (see `_merge_fragments` and `_split`)."""
        mask, normalized = self._foreground(frame)
        _, labels, stats = connected_components(mask)
        scale = self.config.scale
        boxes, scores = [], []
        size_factor = self.full_size[0] / 1920.0  # size limits are stated for a 1920 px wide image
        min_area = self.config.min_area_px * (scale * size_factor) ** 2
        min_side = self.config.min_box_px * scale * size_factor
        use_chroma = self.config.split_chroma > 0 and not self.monochrome
        chroma = normalized if use_chroma else None  # chromaticity is computed inside blob boxes only
        groups = self._merge_fragments(
            labels, stats, chroma, min_area / 4, self.config.merge_gap_px * scale * size_factor
        )
        for members in groups:
            x0 = min(int(stats[m, 0]) for m in members)
            y0 = min(int(stats[m, 1]) for m in members)
            x1 = max(int(stats[m, 0] + stats[m, 2]) for m in members)
            y1 = max(int(stats[m, 1] + stats[m, 3]) for m in members)
            w, h = x1 - x0, y1 - y0
            area = int(sum(int(stats[m, 4]) for m in members))
            if area < min_area or w < min_side or h < min_side:
                continue
            parts: list[tuple[int, int, int, int, int]] = []
            if chroma is not None and area >= 4 * min_area:
                window = labels[y0:y1, x0:x1]
                blob = window == members[0] if len(members) == 1 else np.isin(window, members)
                parts = self._split(blob, chromaticity(chroma[y0:y1, x0:x1]), min_area, min_side)
            for px, py, pw, ph, part_area in parts or [(0, 0, w, h, area)]:
                fill = part_area / float(pw * ph)
                u0, v0 = x0 + px, y0 + py
                boxes.append([u0 / scale, v0 / scale, (u0 + pw) / scale, (v0 + ph) / scale])
                scores.append(min(1.0, 0.5 + 0.5 * fill))
        if not boxes:
            return CameraDetections.empty()
        array = np.array(boxes, float)
        array[:, [0, 2]] = np.clip(array[:, [0, 2]], 0, self.full_size[0])
        array[:, [1, 3]] = np.clip(array[:, [1, 3]], 0, self.full_size[1])
        return CameraDetections(array, np.array(scores), np.full(len(boxes), "", dtype="<U16"))

    def _merge_fragments(
        self, labels: np.ndarray, stats: np.ndarray, chroma: np.ndarray | None, min_area: float, gap: float
    ) -> list[list[int]]:
        """Components grouped into objects: side-by-side fragments of one object (split by a pole or a
        sign in front of it) share most of their rows, lie within `gap` pixels and have the same chroma.

        `chroma` is the brightness-normalized BGR frame (None: merge by geometry alone)."""
        kept = [i for i in range(1, len(stats)) if stats[i, 4] >= min_area]
        means: dict[int, np.ndarray] = {}

        def mean_chroma(i: int) -> np.ndarray:  # only for components a neighbour could merge with
            if i not in means:
                assert chroma is not None
                x, y, w, h = (int(v) for v in stats[i, :4])
                inside = labels[y : y + h, x : x + w] == i
                means[i] = inside_pixels(chromaticity(chroma[y : y + h, x : x + w]), inside).mean(axis=0)
            return means[i]

        parent = {i: i for i in kept}

        def root(i: int) -> int:
            while parent[i] != i:
                parent[i] = parent[parent[i]]
                i = parent[i]
            return i

        # every pair of kept components at once: the rows they share, and the horizontal gap between them, pixels
        x, y, w, h = stats[kept, :4].astype(np.int64).T
        shared_rows = np.minimum.outer(y + h, y + h) - np.maximum.outer(y, y)
        horizontal_gap = np.maximum(np.subtract.outer(x, x + w).T, np.subtract.outer(x, x + w))
        beside = (shared_rows >= 0.6 * np.minimum.outer(h, h)) & (horizontal_gap <= gap)
        for a_index, b_index in np.argwhere(np.triu(beside, 1)).tolist():  # in the order of the kept list
            a, b = kept[a_index], kept[b_index]
            if (
                chroma is not None
                and float(np.linalg.norm(mean_chroma(a) - mean_chroma(b))) >= self.config.split_chroma
            ):
                continue
            parent[root(b)] = root(a)
        groups: dict[int, list[int]] = {}
        for i in kept:
            groups.setdefault(root(i), []).append(i)
        return list(groups.values())

    def _split(
        self, blob: np.ndarray, chroma: np.ndarray, min_area: float, min_side: float
    ) -> list[tuple[int, int, int, int, int]]:
        """Boxes (x, y, w, h, area) within a blob when it holds two objects of clearly different chroma.

        Occluding objects merge into one foreground blob. Shading scales R, G and B alike, so it leaves the
        rg chromaticity unchanged: a two-cluster split of the blob's chromaticity whose centres lie
        `split_chroma` apart and whose parts are each a sizeable connected region separates the objects;
        otherwise the blob stays whole ([]).
        """
        import cv2

        pixels = inside_pixels(chroma, blob)
        if len(pixels) < 8:
            return []
        criteria = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 10, 1.0)
        sample = np.ascontiguousarray(pixels[:: max(1, len(pixels) // 2000)])
        cv2.setRNGSeed(0)  # k-means++ seeding draws from OpenCV's RNG: same boxes in any run or thread
        _, _, centers = cv2.kmeans(sample, 2, None, criteria, 2, cv2.KMEANS_PP_CENTERS)
        if float(np.linalg.norm(centers[0] - centers[1])) < self.config.split_chroma:
            return []
        nearest = _squared_distance(pixels, centers[1]) < _squared_distance(pixels, centers[0])
        blob_pixels = len(pixels)
        parts = []
        for cluster in (0, 1):
            region = np.zeros(blob.shape, np.uint8)
            region[blob] = (nearest == cluster).astype(np.uint8) * 255  # False/True = cluster 0/1
            opened = cv2.morphologyEx(region, cv2.MORPH_OPEN, self.open_kernel)
            count, _, stats = connected_components(opened)
            for index in range(1, count):
                x, y, w, h, area = stats[index]
                if (
                    area >= min_area
                    and w >= min_side
                    and h >= min_side
                    and area >= self.config.split_min_fraction * blob_pixels
                ):
                    parts.append((int(x), int(y), int(w), int(h), int(area)))
        return parts if len(parts) >= 2 else []


def is_monochrome(image: np.ndarray, tolerance: int = 2) -> bool:
    """Whether an (H, W, 3) uint8 BGR image holds no chroma: 99 % of its pixels have channels within `tolerance`
    grey levels of each other (a mono camera, decoded to three equal channels up to JPEG noise)."""
    sample = image[::4, ::4].astype(np.int16)
    spread = sample.max(axis=2) - sample.min(axis=2)
    return bool(np.percentile(spread, 99) <= tolerance)


def inside_pixels(image: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """(N, C) values of an (H, W, C) image at the N true pixels of an (H, W) bool mask, in row order: `image[mask]`,
    ~10x faster on blob-sized windows."""
    return np.compress(mask.reshape(-1), image.reshape(-1, image.shape[2]), axis=0)


def _squared_distance(points: np.ndarray, center: np.ndarray) -> np.ndarray:
    """(N,) squared distance of (N, 2) points to a (2,) center."""
    return (points[:, 0] - center[0]) ** 2 + (points[:, 1] - center[1]) ** 2


def chromaticity(image: np.ndarray) -> np.ndarray:
    """(h, w, 2) float32 rg chromaticity x 100 of a BGR image: R / (R + G + B), G / (R + G + B), shading-invariant."""
    pixels = image.astype(np.float32) + 1.0
    scale = 100.0 / (pixels[:, :, 0] + pixels[:, :, 1] + pixels[:, :, 2])  # not sum(axis=2): 5x slower
    out = np.empty((*image.shape[:2], 2), np.float32)
    out[:, :, 0] = pixels[:, :, 2] * scale
    out[:, :, 1] = pixels[:, :, 1] * scale
    return out


def crop_boxes(frame: np.ndarray, boxes: np.ndarray, size: int, frame_scale: float = 1.0) -> np.ndarray:
    """(N, size, size, 3) uint8 crops of `boxes` (padded by 10%) from a BGR frame.

    boxes: (N, 4) u0, v0, u1, v1 in full-resolution pixels; frame_scale: the frame's size relative to
    full resolution (0.5 for an image decoded at half size)."""
    import cv2

    height, width = frame.shape[:2]
    crops = np.zeros((len(boxes), size, size, 3), np.uint8)
    for index, (u0, v0, u1, v1) in enumerate(np.asarray(boxes, float) * frame_scale):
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
