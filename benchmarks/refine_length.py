"""Cost of the refine stage (Algorithm 1 with its monitor) by recording length: does it grow linearly?

Usage: python benchmarks/refine_length.py [--work DIR] [--times 1 3 10] [--bags DIR] [--repeats 3]

The detections of one calibrated 300-frame work dir (default: the 1080p / 32-channel site bag of seed 102 with 20
objects, calibrated label-free with `calib refine` first) are played back `--times` times in a row, as one
recording of that many frames: the same detections, so every frame costs what a frame of that bag costs. For each
length it runs `iterative_refinement` from the coarse H exactly as `calib refine` does (the best of --repeats runs)
and prints seconds, milliseconds per frame and that cost against the shortest. Per-frame work that does not
depend on the length (matching, the monitor's window test) keeps the ratio near 1; the recalibrations every
`refine.interval_frames` frames score the new matrix on every frame since the start, which grows with the
length. Run it alone on the machine.
"""

from __future__ import annotations

import argparse
import dataclasses
import tempfile
import time
from pathlib import Path

from common import calib, site_bag

from calibrefine_cli.config import Config, scaled_pixels
from calibrefine_cli.io.detections import DetectionSet, load_detections
from calibrefine_cli.io.workdir import WorkDir
from calibrefine_cli.pipeline.inputs import coarse_pairs
from calibrefine_cli.refine.files import Calibration
from calibrefine_cli.refine.iterative import iterative_refinement


def played(det: DetectionSet, times: int) -> DetectionSet:
    """The detections of `det` played `times` times in a row (frame f of the result is frame f % frames)."""
    return dataclasses.replace(
        det, frames=det.frames * times, camera_rows=det.camera_rows * times, lidar_rows=det.lidar_rows * times
    )


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument(
        "--work", type=Path, default=None, help="A work dir calibrated up to the coarse stage."
    )
    parser.add_argument("--times", type=int, nargs="+", default=[1, 3, 10])
    parser.add_argument("--bags", type=Path, default=None, help="Folder to cache the simulated bag in.")
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as temporary:
        work = args.work
        if work is None:
            bags = args.bags or Path(temporary)
            bags.mkdir(parents=True, exist_ok=True)
            bag = site_bag(bags, 102, 300, objects=20)
            work = bags / f"{bag.name}.calib"
            if not WorkDir(work).calibration("coarse").is_file():
                calib("refine", str(bag), "--work", str(work), "-q")
        config = Config()
        det = load_detections(work)
        refine_config = scaled_pixels(config.refine, det.image_size[0])
        coarse = Calibration.load(WorkDir(work).calibration("coarse"))
        pairs = coarse_pairs(work)
        print(
            f"{work}: {det.frames} frames, {len(det.camera_uv)} camera boxes, {len(det.lidar_xy)} LiDAR clusters"
        )
        iterative_refinement(det, coarse.H, refine_config, None, pairs)  # warm-up: imports, caches
        shortest_ms = None
        for times in sorted(args.times):
            long = played(det, times)
            seconds = []
            for _ in range(args.repeats):
                started = time.perf_counter()
                iterative_refinement(long, coarse.H, refine_config, None, pairs)
                seconds.append(time.perf_counter() - started)
            best = min(seconds)
            per_frame_ms = 1000 * best / long.frames
            shortest_ms = shortest_ms or per_frame_ms
            print(
                f"  {long.frames:6d} frames: {best:7.2f} s (runs "
                + ", ".join(f"{s:.2f}" for s in seconds)
                + f"), {per_frame_ms:.2f} ms/frame, {per_frame_ms / shortest_ms:.2f}x the shortest's per frame"
            )


if __name__ == "__main__":
    main()
