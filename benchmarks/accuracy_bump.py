"""Decalibration monitor on simulated bags (1080p / 32 channels, label-free path): a matrix of bumped recordings
and stable ones.

Usage:
  python benchmarks/accuracy_bump.py [--seeds 911 912 913 914 915] [--bumps 0.25 0.5 1.0] [--poses default other]
      [--frames 300] [--bump-at 150] [--stable-seeds 921 922 923 924 925] [--stable-frames 1000] [--bags DIR]

Each seed draws its traffic density from 10 to 30 objects. For every bumped bag (the camera panned by the bump
from --bump-at on) it prints the frames from the bump to the first kept flag (target <= 50 for 0.5 deg and
more) and to re-convergence (target <= 200), and the final H's truth-pair AED on the post-bump frames against
the homography fitted to their true pairs (target <= 1.3x), and what saw the move (the image registration or the
residual monitor). For every stable bag it prints every flag, raised or
dismissed (target: none). The poses: `default` (the README's site) and `other` (camera 9 m high, yaw 30 deg,
pitch 24 deg, barrel distortion k1 -0.05, and its bumps turn the camera by pan and tilt alike: 0.35 + 0.35 deg
for a 0.5 deg bump, a move that is not the same in every part of the image).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

import numpy as np
from common import run_calib, site_bag

POSES: dict[str, dict[str, float]] = {
    "default": {},
    "other": {"camera_height": 9.0, "camera_yaw_deg": 30.0, "camera_pitch_deg": 24.0, "distortion_k1": -0.05},
}
# the share of a bump that is a pan and a tilt, per pose (their squares add to 1: the optical axis turns by the bump)
BUMP_AXES: dict[str, tuple[float, float]] = {"default": (1.0, 0.0), "other": (0.5**0.5, 0.5**0.5)}


def objects_for(seed: int) -> int:
    """The seed's traffic density: 10 to 30 objects (the same for every bump and pose of the seed)."""
    return int(np.random.default_rng(seed).integers(10, 31))


def refine(bag: Path, work: Path) -> dict[str, Any]:
    """`calib refine BAG --json` (cached in `work`); a refusal is returned as {"refused": message}."""
    result = run_calib("refine", str(bag), "--work", str(work), "--json", "-q")
    if result.returncode == 4:
        return {"refused": result.stderr.strip().splitlines()[-1]}
    if result.returncode != 0:
        raise SystemExit(f"calib refine {bag} failed ({result.returncode}):\n{result.stderr[-2000:]}")
    return dict(json.loads(result.stdout))


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--seeds", type=int, nargs="+", default=[911, 912, 913, 914, 915])
    parser.add_argument("--bumps", type=float, nargs="*", default=[0.25, 0.5, 1.0])
    parser.add_argument("--poses", nargs="+", default=list(POSES), choices=list(POSES))
    parser.add_argument("--frames", type=int, default=300)
    parser.add_argument("--bump-at", type=int, default=150)
    parser.add_argument("--stable-seeds", type=int, nargs="*", default=[921, 922, 923, 924, 925])
    parser.add_argument("--stable-frames", type=int, default=1000)
    parser.add_argument("--bags", type=Path, required=True, help="folder for the bags and work dirs (cached)")
    args = parser.parse_args()
    args.bags.mkdir(parents=True, exist_ok=True)
    print(
        "bump_deg pose seed objects | flag_delay reconverge_delay | final/floor post-bump AED px | confidence"
    )
    missed = []
    for bump in args.bumps:
        for pose in args.poses:
            for seed in args.seeds:
                overrides = {**POSES[pose], "objects": objects_for(seed)}
                pan, tilt = BUMP_AXES[pose]
                if tilt:
                    overrides["bump_tilt_deg"] = round(tilt * bump, 4)
                bag = site_bag(
                    args.bags,
                    seed,
                    args.frames,
                    bump_frame=args.bump_at,
                    bump_deg=round(pan * bump, 4),
                    **overrides,
                )
                summary = refine(bag, args.bags / f"{bag.name}.calib")
                if "refused" in summary:
                    print(
                        f"{bump:4.2f} {pose:7s} {seed} {overrides['objects']:2d} | refused: {summary['refused']}"
                    )
                    if bump >= 0.5:  # a refusal is honest, but it is no re-calibration either
                        missed.append((bump, pose, seed))
                    continue
                iterative = summary["stages"]["iterative"]
                flags = iterative["decalibration_flags"]
                first = next((f for f in flags if f["flagged_frame"] >= args.bump_at), None)
                delay = first["flagged_frame"] - args.bump_at if first else None
                reconverged = (
                    first["reconverged_frame"] - args.bump_at
                    if first and first.get("reconverged_frame") is not None
                    else None
                )
                early = [f["flagged_frame"] for f in flags if f["flagged_frame"] < args.bump_at]
                truth = summary["truth"]
                ratio = truth["iterative"]["aed_px"] / truth["floor"]["aed_px"]
                print(
                    f"{bump:4.2f} {pose:7s} {seed} {overrides['objects']:2d} | {delay} {reconverged} | "
                    f"{truth['iterative']['aed_px']:.2f} / {truth['floor']['aed_px']:.2f} = {ratio:.2f}x | "
                    f"{summary['evidence']['confidence']:.2f}"
                    + (f" | seen in {first.get('source', 'residuals')}" if first else "")
                    + (f" | flags before the bump: {early}" if early else "")
                    + f" | dismissed {len(iterative.get('dismissed_flags', []))}",
                    flush=True,
                )
                if bump >= 0.5 and (delay is None or delay > 50 or ratio > 1.3):
                    missed.append((bump, pose, seed))
    for seed in args.stable_seeds:
        bag = site_bag(args.bags, seed, args.stable_frames, objects=objects_for(seed))
        summary = refine(bag, args.bags / f"{bag.name}.calib")
        if "refused" in summary:
            print(f"stable seed {seed}: refused: {summary['refused']}")
            continue
        iterative = summary["stages"]["iterative"]
        raised = [f["flagged_frame"] for f in iterative["decalibration_flags"]]
        dismissed = [f["flagged_frame"] for f in iterative.get("dismissed_flags", [])]
        truth = summary["truth"]
        print(
            f"stable seed {seed} ({objects_for(seed)} objects, {args.stable_frames} frames): flags {raised}, "
            f"dismissed {dismissed}; final/floor {truth['iterative']['aed_px'] / truth['floor']['aed_px']:.2f}x",
            flush=True,
        )
    print(
        f"bumps of 0.5 deg or more refused, not flagged within 50 frames or not within 1.3x: {missed or 'none'}"
    )


if __name__ == "__main__":
    main()
