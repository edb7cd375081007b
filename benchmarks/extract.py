"""Extract throughput beside the bare read+decode floor, measured in one run, and peak memory.

Usage: python benchmarks/extract.py [--frames 100 300] [--width 1920 --height 1080 --channels 32]
Simulates bags of each length into a temp folder, then for each prints frames/s of the bare floor
(AnyReader read + deserialize + JPEG decode + cloud conversion) and of `extract_bag`, their ratio,
and the peak RSS growth of a child process running extract (it must not grow with bag length).
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import tempfile
import time
from pathlib import Path

CHILD = """
import resource, sys
from pathlib import Path
from calibrefine_cli.config import ExtractConfig
from calibrefine_cli.io.extract import extract_bag
before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
extract_bag(Path(sys.argv[1]), Path(sys.argv[2]), ExtractConfig())
print((resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - before) / 1024.0)
"""


def floor(bag: Path) -> float:
    import cv2
    import numpy as np

    from calibrefine_cli.io.bag import iter_messages, open_bag
    from calibrefine_cli.io.pointcloud import cloud_to_array

    start = time.perf_counter()
    pairs = 0
    with open_bag(bag) as reader:
        for topic, message in iter_messages(reader, bag, ["/camera/image/compressed", "/lidar/points"]):
            if topic == "/lidar/points":
                cloud_to_array(message)
                pairs += 1
            else:
                cv2.imdecode(np.asarray(message.data, np.uint8), cv2.IMREAD_COLOR)
    return pairs / (time.perf_counter() - start)


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--frames", type=int, nargs="+", default=[100, 300])
    parser.add_argument("--width", type=int, default=1920)
    parser.add_argument("--height", type=int, default=1080)
    parser.add_argument("--channels", type=int, default=32)
    args = parser.parse_args()
    from calibrefine_cli.config import ExtractConfig
    from calibrefine_cli.io.extract import extract_bag
    from calibrefine_cli.sim.simulate import SimConfig, simulate

    with tempfile.TemporaryDirectory() as folder:
        for frames in args.frames:
            bag = Path(folder) / f"bag{frames}"
            simulate(
                SimConfig(frames=frames, width=args.width, height=args.height, channels=args.channels), bag
            )
            bare = floor(bag)
            start = time.perf_counter()
            extract_bag(bag, Path(folder) / f"w{frames}", ExtractConfig())
            rate = frames / (time.perf_counter() - start)
            child = subprocess.run(
                [sys.executable, "-c", CHILD, str(bag), str(Path(folder) / f"m{frames}")],
                capture_output=True,
                text=True,
                check=True,
            )
            print(
                f"{frames} frames: floor {bare:.1f} pairs/s, extract {rate:.1f} frames/s "
                f"(ratio {rate / bare:.2f}), peak RSS growth {float(child.stdout.strip()):.0f} MiB"
            )


if __name__ == "__main__":
    main()
