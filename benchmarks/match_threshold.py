"""Label-free match threshold: top-1, precision and F1 of the match stage's one-to-one matches against the
simulator truth, over a sweep of thresholds, on bags other than the Table I test bag (seed 202).

Usage: python benchmarks/match_threshold.py [--bags DIR] [--work DIR]
Bags: site seed 101 (clean), seeds 11 and 12 (lens distortion), and the bundled sample bag. Each runs
`calib extract`, `detect` and `match` (label-free) once (no labels, no truth); the sweep re-selects one-to-one matches from the
stage's `candidates.parquet` (every scored pair inside the prior gate), so every threshold sees the same
scores. The default `match.label_free_threshold` is the threshold with the best mean F1 over these bags.
With --smoothing, each bag's checkpoint rescores every pair and the track-averaging window and weight
(`match.track_window_frames`, `match.track_own_weight`) are swept at the default threshold. Both sweeps take pairs
in the stage's geometric order (`match.geometry_weight`); a second table sweeps that weight at the default
threshold.
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

import numpy as np
from common import calib, site_bag

from calibrefine_cli.config import MatchConfig, scaled_pixels
from calibrefine_cli.io.artifacts import read_json, read_table
from calibrefine_cli.io.detections import load_detections
from calibrefine_cli.match.bootstrap import box_gates
from calibrefine_cli.match.run import (
    geometric_penalty,
    in_view_candidates,
    prior_mask,
    select_pairs,
    selection_residuals,
)
from calibrefine_cli.match.smoothing import TRACK_GATE_M, TRACK_GATE_PX, smooth_along_tracks, track_ids
from calibrefine_cli.match.train import load_model, score_frames, select_matches
from calibrefine_cli.pipeline.inputs import training_data
from calibrefine_cli.truth.evaluate import locate_truth, true_detection_pairs

THRESHOLDS = (0.001, 0.005, 0.01, 0.02, 0.05, 0.1, 0.2, 0.3, 0.5)
GEOMETRY_WEIGHTS = (0.0, 0.3, 1.0, 3.0)
SMOOTHING = ((0, 1.0), (5, 0.3), (5, 0.5), (10, 0.3), (10, 0.5), (10, 0.7), (20, 0.3), (20, 0.5))


def scored(
    candidates: dict[str, np.ndarray],
    truth: set[tuple[int, int]],
    threshold: float,
    weight: float,
    unit_px: float,
) -> tuple[float, float, float]:
    """Top-1, precision and F1 against `truth` of the one-to-one selection from a candidates table."""
    chosen = select_pairs(candidates, threshold, weight, unit_px)
    found = set(zip(chosen["camera_row"].tolist(), chosen["lidar_row"].tolist(), strict=True))
    top1 = len(found & truth) / len(truth)
    precision = len(found & truth) / max(1, len(found))
    return top1, precision, 2 * top1 * precision / max(1e-9, top1 + precision)


def smoothing_f1(work: Path, truth: set[tuple[int, int]]) -> list[float]:
    """F1 of the label-free matches of `work` for each (window, own weight) of SMOOTHING, at the default threshold,
    taken in the stage's geometric order."""
    import torch

    config = MatchConfig()
    det = load_detections(work)
    H = np.array(read_json(work / "match" / "bootstrap.json")["H_pixel_from_lidar_ground"])
    model, _ = load_model(work / "match" / "model.pt", "cpu")
    data = training_data(work, det)
    data.lidar_candidates = in_view_candidates(det, H)
    scores = score_frames(model, data, list(range(det.frames)), torch.device("cpu"))
    factor = det.image_size[0] / 1920.0
    camera_track, lidar_track = track_ids(det, TRACK_GATE_PX * factor, TRACK_GATE_M)
    pixels = scaled_pixels(config, det.image_size[0])
    reference = model.reference_homography.cpu().numpy() if float(model.has_reference) > 0 else H
    out = []
    for window, own_weight in SMOOTHING:
        found = set()
        for probabilities, rows_c, rows_l in smooth_along_tracks(
            scores, camera_track, lidar_track, window, own_weight
        ).values():
            gates = box_gates(det, rows_c, pixels.prior_gate_px, config.prior_gate_box_fraction)
            masked = probabilities * prior_mask(H, det.camera_uv[rows_c], det.lidar_xy[rows_l], gates)
            penalty = geometric_penalty(
                selection_residuals(reference, det, rows_c, rows_l),
                config.geometry_weight,
                pixels.geometry_unit_px,
            )
            found |= {
                (int(rows_c[i]), int(rows_l[j]))
                for i, j in select_matches(masked, config.label_free_threshold, penalty)
            }
        top1 = len(found & truth) / len(truth)
        precision = len(found & truth) / max(1, len(found))
        out.append(2 * top1 * precision / max(1e-9, top1 + precision))
    return out


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--bags", type=Path, default=None)
    parser.add_argument("--work", type=Path, default=None, help="Keep the work directories here.")
    parser.add_argument("--smoothing", action="store_true", help="Also sweep the track averaging.")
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
        geometric = np.zeros((len(cases), len(GEOMETRY_WEIGHTS), 3))
        config = MatchConfig()
        smoothed = np.zeros((len(cases), len(SMOOTHING)))
        print("bag                  " + "  ".join(f"{t:>17g}" for t in THRESHOLDS))
        for index, (name, bag) in enumerate(cases.items()):
            work = root / f"{name.replace(' ', '_')}.calib"
            calib("extract", str(bag), "--work", str(work), "-q")
            calib("detect", "--work", str(work), "-q")
            calib("match", "--work", str(work), "-q")
            truth = true_detection_pairs(work, locate_truth(work)[1])
            candidates = read_table(work / "match" / "candidates.parquet")
            unit_px = read_json(work / "match" / "manifest.json")["counts"]["geometry_unit_px"]

            cells = []
            for column, threshold in enumerate(THRESHOLDS):
                top1, precision, f1[index, column] = scored(
                    candidates, truth, threshold, config.geometry_weight, unit_px
                )
                cells.append(f"{100 * top1:5.1f}/{100 * precision:5.1f}/{100 * f1[index, column]:5.1f}")
            print(f"{name:20s} " + "  ".join(cells))
            for column, weight in enumerate(GEOMETRY_WEIGHTS):
                geometric[index, column] = scored(
                    candidates, truth, config.label_free_threshold, weight, unit_px
                )
            if args.smoothing:
                smoothed[index] = smoothing_f1(work, truth)
        mean = f1.mean(axis=0)
        print("mean F1              " + "  ".join(f"{100 * m:17.2f}" for m in mean))
        print(
            f"cells: top-1 / precision / F1 %; best mean F1 at threshold {THRESHOLDS[int(np.argmax(mean))]:g}"
        )
        print(
            f"geometric order weight at threshold {config.label_free_threshold:g}: top-1 / precision / F1 % per bag, "
            "then the mean F1"
        )
        for column, weight in enumerate(GEOMETRY_WEIGHTS):
            per_bag = "  ".join(
                "/".join(f"{100 * v:5.2f}" for v in geometric[index, column]) for index in range(len(cases))
            )
            print(f"  {weight:3.1f}   {per_bag}   mean F1 {100 * geometric[:, column, 2].mean():6.2f}")
        if args.smoothing:
            print(
                "track averaging (window frames, own weight): F1 % per bag at the default threshold, then the mean"
            )
            for column, (window, own_weight) in enumerate(SMOOTHING):
                per_bag = " ".join(f"{100 * v:6.2f}" for v in smoothed[:, column])
                print(
                    f"  {window:3d} {own_weight:.1f}   {per_bag}   mean {100 * smoothed[:, column].mean():6.2f}"
                )


if __name__ == "__main__":
    main()
