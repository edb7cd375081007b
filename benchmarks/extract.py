"""Extract throughput beside the bare read+decode floor, measured in one run, and peak memory.

Usage: python benchmarks/extract.py [--frames 100 1000] [--bags DIR] [--width 1920 --height 1080 --channels 32]
Simulates bags of each length into a temp folder, then for each prints frames/s of the bare floor
(AnyReader read + deserialize + JPEG decode + cloud conversion) and of `extract_bag`, their ratio,
and the peak growth of resident anonymous memory (RssAnon, sampled every 10 ms) of a child process running
extract (it must not grow with bag length; page-cache pages of the bag are not counted).
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from common import site_bag

CHILD = """
import sys, threading, time
from pathlib import Path
from calibrefine_cli.config import ExtractConfig
from calibrefine_cli.io.extract import extract_bag

def anonymous_mib():
    # resident anonymous memory (heap); file pages of the bag and outputs are page cache, not growth
    for line in open('/proc/self/status'):
        if line.startswith('RssAnon:'):
            return int(line.split()[1]) / 1024.0
    return 0.0

peak = [0.0]
done = threading.Event()
def sample():
    while not done.is_set():
        peak[0] = max(peak[0], anonymous_mib())
        time.sleep(0.01)
before = anonymous_mib()
thread = threading.Thread(target=sample, daemon=True)
thread.start()
extract_bag(Path(sys.argv[1]), Path(sys.argv[2]), ExtractConfig())
done.set()
thread.join()
print(peak[0] - before)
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
    parser.add_argument("--frames", type=int, nargs="+", default=[100, 1000])
    parser.add_argument("--width", type=int, default=1920)
    parser.add_argument("--height", type=int, default=1080)
    parser.add_argument("--channels", type=int, default=32)
    parser.add_argument("--bags", type=Path, default=None, help="Folder to cache the simulated bags in.")
    args = parser.parse_args()
    from calibrefine_cli.config import ExtractConfig
    from calibrefine_cli.io.extract import extract_bag

    with tempfile.TemporaryDirectory() as folder:
        for frames in args.frames:
            overrides = (
                {}
                if (args.width, args.height, args.channels) == (1920, 1080, 32)
                else {"width": args.width, "height": args.height, "channels": args.channels}
            )
            bag = site_bag(args.bags or Path(folder), 501, frames, **overrides)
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
                f"(ratio {rate / bare:.2f}), peak anonymous-memory growth {float(child.stdout.strip()):.0f} MiB"
            )


if __name__ == "__main__":
    main()
