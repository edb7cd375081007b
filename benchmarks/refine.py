"""End-to-end speed of `calib refine BAG` (attention off) at 1080p / 32 channels, by object density, beside the
read + decode floor of the same bag measured in the same run.

Usage: python benchmarks/refine.py [--frames 300] [--objects 10 20 30] [--bags DIR] [--repeats 3]

For each density (mean moving objects in the scene; the printed camera boxes and LiDAR clusters per frame are
what the detectors found), two bags of one site (seeds 101 and 102, other traffic):
1. Site bag A, a first run on a new site: label-free search + CFD training included (wall time, peak RSS of
   the whole process tree; target <= 90 s for 300 frames).
2. Site bag B with A's trained matcher (`--model`): frames/s end to end, process start included (the median of
   --repeats runs, each in a fresh work dir; target >= 25 frames/s), beside B's floor.
3. Site bag B label-free: the accuracy a site model must keep (truth-pair AED of the result within 1.05x).
Run it alone on the machine: another heavy process on 2 cores triples these times.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

from common import site_bag


def timed_calib(*args: str) -> tuple[float, float, dict[str, Any] | None]:
    """Run `calib ARGS --json -q`: (wall seconds, the largest peak RSS of any child process so far in GB, that
    is of this run when it is the first and largest, and the summary; None when calib refused the bag)."""
    started = time.perf_counter()
    process = subprocess.Popen(
        [sys.executable, "-m", "calibrefine_cli.cli.app", *args, "--json", "-q"],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    stdout, stderr = process.communicate()
    seconds = time.perf_counter() - started
    if process.returncode == 4:  # refused: the data do not determine H
        print(f"  refused: {stderr.strip().splitlines()[-1]}")
        return seconds, 0.0, None
    if process.returncode != 0:
        raise SystemExit(f"calib {' '.join(args)} failed ({process.returncode}):\n{stderr[-2000:]}")
    children = resource.getrusage(resource.RUSAGE_CHILDREN)  # kB on Linux, the tree's largest process
    return seconds, children.ru_maxrss / 2**20, json.loads(stdout)


def result_aed(summary: dict[str, Any]) -> tuple[float, float]:
    """Truth-pair AED of the chosen stage and of the truth-fitted floor, pixels."""
    truth = summary["truth"]
    stage = "iterative" if summary["stage"] == "refine" else summary["stage"]
    return truth[stage]["aed_px"], truth["floor"]["aed_px"]


def detections_per_frame(work: Path) -> str:
    counts = json.loads((work / "detect" / "manifest.json").read_text())["counts"]
    frames = counts["frames"]
    return (
        f"{counts['camera_detections'] / frames:.1f} camera boxes and "
        f"{counts['lidar_detections'] / frames:.1f} LiDAR clusters per frame"
    )


def density(bags: Path, scratch: Path, frames: int, objects: int, repeats: int) -> None:
    from extract import floor

    bag_a = site_bag(bags, 101, frames, objects=objects)
    bag_b = site_bag(bags, 102, frames, objects=objects)
    work_a = scratch / f"a{objects}.calib"
    print(f"{objects} objects in the scene, {frames} frames")
    first_s, first_gb, first = timed_calib("refine", str(bag_a), "--work", str(work_a))
    print(f"  site A: {detections_per_frame(work_a)}")
    if first is None:
        print(f"  A, first run (label-free): refused after {first_s:.1f} s; no site matcher to time")
        return
    aed_a, floor_a = result_aed(first)
    print(
        f"  A, first run (label-free): {first_s:.1f} s, peak RSS {first_gb:.2f} GB; stages {first['seconds']}; "
        f"result {aed_a:.2f} px = {aed_a / floor_a:.2f}x the truth-fitted H"
    )
    floor_fps = floor(bag_b)
    runs: list[tuple[float, dict[str, Any]]] = []
    for repeat in range(repeats):
        seconds, _, summary = timed_calib(
            "refine",
            str(bag_b),
            "--work",
            str(scratch / f"b{objects}_{repeat}"),
            "--model",
            str(work_a / "match" / "model.pt"),
        )
        if summary is None:
            print("  B with A's matcher: refused")
            return
        runs.append((seconds, summary))
    runs.sort(key=lambda run: run[0])
    model_s, with_model = runs[len(runs) // 2]
    _, _, label_free = timed_calib("refine", str(bag_b), "--work", str(scratch / f"b{objects}_free"))
    aed_model, floor_b = result_aed(with_model)
    aed_free = result_aed(label_free)[0] if label_free else float("nan")
    print(
        f"  B with A's matcher: {frames / model_s:.1f} frames/s end to end (runs: "
        + ", ".join(f"{frames / seconds:.1f}" for seconds, _ in runs)
        + f"); read + decode floor of B in this run {floor_fps:.1f} frames/s; stages {with_model['seconds']}"
    )
    print(
        f"  B accuracy: with A's matcher {aed_model:.2f} px, label-free {aed_free:.2f} px "
        f"(ratio {aed_model / aed_free:.2f}), truth-fitted {floor_b:.2f} px; "
        f"confidence {with_model['evidence']['confidence']:.2f} / "
        + (f"{label_free['evidence']['confidence']:.2f}" if label_free else "refused")
    )


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--frames", type=int, default=300)
    parser.add_argument("--objects", type=int, nargs="+", default=[10, 20, 30])
    parser.add_argument("--bags", type=Path, default=None, help="Folder to cache the simulated bags in.")
    parser.add_argument(
        "--repeats", type=int, default=3, help="Runs of site B with A's matcher (the median is reported)."
    )
    args = parser.parse_args()
    os.environ.setdefault("PYTHONHASHSEED", "0")
    with tempfile.TemporaryDirectory() as temporary:
        bags = args.bags or Path(temporary)
        bags.mkdir(parents=True, exist_ok=True)
        for objects in args.objects:
            density(bags, Path(temporary), args.frames, objects, args.repeats)


if __name__ == "__main__":
    main()
