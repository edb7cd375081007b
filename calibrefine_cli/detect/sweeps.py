"""LiDAR detection of sweeps: the range-image background of a capture, then clusters per sweep.

Used by the detect stage in its own process or in the worker beside the camera (`detect/worker.py`).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from calibrefine_cli.config import LidarDetectConfig
from calibrefine_cli.detect.lidar import Clusters, RangeBackground, clusters_from_boxes
from calibrefine_cli.io.extract import FrameStore


def sample_indices(count: int, wanted: int) -> list[int]:
    """Up to `wanted` frame indices spread evenly over 0..count-1, sorted and unique."""
    return sorted(set(np.linspace(0, count - 1, min(wanted, count)).round().astype(int).tolist()))


ImportedBoxes = dict[int, list[tuple[np.ndarray, np.ndarray, float, str, float]]]


class LidarPipeline:
    """LiDAR detection over a frame store: the range-image background, then clusters per sweep.

    Lives in the detecting process, or in a worker process beside the camera (`calibrefine_cli.detect.worker`)."""

    def __init__(self, extract_dir: Path, config: LidarDetectConfig, imported: ImportedBoxes | None) -> None:
        import time

        tick = time.perf_counter()
        self.store = FrameStore(extract_dir)
        self.config = config
        self.imported = imported
        count = len(self.store)
        self.background = RangeBackground(
            [np.array(self.store.cloud(i)) for i in sample_indices(count, config.background_frames)],
            config,
        )
        self.background_s = time.perf_counter() - tick

    def frames(self, frames: list[int]) -> tuple[list[Clusters], float, float]:
        """Clusters of each frame, with the (read, detect) seconds they took."""
        import time

        read_s = detect_s = 0.0
        out = []
        for frame in frames:
            tick = time.perf_counter()
            cloud = np.array(self.store.cloud(frame))
            read = time.perf_counter()
            rng = np.random.default_rng((0, frame))  # per frame: the same samples in any process
            if self.imported is not None:
                # a box the user gives is a detection, however few points fall inside it
                out.append(
                    clusters_from_boxes(cloud, self.imported.get(frame, []), self.config.sample_points, rng)
                )
            else:
                out.append(self.background.detect(cloud, rng))
            read_s += read - tick
            detect_s += time.perf_counter() - read
        return out, read_s, detect_s
