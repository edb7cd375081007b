"""Attention refinement cost (Table VIII analog): training time and inference ms/frame, beside the iterative stage.

Usage: python benchmarks/attention.py [--frames 300] [--bags DIR] [--device cpu|cuda]
Runs extract, detect, match, coarse and refine on a 1080p / 32-channel site bag, then times in one run:
the iterative stage (Algorithm 1) per frame, the attention training, and attention inference per frame
(batch 1, the online case, and batched). With --device cuda (and a GPU) the attention parts run there.
"""

from __future__ import annotations

import argparse
import dataclasses
import tempfile
import time
from pathlib import Path

import numpy as np
import torch
from common import site_bag

from calibrefine_cli.config import Config, scaled_pixels
from calibrefine_cli.io.artifacts import read_json
from calibrefine_cli.io.detections import load_detections
from calibrefine_cli.io.extract import FrameStore
from calibrefine_cli.pipeline import run_pipeline
from calibrefine_cli.refine.attention_stage import build_attention_data, refine_with_attention
from calibrefine_cli.refine.iterative import iterative_refinement


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--frames", type=int, default=300)
    parser.add_argument("--bags", type=Path, default=None)
    parser.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as temporary:
        bags = args.bags or Path(temporary)
        bags.mkdir(parents=True, exist_ok=True)
        bag = site_bag(bags, 401, args.frames, distortion_k1=-0.08, distortion_k2=0.02)
        work = Path(temporary) / "work"
        config = Config()
        run_pipeline(bag, work, config)
        det = load_detections(work)
        H0 = np.array(read_json(work / "coarse" / "calibration.json")["H_pixel_from_lidar_ground"])
        started = time.perf_counter()
        result = iterative_refinement(det, H0, scaled_pixels(config.refine, det.image_size[0]))
        iterative_ms = 1000 * (time.perf_counter() - started) / det.frames
        attention = scaled_pixels(config.attention, det.image_size[0])
        attention = dataclasses.replace(attention, device=args.device)
        started = time.perf_counter()
        data = build_attention_data(FrameStore(work / "extract"), det, result.H, attention, attention.gate_px)
        prepare_s = time.perf_counter() - started
        started = time.perf_counter()
        outcome = refine_with_attention(data, result.H, attention, attention.gate_px, [])
        train_s = time.perf_counter() - started
        from calibrefine_cli.refine.attention import predict_homographies

        model = outcome["model"]
        rows = np.arange(len(data))
        predict_homographies(model, data, result.H, rows[:4], args.device, batch_size=1)  # warm-up
        started = time.perf_counter()
        predict_homographies(model, data, result.H, rows, args.device, batch_size=1)
        online_ms = 1000 * (time.perf_counter() - started) / len(rows)
        started = time.perf_counter()
        predict_homographies(model, data, result.H, rows, args.device, batch_size=32)
        batched_ms = 1000 * (time.perf_counter() - started) / len(rows)
        print(
            f"device {args.device}; {det.frames} frames at {det.image_size[0]}x{det.image_size[1]}; epochs {attention.epochs}"
        )
        print(f"  iterative refinement (Algorithm 1):   {iterative_ms:8.2f} ms/frame")
        print(f"  attention inputs (decode + resize):   {1000 * prepare_s / det.frames:8.2f} ms/frame")
        print(
            f"  attention training:                   {train_s:8.1f} s ({train_s / attention.epochs:.2f} s/epoch)"
        )
        print(f"  attention inference, batch 1:         {online_ms:8.2f} ms/frame (online, frame-wise H*)")
        print(f"  attention inference, batch 32:        {batched_ms:8.2f} ms/frame")
        print(
            f"  held-out AED px: iterative {outcome['heldout']['aed_iterative_px']:.2f}, "
            f"frame-wise H* {outcome['heldout']['aed_framewise_px']:.2f} (kept: {outcome['kept_framewise']})"
        )


if __name__ == "__main__":
    main()
