"""The camera and the LiDAR detector's own cost per frame, each alone on one core: what the detect stage's two
streams cost before they share the machine (`benchmarks/detect.py` times the stage as it runs).

Usage: python benchmarks/detect_parts.py --work W [--rounds 3]

W: a work dir whose `extract` stage has run (e.g. `calib extract BAG --work W`). The frames are decoded and read
into memory first; then every frame is detected `--rounds` times over and the best round is printed, in ms per
frame: the camera background detector (boxes; crops not included) and the LiDAR background detector (clusters).
To compare two versions of the code, run it under each, alternating (`PYTHONPATH=COPY python benchmarks/...`);
the detections themselves do not depend on the timing.
"""

from __future__ import annotations

import argparse
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from calibrefine_cli.config import Config
from calibrefine_cli.detect.camera import BackgroundModel
from calibrefine_cli.detect.sweeps import LidarPipeline, sample_indices
from calibrefine_cli.io.extract import FrameStore


def best_round(work: Sequence[Any], detect: Callable[[int, Any], object], rounds: int) -> float:
    """The fastest of `rounds` passes of `detect(index, item)` over `work`, seconds per item."""
    best = float("inf")
    for _ in range(rounds):
        started = time.perf_counter()
        for index, item in enumerate(work):
            detect(index, item)
        best = min(best, time.perf_counter() - started)
    return best / max(1, len(work))


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--work", type=Path, required=True, help="a work dir whose extract stage has run")
    parser.add_argument("--rounds", type=int, default=3)
    args = parser.parse_args()
    config = Config()
    store = FrameStore(args.work / "extract")
    reduction = 2 if config.camera.scale <= 0.5 and store.image_size[0] >= 1600 else 1  # as the detect stage
    images = [store.image(frame, reduction) for frame in range(len(store))]
    camera = BackgroundModel(
        [images[frame] for frame in sample_indices(len(store), config.camera.background_frames)],
        config.camera,
        store.image_size,
    )
    lidar = LidarPipeline(args.work / "extract", config.lidar, None)
    clouds = [np.array(lidar.store.cloud(frame)) for frame in range(len(store))]
    lidar.background.detect(clouds[0], np.random.default_rng(0))  # imports scikit-learn outside the timing
    camera_s = best_round(images, lambda _, image: camera.detect(image), args.rounds)
    lidar_s = best_round(
        clouds,
        lambda index, cloud: lidar.background.detect(cloud, np.random.default_rng((0, index))),
        args.rounds,
    )
    width, height = store.image_size
    print(
        f"{args.work}: {len(store)} frames, {width} x {height}; best of {args.rounds} rounds, one core each: "
        f"camera {1000 * camera_s:.2f} ms/frame, LiDAR {1000 * lidar_s:.2f} ms/frame"
    )


if __name__ == "__main__":
    main()
