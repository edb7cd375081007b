"""CFD inference cost per frame by object density: every camera x LiDAR pair scored, against the pairs geometry
allows (`match.run.plausible_pairs`: within the reach of the model's reference homography).

Usage: python benchmarks/cfd_inference.py [--objects 10 20 30] [--frames 300] [--repeats 3] [--device cpu]
    [--bags DIR]

For each density, a 1080p / 32-channel bag of the default site (seed 102) is extracted and detected once (cached
with --bags), then the shipped checkpoint (`--model default`, trained on this site) scores every frame. Printed:
camera boxes and LiDAR clusters per frame, pairs scored per frame, milliseconds per frame (best of --repeats;
encoders, pair head and the copy to numpy, as the match stage runs them; target <= 10 ms at 20 x 25 pairs), and how
many of the matches (the match stage's selection) are the same with the filter. Run it alone on the machine.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np
import torch
from common import site_bag

from calibrefine_cli.config import Config
from calibrefine_cli.match.model import CommonFeatureDiscriminator
from calibrefine_cli.match.run import plausible_pairs, selection_residuals
from calibrefine_cli.match.train import PairFilter, TrainingData, load_model, score_frames, select_matches
from calibrefine_cli.pipeline import run_detect, run_extract
from calibrefine_cli.pipeline.inputs import training_data

Scores = dict[int, tuple[np.ndarray, np.ndarray, np.ndarray]]


def matches(scores: Scores, data: TrainingData, reference: np.ndarray) -> set[tuple[int, int]]:
    """One-to-one matches at 0.5 in the match stage's geometric order against the model's reference homography
    (no track smoothing); (camera row, LiDAR row) pairs."""
    from calibrefine_cli.config import scaled_pixels
    from calibrefine_cli.match.run import geometric_penalty

    config = Config().match
    unit = scaled_pixels(config, data.detections.image_size[0]).geometry_unit_px
    found = set()
    for probabilities, rows_c, rows_l in scores.values():
        residuals = selection_residuals(reference, data.detections, rows_c, rows_l)
        penalty = geometric_penalty(residuals, config.geometry_weight, unit)
        found |= {(int(rows_c[i]), int(rows_l[j])) for i, j in select_matches(probabilities, 0.5, penalty)}
    return found


def timed(
    model: CommonFeatureDiscriminator,
    data: TrainingData,
    device: torch.device,
    plausible: PairFilter | None,
    repeats: int,
) -> tuple[float, Scores]:
    """(Best wall seconds of `repeats` runs of `score_frames` over every frame, the last run's scores)."""
    best, result = float("inf"), {}
    for _ in range(repeats):
        started = time.perf_counter()
        result = score_frames(model, data, list(range(data.detections.frames)), device, plausible)
        best = min(best, time.perf_counter() - started)
    return best, result


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--objects", type=int, nargs="+", default=[10, 20, 30])
    parser.add_argument("--frames", type=int, default=300)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--bags", type=Path, default=None, help="Folder to cache the bags and work dirs in.")
    args = parser.parse_args()
    torch.set_num_threads(2)
    device = torch.device(args.device)
    model, _ = load_model(Path("default"), args.device)
    reference = model.reference_homography.cpu().numpy()
    with tempfile.TemporaryDirectory() as temporary:
        folder = args.bags or Path(temporary)
        folder.mkdir(parents=True, exist_ok=True)
        for objects in args.objects:
            bag = site_bag(folder, 102, args.frames, objects=objects)
            work = folder / f"{bag.name}.calib"
            run_extract(bag, work, Config())
            run_detect(work, Config())
            data = training_data(work)
            det = data.detections
            frames = list(range(det.frames))
            inside = plausible_pairs(det, Config().match, None, reference)
            full_s, full = timed(model, data, device, None, args.repeats)
            kept_s, kept = timed(model, data, device, inside, args.repeats)
            pairs = np.mean([len(det.camera_rows[f]) * len(det.lidar_rows[f]) for f in frames])
            plausible = np.mean(
                [inside(f, det.camera_rows[f], det.lidar_rows[f]).sum() for f in frames] if inside else [0]
            )
            same = matches(full, data, reference)
            filtered = matches(kept, data, reference)
            boxes = np.mean([len(r) for r in det.camera_rows])
            clusters = np.mean([len(r) for r in det.lidar_rows])
            print(
                f"{objects} objects ({boxes:.1f} camera boxes x {clusters:.1f} LiDAR clusters per frame, "
                f"{args.device}): every pair ({pairs:.0f}/frame) {1000 * full_s / len(frames):.2f} ms/frame; "
                f"plausible pairs ({plausible:.0f}/frame) {1000 * kept_s / len(frames):.2f} ms/frame "
                f"(x{full_s / kept_s:.2f}); matches {len(same & filtered)} of {len(same)} the same, "
                f"{len(filtered - same)} new",
                flush=True,
            )


if __name__ == "__main__":
    main()
