"""Detection speed (ms per frame, camera and LiDAR, beside the extract floor) and quality against truth, 1080p / 32 ch.

Usage: python benchmarks/detect.py [--frames 300] [--bags DIR]
"""

from __future__ import annotations

import argparse
import dataclasses
import tempfile
from pathlib import Path

from common import site_bag

from calibrefine_cli.config import Config
from calibrefine_cli.pipeline import run_detect, run_extract
from calibrefine_cli.truth.evaluate import evaluate_work


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--frames", type=int, default=300)
    parser.add_argument("--bags", type=Path, default=None)
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as temporary:
        bags = args.bags or Path(temporary)
        bags.mkdir(parents=True, exist_ok=True)
        bag = site_bag(bags, 301, args.frames)
        work = Path(temporary) / "work"
        config = Config()
        from extract import floor

        floor_fps = floor(bag)
        run_extract(bag, work, config)
        result = run_detect(work, config, force=True)
        counts = result.manifest["counts"]
        timings, wall = counts["timings_s"], counts["wall_s"]
        frames = counts["frames"]
        total = wall["background_s"] + wall["frames_s"]
        print(
            f"detect (camera + LiDAR) at 1080p / 32 channels, {frames} frames, wall time including the background "
            f"models: {1000 * total / frames:.1f} ms/frame -> {frames / total:.1f} frames/s"
        )
        print(f"  extract floor (read + decode) in this run: {floor_fps:.1f} frames/s")
        print(
            f"  background models {wall['background_s']:.2f} s; frame loop {1000 * wall['frames_s'] / frames:.1f} ms/frame wall"
        )
        print("  busy time per part (they overlap: LiDAR in a worker process, decoding on a thread):")
        for name, seconds in timings.items():
            if name != "background_s":
                print(f"    {name:12s} {1000 * seconds / frames:6.1f} ms/frame")
        serial = Config(lidar=dataclasses.replace(config.lidar, parallel_min_frames=-1))
        counts = run_detect(work, serial, force=True).manifest["counts"]
        serial_total = counts["wall_s"]["background_s"] + counts["wall_s"]["frames_s"]
        print(
            f"  the same in one process (lidar.parallel_min_frames = -1): {frames / serial_total:.1f} frames/s; "
            f"worker process speed-up x{serial_total / total:.2f}"
        )
        quality = evaluate_work(work)["detection"]
        print(
            "quality against truth: "
            + ", ".join(f"{k} {v:.3f}" for k, v in quality.items() if isinstance(v, float))
        )
        # the two cluster rules of 2026-12-16 (small merged neighbours split, roof lines joined): cost and effect
        without = Config(
            lidar=dataclasses.replace(
                serial.lidar,
                split_small_length_m=0.0,
                fragment_line_min_rise_m=config.lidar.fragment_min_rise_m,
            )
        )
        lidar_s: dict[str, list[float]] = {"with": [], "without": []}
        for _ in range(2):  # alternated, best of two each: the runs share the machine with nothing else
            for name, variant in (("with", serial), ("without", without)):
                manifest = run_detect(work, variant, force=True).manifest
                lidar_s[name].append(manifest["counts"]["timings_s"]["lidar_s"])
        lidar_with, lidar_without = min(lidar_s["with"]), min(lidar_s["without"])
        before = evaluate_work(work)["detection"]  # the last run was without them
        print(
            f"  LiDAR busy time with the small-neighbour split and roof-line joining / without them (one process): "
            f"x{lidar_with / lidar_without:.2f}; without them LiDAR recall {before['lidar_recall']:.3f}, "
            f"precision {before['lidar_precision']:.3f}"
        )


if __name__ == "__main__":
    main()
