"""End-to-end throughput of `calib refine BAG` (attention off) at 1080p / 32 channels, beside the extract floor.

Usage: python benchmarks/refine.py [--frames 300] [--bags DIR] [--repeats 3]
1. Site bag A, first run on a new site: label-free bootstrap + CFD training included (wall time; target < 5 min).
2. Site bag B (same site, other traffic) with A's trained matcher (`--model`): frames/s of all stages
   (target >= 25 frames/s on 2 cores; the median of --repeats runs), beside the bare read+decode floor of B measured in the same run.
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

from common import calib, site_bag


def improvement(summary: dict) -> str:
    """Coarse -> iterative change of the truth-pair AED, and the share of the coarse-to-floor gap it closes."""
    truth = summary.get("truth") or {}
    if not all(isinstance(truth.get(k), dict) for k in ("coarse", "iterative", "floor")):
        return ""
    coarse, iterative, floor = (truth[k]["aed_px"] for k in ("coarse", "iterative", "floor"))
    gap = coarse - floor
    closed = f", {100 * (coarse - iterative) / gap:.0f} % of the coarse-floor gap closed" if gap > 0 else ""
    return f"; coarse -> iterative {100 * (iterative / coarse - 1):+.1f} %{closed}"


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--frames", type=int, default=300)
    parser.add_argument("--bags", type=Path, default=None, help="Folder to cache the simulated bags in.")
    parser.add_argument("--repeats", type=int, default=3, help="Runs of site B (the median is reported).")
    args = parser.parse_args()
    from extract import floor

    with tempfile.TemporaryDirectory() as temporary:
        bags = args.bags or Path(temporary)
        bags.mkdir(parents=True, exist_ok=True)
        bag_a, bag_b = site_bag(bags, 101, args.frames), site_bag(bags, 102, args.frames)
        work_a, work_b = Path(temporary) / "a.calib", Path(temporary) / "b.calib"
        started = time.perf_counter()
        first = json.loads(calib("refine", str(bag_a), "--work", str(work_a), "--json", "-q").stdout)
        first_s = time.perf_counter() - started
        model = work_a / "match" / "model.pt"
        floor_fps = floor(bag_b)
        runs: list[tuple[float, dict]] = []
        for repeat in range(args.repeats):  # fresh work dirs: every stage runs each time
            started = time.perf_counter()
            output = calib(
                "refine", str(bag_b), "--work", f"{work_b}{repeat}", "--model", str(model), "--json", "-q"
            ).stdout
            runs.append((time.perf_counter() - started, json.loads(output)))
        runs.sort(key=lambda run: run[0])
        second_s, second = runs[len(runs) // 2]
        frames = args.frames
        print(
            f"site A, new site (label-free matcher training included): {first_s:.1f} s for {frames} frames; stages {first['seconds']}"
        )
        print(
            "  truth-pair AED px: "
            + ", ".join(
                f"{k} {v['aed_px']:.2f}" for k, v in (first.get("truth") or {}).items() if isinstance(v, dict)
            )
            + improvement(first)
        )
        print(
            f"site B, trained matcher: {second_s:.1f} s -> {frames / second_s:.1f} frames/s end to end "
            f"(process start included; median of {len(runs)} runs: "
            + ", ".join(f"{frames / seconds:.1f}" for seconds, _ in runs)
            + " frames/s)"
        )
        stage_sum = sum(v for v in second["seconds"].values() if v)
        print(f"  stages only: {frames / stage_sum:.1f} frames/s; stages {second['seconds']}")
        print(
            f"  extract floor (read + decode) of B in this run: {floor_fps:.1f} frames/s; end-to-end / floor = {frames / second_s / floor_fps:.2f}"
        )
        print(
            "  truth-pair AED px: "
            + ", ".join(
                f"{k} {v['aed_px']:.2f}"
                for k, v in (second.get("truth") or {}).items()
                if isinstance(v, dict)
            )
            + improvement(second)
        )


if __name__ == "__main__":
    main()
