"""Detection speed (ms per frame, camera and LiDAR, beside the extract floor) and quality against truth, 1080p / 32 ch.

Usage: python benchmarks/detect.py [--frames 300] [--bags DIR]
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

from common import site_bag

from calibrefine_cli.config import Config
from calibrefine_cli.evaluation import evaluate_work
from calibrefine_cli.pipeline import run_detect, run_extract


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
        timings = result.manifest["counts"]["timings_s"]
        frames = result.manifest["counts"]["frames"]
        total = sum(timings.values())
        print(
            f"detect at 1080p / 32 channels, {frames} frames: {1000 * total / frames:.1f} ms/frame -> {frames / total:.1f} frames/s"
        )
        print(f"  extract floor (read + decode) in this run: {floor_fps:.1f} frames/s")
        for name, seconds in timings.items():
            print(f"  {name:14s} {1000 * seconds / frames:6.1f} ms/frame")
        quality = evaluate_work(work)["detection"]
        print(
            "quality against truth: "
            + ", ".join(f"{k} {v:.3f}" for k, v in quality.items() if isinstance(v, float))
        )


if __name__ == "__main__":
    main()
