"""Decalibration monitor on simulated bags (1080p / 32 channels, label-free path).

Usage: python benchmarks/accuracy_bump.py [--stable-frames 1000] [--bump-frames 600] [--bump-at 250] [--bump-deg 0.5] [--bags DIR]
1. A stable bag: no decalibration may be flagged.
2. A bag whose camera is bumped (panned by --bump-deg) at --bump-at: frames to the flag (target <= 50)
   and to re-convergence (target <= 200), and the truth-pair AED after the bump.
"""

from __future__ import annotations

import argparse
import json
import tempfile
from pathlib import Path

from common import calib, site_bag


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--stable-frames", type=int, default=1000)
    parser.add_argument("--bump-frames", type=int, default=600)
    parser.add_argument("--bump-at", type=int, default=250)
    parser.add_argument("--bump-deg", type=float, default=0.5)
    parser.add_argument("--bags", type=Path, default=None)
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as temporary:
        bags = args.bags or Path(temporary)
        bags.mkdir(parents=True, exist_ok=True)
        stable = site_bag(bags, 501, args.stable_frames)
        summary = json.loads(
            calib(
                "refine", str(stable), "--work", str(Path(temporary) / "stable.calib"), "--json", "-q"
            ).stdout
        )
        flags = summary["stages"]["iterative"]["decalibration_flags"]
        dismissed = summary["stages"]["iterative"].get("dismissed_flags", [])
        print(
            f"stable bag, {args.stable_frames} frames: {len(flags)} decalibration flags {flags} ({len(dismissed)} dismissed false alarms)"
        )
        bumped = site_bag(bags, 502, args.bump_frames, bump_frame=args.bump_at, bump_deg=args.bump_deg)
        summary = json.loads(
            calib("refine", str(bumped), "--work", str(Path(temporary) / "bump.calib"), "--json", "-q").stdout
        )
        flags = summary["stages"]["iterative"]["decalibration_flags"]
        print(f"bumped bag: {args.bump_deg} deg at frame {args.bump_at} of {args.bump_frames}: flags {flags}")
        for flag in flags:
            reconverged = flag["reconverged_frame"]
            print(
                f"  flagged {flag['flagged_frame'] - args.bump_at} frames after the bump; "
                + (
                    f"re-converged {reconverged - args.bump_at} frames after"
                    if reconverged >= 0
                    else "not re-converged"
                )
            )
        truth = summary.get("truth") or {}
        print(
            "  truth-pair AED px after the bump: "
            + ", ".join(f"{k} {v['aed_px']:.2f}" for k, v in truth.items() if isinstance(v, dict))
        )


if __name__ == "__main__":
    main()
