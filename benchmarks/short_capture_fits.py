"""The two fit rules for short and sparse captures, each on and off: the weight of box centers cut by the image
border, and the final passes of the iterative refinement.

Usage: python benchmarks/short_capture_fits.py --out DIR [--scenarios east north low crowd] [--seeds 61 62]
       python benchmarks/short_capture_fits.py --work DIR.calib [DIR.calib ...]

- A camera box the image border cuts shows only part of its object, so its center is off the object's across the
  cut edge (a near car cut by the bottom of the image: its center is too high). The coarse and refine fits give
  that coordinate no weight (`coarse.border_margin_px`, `refine.border_margin_px`).
- A capture shorter than `refine.interval_frames` is never recalibrated by the online Algorithm 1; the final
  passes (`refine.final_passes`) re-match every frame under the H in force and refit while the fair score falls.
For every bag (simulated here from a scenario and a seed, or a finished work dir with simulator truth) the match
stage runs once, then the coarse fit and the iterative refinement are replayed: both rules off, the border weight
only, and both; it prints the truth-pair AED of each result against the floor (the homography fitted to the true
pairs). Bags the label-free search refuses are listed as such.
"""

from __future__ import annotations

import argparse
import dataclasses
from pathlib import Path
from typing import Any

import numpy as np
from common import OTHER_POSE, SMALL

from calibrefine_cli.config import Config, scaled_pixels
from calibrefine_cli.errors import CalibError
from calibrefine_cli.geometry.homography import aed, fit_homography, reprojection_errors
from calibrefine_cli.io.artifacts import read_table
from calibrefine_cli.io.detections import load_detections
from calibrefine_cli.pipeline import run_coarse, run_detect, run_extract, run_match
from calibrefine_cli.refine.coarse import coarse_calibration
from calibrefine_cli.refine.iterative import iterative_refinement
from calibrefine_cli.sim.simulate import SimConfig, simulate
from calibrefine_cli.truth.evaluate import locate_truth, truth_pairs

SCENARIOS: dict[str, dict[str, Any]] = {
    # 60 sweeps (6 s) at 640 x 360, 16 channels, a 15 Hz camera: the default pose and a high, turned one
    "north": {**SMALL, "frames": 60},
    "east": {**SMALL, "frames": 60, **OTHER_POSE},
    # a low camera turned away from the LiDAR's heading, 1280 x 720
    "low": {
        "frames": 100,
        "width": 1280,
        "height": 720,
        "objects": 14,
        "camera_height": 5.0,
        "camera_yaw_deg": -40.0,
        "camera_pitch_deg": 15.0,
    },
    # a crowded intersection, 960 x 540
    "crowd": {"frames": 120, "width": 960, "height": 540, "objects": 30},
}
OFF = -1e9  # a margin no box is within: every center keeps its full weight


def replay(work: Path, margin: float, passes: int) -> np.ndarray:
    """H of the coarse fit and the iterative refinement on the work dir's matches, with border margin `margin` and
    `passes` final passes."""
    config = Config()
    det = load_detections(work)
    coarse = scaled_pixels(dataclasses.replace(config.coarse, border_margin_px=margin), det.image_size[0])
    refine = dataclasses.replace(config.refine, border_margin_px=margin, final_passes=passes)
    refine = scaled_pixels(refine, det.image_size[0])
    pairs = read_table(work / "match" / "pairs.parquet")
    rows = np.asarray(pairs["camera_row"], np.int64)
    xy = np.column_stack([pairs["x"], pairs["y"]]).astype(float)
    uv = np.column_stack([pairs["u"], pairs["v"]]).astype(float)
    fit = coarse_calibration(
        xy, uv, det.image_size, coarse, np.asarray(pairs["score"], float), det.center_weights(margin)[rows]
    )
    initial = [(int(pairs["frame"][i]), int(rows[i]), int(pairs["lidar_row"][i])) for i in fit.sampled]
    return iterative_refinement(det, fit.H, refine, None, initial).H


def ratios(work: Path) -> str:
    _, objects = locate_truth(work)
    _, xy, uv = truth_pairs(work, objects)
    floor = aed(reprojection_errors(fit_homography(xy, uv, robust=False).H, xy, uv))
    passes = Config().refine.final_passes
    off, border, both = (
        aed(reprojection_errors(replay(work, margin, count), xy, uv)) / floor
        for margin, count in ((OFF, 0), (2.0, 0), (2.0, passes))
    )
    share = float((load_detections(work).center_weights(2.0) < 1).any(axis=1).mean())
    return f"{off:6.2f} {border:6.2f} {both:6.2f}   {share:5.2f}   {floor:6.2f}"


def matched(bag: Path, work: Path) -> bool:
    """Extract, detect and match the bag (cached); False when the label-free search refuses it."""
    config = Config()
    try:
        for stage in (
            lambda: run_extract(bag, work, config),
            lambda: run_detect(work, config),
            lambda: run_match(work, config),
            lambda: run_coarse(work, config),
        ):
            stage()
    except CalibError as error:
        print(f"{work.name:22s} refused: {str(error)[:100]}")
        return False
    return True


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--out", type=Path, help="folder for the simulated bags and their work dirs")
    parser.add_argument("--scenarios", nargs="+", default=list(SCENARIOS), choices=list(SCENARIOS))
    parser.add_argument("--seeds", nargs="+", type=int, default=[61, 62, 63, 64, 65, 66])
    parser.add_argument(
        "--work", nargs="+", type=Path, default=[], help="finished work dirs with simulator truth"
    )
    args = parser.parse_args()
    header = f"{'bag':22s} {'off':>6s} {'border':>6s} {'both':>6s}   {'cut':>5s}   {'floor px':>8s}"
    print(header + "   (truth-pair AED / floor; cut: share of camera boxes the border cuts)")
    for work in args.work:
        finished = (work / "match" / "pairs.parquet").is_file()
        print(f"{work.name:22s} {ratios(work) if finished else 'no finished match stage (refused?)'}")
    if args.out is None:
        return
    for scenario in args.scenarios:
        for seed in args.seeds:
            bag = args.out / f"{scenario}_{seed}"
            if not bag.exists():
                simulate(SimConfig(seed=seed, **SCENARIOS[scenario]), bag)
            work = bag.with_name(bag.name + ".calib")
            if matched(bag, work):
                print(f"{work.name:22s} {ratios(work)}")


if __name__ == "__main__":
    main()
