"""The 6-DoF extrinsic against the simulator's truth: PnP on the matched pairs, the same refined on the ground
texture (the report's method when K is known and the clouds carry intensity), and the homography decomposition
(the fallback without pairs), with the uncertainty the report states.

Usage: python benchmarks/extrinsic.py --work A.calib B.calib ...   (finished work dirs of simulated bags)
       python benchmarks/extrinsic.py --out DIR [--seeds 901 902 903]   (simulates 300-sweep bags and runs them)

For each bag: translation error (m) and rotation error (deg) of each method against truth.json's T_camera_lidar,
the reported uncertainty of the report's extrinsic, "covered" when it is at least the error, and the seconds the
texture refinement took.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np
from common import site_bag

from calibrefine_cli.config import Config
from calibrefine_cli.io.artifacts import read_json
from calibrefine_cli.io.workdir import WorkDir
from calibrefine_cli.pipeline import run_pipeline
from calibrefine_cli.refine.files import Calibration
from calibrefine_cli.report.exports import (
    decomposition_for_work,
    intrinsics,
    pnp_for_work,
    refined_on_texture,
)
from calibrefine_cli.report.extrinsic import pose_difference
from calibrefine_cli.truth.evaluate import locate_truth


def report(work: Path) -> None:
    truth_path, _ = locate_truth(work)
    truth = np.asarray(read_json(truth_path)["T_camera_lidar"], float)
    H = Calibration.load(WorkDir(work).calibration("refine")).H
    known = intrinsics(work, None)
    if known is None:
        print(f"{work.name:32s} no intrinsics")
        return
    decomposition = decomposition_for_work(work, H, known)
    pnp = pnp_for_work(work, known)
    started = time.perf_counter()
    refined = refined_on_texture(work, pnp or decomposition, known)
    seconds = time.perf_counter() - started
    final = refined or pnp or decomposition
    t_final, r_final = pose_difference(final.T_camera_lidar, truth)
    t_pnp, r_pnp = pose_difference(pnp.T_camera_lidar, truth) if pnp else (float("nan"), float("nan"))
    t_dec, r_dec = pose_difference(decomposition.T_camera_lidar, truth)
    u_m, u_deg = final.uncertainty_m or float("nan"), final.uncertainty_deg or float("nan")
    covered = "yes" if u_m >= t_final and u_deg >= r_final else "no"
    print(
        f"{work.name:32s} texture {'used' if refined else 'not used'} {t_final:6.3f} m {r_final:5.2f} deg | "
        f"uncertainty {u_m:6.3f} m {u_deg:5.2f} deg covered {covered:3s} | PnP {t_pnp:6.3f} m {r_pnp:5.2f} deg | "
        f"decomposition {t_dec:6.3f} m {r_dec:5.2f} deg | texture {seconds:4.1f} s",
        flush=True,
    )


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--work", nargs="+", type=Path, default=[])
    parser.add_argument("--out", type=Path)
    parser.add_argument("--seeds", nargs="+", type=int, default=[901, 902, 903])
    args = parser.parse_args()
    works = list(args.work)
    if args.out is not None:
        for seed in args.seeds:
            bag = site_bag(args.out, seed)
            work = bag.with_name(bag.name + ".calib")
            run_pipeline(bag, work, Config())
            works.append(work)
    for work in works:
        report(work)


if __name__ == "__main__":
    main()
