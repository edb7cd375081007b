"""Peak memory of `calib refine BAG` by bag length: flat in the number of sweeps?

Usage: python benchmarks/memory.py [--frames 300 3000] [--objects 20] [--bags DIR] [--label-free] [--small]

A site matcher is trained label-free on a 300-sweep bag A of the site (seed 101); then bag B (seed 102) of each
length is calibrated with it (`calib refine B --model A.calib/match/model.pt`; with --label-free, from scratch
instead). For each run it prints the peak resident memory of the largest process (ru_maxrss, with the pages of
the shared libraries it maps) and the peak anonymous memory (heap: RssAnon) of the whole process tree, summed over
its processes and sampled every 50 ms, with their ratios to the shortest bag's. Target (issue 25): the longest within
1.2x of the shortest. 1080p / 32 channels, like benchmarks/refine.py; --small: 640 x 360 / 16 channels (the
simulator makes 3,000 such sweeps in minutes). Run it alone on the machine.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

from common import SMALL, calib, site_bag


def _children(pid: int) -> list[int]:
    """The process and all its descendants (from /proc)."""
    parents: dict[int, list[int]] = {}
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            fields = (entry / "stat").read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        parents.setdefault(int(fields[1]), []).append(int(entry.name))
    tree, queue = [], [pid]
    while queue:
        current = queue.pop()
        tree.append(current)
        queue.extend(parents.get(current, []))
    return tree


def _anonymous_mib(pid: int) -> float:
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("RssAnon:"):
                return int(line.split()[1]) / 1024.0
    except OSError:
        pass
    return 0.0


def measured_refine(*args: str) -> tuple[float, float, float]:
    """Run `calib refine ARGS --json -q`: (seconds, peak RSS of its largest process in MiB, peak summed anonymous
    memory of its process tree in MiB)."""
    started = time.perf_counter()
    with tempfile.TemporaryFile("w+") as errors:
        process = subprocess.Popen(
            [sys.executable, "-m", "calibrefine_cli.cli.app", "refine", *args, "--json", "-q"],
            stdout=subprocess.DEVNULL,
            stderr=errors,
        )
        peak = [0.0]
        done = threading.Event()

        def sample() -> None:
            while not done.is_set():
                peak[0] = max(peak[0], sum(_anonymous_mib(pid) for pid in _children(process.pid)))
                time.sleep(0.05)

        sampler = threading.Thread(target=sample, daemon=True)
        sampler.start()
        # wait4: the rusage of this process and its waited-for children (ru_maxrss: the largest of them, kB)
        _, status, usage = os.wait4(process.pid, 0)
        done.set()
        sampler.join()
        process.returncode = os.waitstatus_to_exitcode(status)
        if process.returncode != 0:
            errors.seek(0)
            raise SystemExit(
                f"calib refine {' '.join(args)} failed ({process.returncode}):\n{errors.read()[-2000:]}"
            )
    return time.perf_counter() - started, usage.ru_maxrss / 1024.0, peak[0]


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--frames", type=int, nargs="+", default=[300, 3000])
    parser.add_argument("--objects", type=int, default=20)
    parser.add_argument("--bags", type=Path, default=None, help="folder to cache the simulated bags in")
    parser.add_argument(
        "--label-free", action="store_true", help="calibrate each B from scratch, no site matcher"
    )
    parser.add_argument("--small", action="store_true", help="640 x 360 / 16-channel bags instead of 1080p")
    args = parser.parse_args()
    scene = {**(SMALL if args.small else {}), "objects": args.objects}
    with tempfile.TemporaryDirectory() as temporary:
        bags = args.bags or Path(temporary)
        bags.mkdir(parents=True, exist_ok=True)
        model: list[str] = []
        if not args.label_free:
            work_a = bags / f"memory_a{args.objects}.calib"
            calib("refine", str(site_bag(bags, 101, 300, **scene)), "--work", str(work_a), "-q")
            model = ["--model", str(work_a / "match" / "model.pt")]
        print(
            f"{args.objects} objects, {'label-free' if args.label_free else 'with the site matcher of bag A'}"
        )
        first: tuple[float, float] | None = None
        for frames in sorted(args.frames):
            bag = site_bag(bags, 102, frames, **scene)
            work = Path(temporary) / f"b{frames}.calib"
            seconds, largest, anonymous = measured_refine(str(bag), "--work", str(work), *model)
            first = first or (largest, anonymous)
            print(
                f"  {frames:5d} sweeps: {seconds:6.1f} s, peak RSS of the largest process {largest:7.0f} MiB "
                f"({largest / first[0]:.2f}x), peak anonymous memory of the tree {anonymous:7.0f} MiB "
                f"({anonymous / first[1]:.2f}x)",
                flush=True,
            )


if __name__ == "__main__":
    main()
