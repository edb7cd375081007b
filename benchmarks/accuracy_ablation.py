"""The paper's Table VII ablation on held-out simulated bags with non-planar effects (label-free path).

Usage: python benchmarks/accuracy_ablation.py [--seeds 11 12 13] [--frames 300] [--bags DIR]
Bags: 1080p, 32 channels, lens distortion k1 -0.08 / k2 0.02, curbs and tall vehicles (the simulator's
default scene). Prints Coarse / + Iterative / + Attention AED and RMSE on the true object-center pairs,
with the floor (the homography fitted to the true pairs), per seed.
"""

from __future__ import annotations

import argparse
import json
import tempfile
from pathlib import Path

from common import calib, site_bag


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--seeds", type=int, nargs="+", default=[11, 12, 13])
    parser.add_argument("--frames", type=int, default=300)
    parser.add_argument("--bags", type=Path, default=None)
    args = parser.parse_args()
    rows = ("coarse", "iterative", "attention", "attention_framewise", "floor")
    with tempfile.TemporaryDirectory() as temporary:
        bags = args.bags or Path(temporary)
        bags.mkdir(parents=True, exist_ok=True)
        print("seed  " + "  ".join(f"{r:>22s}" for r in rows) + "   attention vs iterative (frame-wise)")
        for seed in args.seeds:
            bag = site_bag(bags, seed, args.frames, distortion_k1=-0.08, distortion_k2=0.02)
            work = Path(temporary) / f"s{seed}.calib"
            truth = json.loads(
                calib("refine", str(bag), "--work", str(work), "--attention", "--json", "-q").stdout
            )["truth"]
            cells = [f"{truth[r]['aed_px']:9.2f} / {truth[r]['rmse_px']:9.2f}" for r in rows]
            change = 100 * (truth["attention_framewise"]["aed_px"] / truth["iterative"]["aed_px"] - 1)
            print(f"{seed:4d}  " + "  ".join(cells) + f"   {change:+.1f} %")
        print("cells: AED / RMSE px on true pairs")


if __name__ == "__main__":
    main()
