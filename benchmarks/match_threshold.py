"""Label-free match threshold: top-1, precision and F1 of the match stage's one-to-one matches against the
simulator truth, over a sweep of thresholds, on bags other than the Table I test bag (seed 202).

Usage: python benchmarks/match_threshold.py [--bags DIR] [--work DIR]
Bags: site seed 101 (clean), seeds 11 and 12 (lens distortion), and the bundled sample bag. Each runs
`calib extract`, `detect` and `match` (label-free) once (no labels, no truth); the sweep re-selects one-to-one matches from the
stage's `candidates.parquet` (every scored pair inside the prior gate), so every threshold sees the same
scores. The default `match.label_free_threshold` is the threshold with the best mean F1 over these bags.
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

import numpy as np
from common import calib, site_bag

from calibrefine_cli.evaluation import detection_truth_ids, locate_truth
from calibrefine_cli.io.artifacts import read_table
from calibrefine_cli.match.run import select_pairs

THRESHOLDS = (0.001, 0.005, 0.01, 0.02, 0.05, 0.1, 0.2, 0.3, 0.5)


def true_pairs(work: Path) -> set[tuple[int, int]]:
    """(camera_row, lidar_row) of the detections that are one true object in the same frame."""
    _, objects = locate_truth(work)
    camera_ids, lidar_ids = detection_truth_ids(work, objects)
    camera = read_table(work / "detect" / "camera.parquet")
    lidar = read_table(work / "detect" / "lidar.parquet")
    pairs = set()
    for frame in np.unique(camera["frame"]):
        lidar_of_id = {
            int(lidar_ids[r]): int(r) for r in np.flatnonzero(lidar["frame"] == frame) if lidar_ids[r] >= 0
        }
        for r in np.flatnonzero(camera["frame"] == frame):
            if camera_ids[r] >= 0 and int(camera_ids[r]) in lidar_of_id:
                pairs.add((int(r), lidar_of_id[int(camera_ids[r])]))
    return pairs


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--bags", type=Path, default=None)
    parser.add_argument("--work", type=Path, default=None, help="Keep the work directories here.")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as temporary:
        bags = args.bags or Path(temporary)
        bags.mkdir(parents=True, exist_ok=True)
        root = args.work or Path(temporary)
        distorted = {"distortion_k1": -0.08, "distortion_k2": 0.02}
        cases = {
            "site seed 101": site_bag(bags, 101, 300),
            "seed 11 distorted": site_bag(bags, 11, 300, **distorted),
            "seed 12 distorted": site_bag(bags, 12, 300, **distorted),
            "sample bag": Path(__file__).resolve().parents[1] / "sample_data" / "intersection",
        }
        f1 = np.zeros((len(cases), len(THRESHOLDS)))
        print("bag                  " + "  ".join(f"{t:>17g}" for t in THRESHOLDS))
        for index, (name, bag) in enumerate(cases.items()):
            work = root / f"{name.replace(' ', '_')}.calib"
            calib("extract", str(bag), "--work", str(work), "-q")
            calib("detect", "--work", str(work), "-q")
            calib("match", "--work", str(work), "-q")
            truth = true_pairs(work)
            candidates = read_table(work / "match" / "candidates.parquet")
            cells = []
            for column, threshold in enumerate(THRESHOLDS):
                chosen = select_pairs(candidates, threshold)
                found = set(zip(chosen["camera_row"].tolist(), chosen["lidar_row"].tolist(), strict=True))
                top1 = len(found & truth) / len(truth)
                precision = len(found & truth) / max(1, len(found))
                f1[index, column] = 2 * top1 * precision / max(1e-9, top1 + precision)
                cells.append(f"{100 * top1:5.1f}/{100 * precision:5.1f}/{100 * f1[index, column]:5.1f}")
            print(f"{name:20s} " + "  ".join(cells))
        mean = f1.mean(axis=0)
        print("mean F1              " + "  ".join(f"{100 * m:17.2f}" for m in mean))
        print(
            f"cells: top-1 / precision / F1 %; best mean F1 at threshold {THRESHOLDS[int(np.argmax(mean))]:g}"
        )


if __name__ == "__main__":
    main()
