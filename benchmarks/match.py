"""CFD speed and the paper's Table I on simulated data; label-free precision on a held-out bag.

Usage: python benchmarks/match.py [--frames 300] [--train-frames 300] [--epochs 12] [--bags DIR]
1. Table I: the CFD trained on the truth labels of one seed's bag, tested on another seed's bag of the
   same site: binary same/differ accuracy, image and LiDAR class accuracy, and two top-1 figures against
   truth: ranking top-1 (each camera object with a true partner: is its best-scoring LiDAR candidate that
   partner) and match top-1 (share of the true pairs among the one-to-one greedy matches at 0.5).
2. Speed: training seconds per epoch and matching frames/s (all C x L candidate pairs of a frame in one batch).
3. Label-free on the held-out bag: pseudo-label precision of the bootstrap and top-1/precision of the
   final matches, with no labels or truth used.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np
import torch
from common import site_bag

from calibrefine_cli.config import Config, scaled_pixels
from calibrefine_cli.io.artifacts import read_table
from calibrefine_cli.match.run import geometric_penalty, selection_residuals
from calibrefine_cli.match.smoothing import TRACK_GATE_M, TRACK_GATE_PX, smooth_along_tracks, track_ids
from calibrefine_cli.match.train import TrainSettings, evaluate_cfd, score_frames, select_matches, train_cfd
from calibrefine_cli.pipeline import run_detect, run_extract, run_match
from calibrefine_cli.pipeline.inputs import training_data
from calibrefine_cli.truth.evaluate import (
    ambiguous_pairs,
    detection_truth_ids,
    locate_truth,
    score_matches,
    scores_by_object,
)
from calibrefine_cli.truth.labels import truth_labels


def prepared(bag: Path, work: Path) -> Path:
    config = Config()
    run_extract(bag, work, config)
    run_detect(work, config)
    return work


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--frames", type=int, default=300)
    parser.add_argument(
        "--train-frames", type=int, default=None, help="Frames of the training bag (default: --frames)."
    )
    parser.add_argument("--epochs", type=int, default=12)
    parser.add_argument(
        "--objects",
        type=int,
        default=24,
        help="Mean moving objects (about 15 x 15 candidates per frame at 24).",
    )
    parser.add_argument("--bags", type=Path, default=None)
    parser.add_argument(
        "--save-model", type=Path, default=None, help="Write the truth-trained checkpoint here."
    )
    args = parser.parse_args()
    torch.set_num_threads(2)
    with tempfile.TemporaryDirectory() as temporary:
        bags = args.bags or Path(temporary)
        bags.mkdir(parents=True, exist_ok=True)
        train_work = prepared(
            site_bag(bags, 201, args.train_frames or args.frames, objects=args.objects),
            Path(temporary) / "train.calib",
        )
        test_work = prepared(
            site_bag(bags, 202, args.frames, objects=args.objects), Path(temporary) / "test.calib"
        )
        train_data = training_data(train_work)
        truth_labels(train_work, train_data)
        test_data = training_data(test_work)
        truth_labels(test_work, test_data)
        settings = TrainSettings(epochs=args.epochs)
        model, training = train_cfd(train_data, settings, args.save_model)
        per_epoch = training["seconds"] / max(1, len(training["history"]))
        frames = list(range(test_data.detections.frames))
        table = evaluate_cfd(model, test_data, frames, torch.device("cpu"))
        started = time.perf_counter()
        scores = score_frames(model, test_data, frames, torch.device("cpu"))
        scoring = time.perf_counter() - started
        # the match stage's selection: scores averaged along tracks (match.track_window_frames), greedy at 0.5
        det = test_data.detections
        factor = det.image_size[0] / 1920.0
        camera_track, lidar_track = track_ids(det, TRACK_GATE_PX * factor, TRACK_GATE_M)
        match_config = Config().match
        smoothed = smooth_along_tracks(
            scores, camera_track, lidar_track, match_config.track_window_frames, match_config.track_own_weight
        )
        # ... and taken in the geometric order (match.geometry_weight) against the model's reference homography
        pixels = scaled_pixels(match_config, det.image_size[0])
        reference = model.reference_homography.cpu().numpy() if float(model.has_reference) > 0 else None
        found = {
            (int(rows_c[i]), int(rows_l[j]))
            for probabilities, rows_c, rows_l in smoothed.values()
            for i, j in select_matches(
                probabilities,
                0.5,
                geometric_penalty(
                    selection_residuals(reference, det, rows_c, rows_l),
                    match_config.geometry_weight,
                    pixels.geometry_unit_px,
                ),
            )
        }
        stage_top1 = len(found & test_data.positives) / len(test_data.positives)
        _, objects = locate_truth(test_work)
        ambiguous = ambiguous_pairs(test_work, objects, test_data.positives)
        clear = test_data.positives - ambiguous
        stage_clear_top1 = len(found & clear) / len(clear)
        stage_precision = len(found & test_data.positives) / max(1, len(found))
        # by object: a box matched to any detection of its own object (another fragment, a shared cluster) counts
        by_object = scores_by_object(test_work, objects, found, test_data.positives)
        candidates = np.mean([len(det.camera_rows[f]) * len(det.lidar_rows[f]) for f in frames])
        print(
            f"Table I analog (trained on seed 201 truth, {args.train_frames or args.frames} frames, {args.epochs} epochs; "
            f"tested on seed 202, {args.frames} frames):"
        )
        for key in (
            "binary_accuracy",
            "image_class_accuracy",
            "lidar_class_accuracy",
            "ranking_top1",
            "match_top1",
        ):
            print(f"  {key:22s} {100 * table[key]:6.2f} %")
        print(
            f"  match stage top-1      {100 * stage_top1:6.2f} % (scores averaged along tracks over +-"
            f"{match_config.track_window_frames} frames, geometric order weight {match_config.geometry_weight:g}; "
            f"precision {100 * stage_precision:.2f} %)"
        )
        print(
            f"  match stage top-1      {100 * stage_clear_top1:6.2f} % on the {len(clear)} true pairs that are not "
            f"ambiguous ({len(ambiguous)} are: their cluster is within 1 m of two seen objects' footprints)"
        )
        print(
            f"  match stage by object  {100 * by_object['object_top1']:6.2f} % (the box's match is a detection of its "
            f"own object, the truth's pick or not; precision {100 * by_object['object_precision']:.2f} %)"
        )
        print(
            f"speed: training {per_epoch:.2f} s/epoch ({training['train_frames']} frames); matching {len(frames) / scoring:.1f} frames/s "
            f"({candidates:.0f} candidate pairs per frame, about {np.sqrt(candidates):.0f} x {np.sqrt(candidates):.0f})"
        )
        # label-free on the held-out bag: the match stage as `calib refine BAG` runs it, no labels or truth
        run_match(test_work, Config())
        camera_ids, lidar_ids = detection_truth_ids(test_work, objects)
        pseudo = read_table(test_work / "match" / "pseudo_labels.parquet")
        true = (camera_ids[pseudo["camera_row"]] >= 0) & (
            camera_ids[pseudo["camera_row"]] == lidar_ids[pseudo["lidar_row"]]
        )
        positive = pseudo["positive"].astype(bool)
        print(
            f"label-free on seed 202: pseudo-label precision {100 * true[positive].mean():.2f} % of "
            f"{int(positive.sum())} pseudo-positive pairs (all {len(true)} bootstrap-gated pairs: {100 * true.mean():.2f} %)"
        )
        final = score_matches(test_work, objects)
        print(
            f"  final matches: top-1 {100 * final['top1']:.2f} % ({100 * final['top1_unambiguous']:.2f} % on the "
            f"unambiguous true pairs), precision {100 * final['precision']:.2f} % "
            f"({final['matches']} matches, {final['true_pairs']} true pairs); by object: top-1 "
            f"{100 * final['object_top1']:.2f} %, precision {100 * final['object_precision']:.2f} %"
        )


if __name__ == "__main__":
    main()
