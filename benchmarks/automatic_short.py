"""Very short captures with the automatic detectors: right, or refused? Judged on a long bag of the same site.

Usage: python benchmarks/automatic_short.py [--seeds 651 652 653 654 655 656] [--sweeps 20 25 30 40]
       [--poses hd small smallother] [--bags DIR]

For every pose, length and seed: a bag of that many LiDAR sweeps (10 Hz) of the simulated intersection, with its
traffic set by the seed, and `calib refine BAG --json` on it (label-free, automatic detectors, no box files).
Poses: `hd` (1920 x 1080 / 32 channels, the default site), `small` (640 x 360 / 16 channels) and `smallother`
(the small site's camera 9 m high, turned 30 deg, tilted 24 deg down).

Each calibration is scored twice by the simulator's truth (true object centers <-> visible box centers):
- in-sample: its AED on the capture's own true pairs over the floor (the homography fitted to those pairs). On a
  2-4 s capture the floor rests on a few objects' short tracks and fits them more closely than any homography
  fits the site;
- on the site: its AED on the true pairs of a 300-sweep bag of the same camera and LiDAR (seed 700, other traffic)
  over that bag's floor. This is what the calibration is for: the traffic that comes after the capture.
A run is "wrong" when it is reported (exit 0) while more than 2x the site floor, and "confidently wrong" when it
is wrong without the low-confidence warning (confidence at least 0.5).
"""

from __future__ import annotations

import argparse
import json
import tempfile
from pathlib import Path
from typing import Any

import numpy as np
from common import OTHER_POSE, SMALL, run_calib

from calibrefine_cli.sim.simulate import SimConfig, simulate

POSES: dict[str, dict[str, Any]] = {"hd": {}, "small": dict(SMALL), "smallother": dict(SMALL, **OTHER_POSE)}
SITE_SEED = 700  # the long bag each pose's calibrations are judged on
WRONG = 2.0  # a reported result more than this many times the site floor is confidently wrong


def bag_of(folder: Path, pose: str, sweeps: int, seed: int) -> Path:
    """The cached bag of one pose, length and seed."""
    bag = folder / f"{pose}{sweeps}_s{seed}"
    if not (bag / "metadata.yaml").exists():
        simulate(SimConfig(seed=seed, frames=sweeps, **POSES[pose]), bag, force=True)
    return bag


def site_pairs(folder: Path, pose: str) -> tuple[np.ndarray, np.ndarray, float]:
    """True pairs xy (N, 2) m, uv (N, 2) px of the pose's 300-sweep site bag, and its floor AED (px)."""
    import cv2

    from calibrefine_cli.geometry.homography import aed, reprojection_errors
    from calibrefine_cli.truth.evaluate import locate_truth, truth_pairs

    bag = folder / f"site_{pose}_s{SITE_SEED}"
    if not (bag / "metadata.yaml").exists():
        simulate(SimConfig(seed=SITE_SEED, frames=300, **POSES[pose]), bag, force=True)
    work = folder / f"{bag.name}.calib"
    if not (work / "extract" / "manifest.json").exists():
        result = run_calib("extract", str(bag), "--work", str(work), "-q")
        if result.returncode != 0:
            raise SystemExit(f"calib extract {bag} failed:\n{result.stderr[-2000:]}")
    _, objects = locate_truth(work)
    _, xy, uv = truth_pairs(work, objects)
    floor, _ = cv2.findHomography(xy, uv, 0)
    return xy, uv, aed(reprojection_errors(floor, xy, uv))


def calibrate(bag: Path, work: Path) -> dict[str, Any]:
    """`calib refine BAG --json` in a fresh work dir: the summary, or the refusal line and exit code."""
    result = run_calib("refine", str(bag), "--work", str(work), "--json", "-q")
    if result.returncode != 0:
        lines = result.stderr.strip().splitlines() or [""]
        return {"exit": result.returncode, "refusal": lines[-1]}
    return {"exit": 0, **json.loads(result.stdout)}


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--seeds", type=int, nargs="+", default=[651, 652, 653, 654, 655, 656])
    parser.add_argument("--sweeps", type=int, nargs="+", default=[20, 25, 30, 40])
    parser.add_argument("--poses", nargs="+", default=list(POSES), choices=list(POSES))
    parser.add_argument("--bags", type=Path, help="cache the simulated bags here")
    args = parser.parse_args()
    from calibrefine_cli.geometry.homography import aed, reprojection_errors

    folder = args.bags or Path(tempfile.mkdtemp(prefix="automatic_short_"))
    folder.mkdir(parents=True, exist_ok=True)
    from calibrefine_cli.match.evidence import LOW_CONFIDENCE

    counts = {"runs": 0, "refused": 0, "reported": 0, "wrong": 0, "confidently wrong": 0}
    print("pose  sweeps  seed  outcome")
    for pose in args.poses:
        xy, uv, site_floor = site_pairs(folder, pose)
        for sweeps in args.sweeps:
            for seed in args.seeds:
                bag = bag_of(folder, pose, sweeps, seed)
                with tempfile.TemporaryDirectory(prefix="calib_") as scratch:
                    work = Path(scratch) / "work"
                    run = calibrate(bag, work)
                    counts["runs"] += 1
                    if run["exit"] != 0:
                        counts["refused"] += 1
                        print(
                            f"{pose:10s} {sweeps:3d}  {seed}  refused (exit {run['exit']}): {run['refusal'][7:150]}"
                        )
                        continue
                    H = np.asarray(run["H"], float)
                    on_site = aed(reprojection_errors(H, xy, uv)) / site_floor
                    truth = run.get("truth") or {}
                    stage = run["stage"]
                    in_sample = truth[stage]["aed_px"] / truth["floor"]["aed_px"] if truth else float("nan")
                    evidence = run["evidence"]
                    counts["reported"] += 1
                    warned = evidence["confidence"] < LOW_CONFIDENCE
                    counts["wrong"] += on_site > WRONG
                    counts["confidently wrong"] += on_site > WRONG and not warned
                    flag = ("  wrong, warned" if warned else "  CONFIDENTLY WRONG") if on_site > WRONG else ""
                    print(
                        f"{pose:10s} {sweeps:3d}  {seed}  {on_site:.2f}x the site floor, {in_sample:.2f}x in-sample, "
                        f"confidence {evidence['confidence']:.2f} (weakest: {evidence['weakest']}){flag}",
                        flush=True,
                    )
    print(
        f"{counts['runs']} runs: {counts['refused']} refused, {counts['reported']} reported, "
        f"{counts['wrong']} of them over {WRONG:g}x the site floor, {counts['confidently wrong']} without a warning"
    )


if __name__ == "__main__":
    main()
