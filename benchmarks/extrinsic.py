"""The 6-DoF extrinsic against the simulator's truth: PnP (the report's method when K is known) and the homography
decomposition (its fallback), with the uncertainty PnP reports.

Usage: python benchmarks/extrinsic.py --work A.calib B.calib ...   (finished work dirs of simulated bags)
       python benchmarks/extrinsic.py --out DIR [--seeds 901 902 903]   (simulates 300-sweep bags and runs them)

For each bag: translation error (m) and rotation error (deg) of each method against truth.json's T_camera_lidar,
and PnP's uncertainty (90th percentile over 20 frame resamples); "covered" when the uncertainty is at least the
error.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
from common import site_bag
from scipy.spatial.transform import Rotation

from calibrefine_cli.config import Config
from calibrefine_cli.io.artifacts import read_json
from calibrefine_cli.pipeline import run_pipeline
from calibrefine_cli.refine.files import Calibration
from calibrefine_cli.report.exports import extrinsic_for_work
from calibrefine_cli.report.extrinsic import Extrinsic
from calibrefine_cli.truth.evaluate import locate_truth


def errors(T: np.ndarray, truth: np.ndarray) -> tuple[float, float]:
    translation = float(np.linalg.norm(T[:3, 3] - truth[:3, 3]))
    rotation = float(np.degrees(Rotation.from_matrix(T[:3, :3] @ truth[:3, :3].T).magnitude()))
    return translation, rotation


def decomposition(work: Path) -> Extrinsic | None:
    """The fallback method alone: the report's extrinsic without the refine pairs PnP uses."""
    from calibrefine_cli.report import exports

    refined = exports.WorkDir(work).refined_pairs
    hidden = refined.with_name("pairs.parquet.hidden")
    refined.rename(hidden)
    try:
        found = extrinsic_for_work(
            work, Calibration.load(exports.WorkDir(work).calibration("refine")).H, None
        )
    finally:
        hidden.rename(refined)
    return found[0] if found else None


def report(work: Path) -> None:
    truth_path, _ = locate_truth(work)
    truth = np.asarray(read_json(truth_path)["T_camera_lidar"], float)
    H = Calibration.load(work / "refine" / "calibration.json").H
    found = extrinsic_for_work(work, H, None)
    if found is None:
        print(f"{work.name:24s} no intrinsics")
        return
    pnp = found[0]
    t_pnp, r_pnp = errors(pnp.T_camera_lidar, truth)
    fallback = decomposition(work)
    t_dec, r_dec = errors(fallback.T_camera_lidar, truth) if fallback else (float("nan"), float("nan"))
    u_m, u_deg = pnp.uncertainty_m or float("nan"), pnp.uncertainty_deg or float("nan")
    covered = "yes" if u_m >= t_pnp and u_deg >= r_pnp else "no"
    print(
        f"{work.name:24s} PnP {t_pnp:6.3f} m {r_pnp:5.2f} deg | uncertainty {u_m:6.3f} m {u_deg:5.2f} deg "
        f"covered {covered:3s} | decomposition {t_dec:6.3f} m {r_dec:5.2f} deg"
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
