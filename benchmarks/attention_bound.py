"""An upper bound for the attention stage's gain: per-frame corrections fitted directly to each frame's own
matched detections (no learning), scored on the true object-center pairs against the iterative H.

Usage: python benchmarks/attention_bound.py [--seeds 11 12 13] [--frames 300] [--bags DIR]
The attention model's self-supervised loss only sees a frame's LiDAR centers matched to its camera centers
under the iterative H (greedy, within the 40 px gate at 1920 px). Fitting a translation, a similarity or an
affine map to those pairs (frames f - w .. f + w) is the best a per-frame correction can learn from that
signal; the printed change is its truth-pair AED relative to iterative (same bags as accuracy_ablation.py).
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

import cv2
import numpy as np
from common import calib, site_bag

from calibrefine_cli.geometry.homography import project
from calibrefine_cli.geometry.sampling import match_points
from calibrefine_cli.io.artifacts import read_json
from calibrefine_cli.io.detections import load_detections
from calibrefine_cli.truth.evaluate import locate_truth, truth_pairs

WINDOWS = (0, 2, 5)


def corrected_errors(work: Path, kind: str, window: int) -> tuple[float, float]:
    """(iterative AED, corrected AED) px on the true pairs of `work` for one kind of per-frame fit."""
    _, objects = locate_truth(work)
    frames, xy, uv = truth_pairs(work, objects)
    H = np.array(read_json(work / "refine" / "calibration.json")["H_pixel_from_lidar_ground"])
    det = load_detections(work)
    gate = 40.0 * det.image_size[0] / 1920.0
    matched_frame, matched_xy, matched_uv = [], [], []
    for frame in range(det.frames):
        rows_c, rows_l = det.camera_rows[frame], det.lidar_rows[frame]
        for a, b in match_points(project(H, det.lidar_xy[rows_l]), det.camera_uv[rows_c], gate):
            matched_frame.append(frame)
            matched_xy.append(det.lidar_xy[rows_l[a]])
            matched_uv.append(det.camera_uv[rows_c[b]])
    pair_frame, pair_xy, pair_uv = np.array(matched_frame), np.array(matched_xy), np.array(matched_uv)
    base = np.linalg.norm(project(H, xy) - uv, axis=1)
    errors = []
    for frame in np.unique(frames):
        near = np.abs(pair_frame - frame) <= window
        scored = frames == frame
        predicted = project(H, xy[scored])
        source = project(H, pair_xy[near]).astype(np.float32)
        target = pair_uv[near].astype(np.float32)
        if len(source) >= 3 and kind == "translation":
            predicted = predicted + np.median(target - source, axis=0)
        elif len(source) >= 3:
            fit = cv2.estimateAffinePartial2D if kind == "similarity" else cv2.estimateAffine2D
            M, _ = fit(source, target, method=cv2.LMEDS)
            if M is not None:
                predicted = predicted @ M[:, :2].T + M[:, 2]
        errors.append(np.linalg.norm(predicted - uv[scored], axis=1))
    return float(base.mean()), float(np.concatenate(errors).mean())


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--seeds", type=int, nargs="+", default=[11, 12, 13])
    parser.add_argument("--frames", type=int, default=300)
    parser.add_argument("--bags", type=Path, default=None)
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as temporary:
        bags = args.bags or Path(temporary)
        bags.mkdir(parents=True, exist_ok=True)
        print(
            "seed  iterative AED  " + "  ".join(f"{k:>22s}" for k in ("translation", "similarity", "affine"))
        )
        for seed in args.seeds:
            bag = site_bag(bags, seed, args.frames, distortion_k1=-0.08, distortion_k2=0.02)
            work = Path(temporary) / f"s{seed}.calib"
            calib("refine", str(bag), "--work", str(work), "-q")
            cells, base = [], 0.0
            for kind in ("translation", "similarity", "affine"):
                changes = []
                for window in WINDOWS:
                    base, corrected = corrected_errors(work, kind, window)
                    changes.append(f"{100 * (corrected / base - 1):+6.1f}")
                cells.append(" /".join(changes) + " %")
            print(f"{seed:4d}  {base:10.2f} px  " + "  ".join(f"{c:>22s}" for c in cells))
        print(
            f"cells: truth-pair AED change vs iterative for per-frame fits over frames f +- w, w = {WINDOWS}"
        )


if __name__ == "__main__":
    main()
