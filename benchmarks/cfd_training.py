"""Time of one CFD training batch by crop budget (`match.batch_crops`): does computing a busy batch in passes of
at most that many camera crops, which bounds training memory, cost time?

Usage: python benchmarks/cfd_training.py [--budgets 100000 96 64 48 32] [--objects 20] [--frames 300]
    [--batches 60] [--bags DIR]

A 640 x 360 / 16-channel bag of the default site (seed 102, the bags of `benchmarks/memory.py --small`) is extracted
and detected once (cached with --bags). Then an untrained CFD computes the gradient of `--batches` random batches of
`match.batch_frames` frames (`train.batch_gradient`, as CFD training runs it), every budget on every batch, their
order alternating, so that the machine's speed drifts alike for all. Printed: crops per batch, and per budget its
passes per batch and the median and mean seconds per batch (the first five batches left out: warm-up). Peak memory
is a process's high-water mark, so it is measured per budget by `benchmarks/memory.py` runs, not here. Run it alone
on the machine.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np
import torch
from common import SMALL, site_bag

from calibrefine_cli.config import Config
from calibrefine_cli.match.model import CFDConfig, CommonFeatureDiscriminator
from calibrefine_cli.match.train import batch_gradient, crop_groups
from calibrefine_cli.pipeline import run_detect, run_extract
from calibrefine_cli.pipeline.inputs import training_data

WARM_UP = 5


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--budgets", type=int, nargs="+", default=[100000, 96, 64, 48, 32])
    parser.add_argument("--objects", type=int, default=20)
    parser.add_argument("--frames", type=int, default=300)
    parser.add_argument("--batches", type=int, default=60)
    parser.add_argument("--bags", type=Path, default=None, help="folder to cache the bag and its work dir in")
    args = parser.parse_args()
    torch.set_num_threads(2)
    with tempfile.TemporaryDirectory() as temporary:
        folder = args.bags or Path(temporary)
        folder.mkdir(parents=True, exist_ok=True)
        bag = site_bag(folder, 102, args.frames, **{**SMALL, "objects": args.objects})
        work = folder / f"{bag.name}.training.calib"
        if not (work / "detect" / "manifest.json").exists():
            run_extract(bag, work, Config())
            run_detect(work, Config())
        data = training_data(work)
        det = data.detections
        usable = [f for f in range(det.frames) if len(det.camera_rows[f]) and len(det.lidar_rows[f])]
        rng = np.random.default_rng(0)
        batch_frames = Config().match.batch_frames
        batches = [rng.choice(usable, batch_frames, replace=False) for _ in range(args.batches)]
        torch.manual_seed(0)
        config = CFDConfig(crop_px=data.crops.shape[1], sample_points=data.points.shape[1])
        model = CommonFeatureDiscriminator(config).train()
        seconds: dict[int, list[float]] = {budget: [] for budget in args.budgets}
        for index, frames in enumerate(batches):
            order = args.budgets if index % 2 else args.budgets[::-1]
            for budget in order:
                model.zero_grad()
                started = time.perf_counter()
                batch_gradient(model, data, frames, torch.device("cpu"), torch.tensor(3.0), budget)
                seconds[budget].append(time.perf_counter() - started)
        crops = [sum(len(det.camera_rows[int(f)]) for f in frames) for frames in batches]
        print(
            f"{args.objects} objects, {args.frames} sweeps: {batch_frames} frames a batch, "
            f"{np.mean(crops):.0f} camera crops on average (at most {max(crops)})"
        )
        for budget, times in seconds.items():
            passes = np.mean([len(crop_groups(frames, det.camera_rows, budget)) for frames in batches])
            kept = times[WARM_UP:]
            print(
                f"  batch_crops {budget:6d}: {passes:.1f} passes a batch, median {np.median(kept):.3f} s, "
                f"mean {np.mean(kept):.3f} s a batch"
            )


if __name__ == "__main__":
    main()
