"""Right or refuse, end to end: `calib refine BAG` (label-free, automatic detectors, attention off) on simulated
bags unlike the README's sample, as a user brings them.

Usage: python benchmarks/scenarios.py [--scenarios NAME ...] [--seeds 1201] [--bags DIR]

Each scenario changes the site, the traffic or the sensors (see SCENARIOS); the seed moves the traffic. Every run
is one `calib refine BAG --json -q` in a fresh work dir. Printed per run: the truth-pair AED of the result against
the floor (the homography fitted to the true pairs), the AED and confidence the tool reported, or its refusal.
A run is "confidently wrong" when it is reported as a calibration while more than 2x the floor: the one outcome
the tool must never give. A clock warning (refine/clock.py: the image stamps look off) is printed with the
--time-offset it suggests. No parameter of the tool was chosen on these scenarios.

Where cars stand in a queue the whole capture, their pairs repeat one place in every frame and dominate the
truth-pair AED, while the automatic detectors learn them as background and never see them: such runs print the
AED on the moving objects' pairs beside it (objects whose center travels at least MIN_TRAVEL_M), and that ratio
judges them.
"""

from __future__ import annotations

import argparse
import json
import tempfile
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from common import SMALL, run_calib
from short_captures import describe, format_row

from calibrefine_cli.geometry.homography import aed, reprojection_errors
from calibrefine_cli.sim.simulate import SimConfig, simulate
from calibrefine_cli.truth.evaluate import locate_truth, truth_pairs

MIN_TRAVEL_M = 2.0

QHD = {"width": 960, "height": 540}
SCENARIOS: dict[str, dict[str, Any]] = {
    # few objects: 4 on average, 1080p, 20 s
    "sparse": {"frames": 200, "objects": 4},
    # a crowded intersection: 40 objects
    "crowded": {**QHD, "frames": 200, "objects": 40},
    # eight cars standing at the stop bars the whole time, ten moving objects
    "queue-stays": {**QHD, "frames": 200, "objects": 10, "queued_vehicles": 8},
    # the same queue driving off after 8 s
    "queue-leaves": {**QHD, "frames": 200, "objects": 10, "queued_vehicles": 8, "queue_release_s": 8.0},
    # a low camera turned away from the LiDAR's heading
    "low-turned": {
        "frames": 200,
        "width": 1280,
        "height": 720,
        "camera_height": 4.5,
        "camera_yaw_deg": -60.0,
        "camera_pitch_deg": 12.0,
    },
    # a high camera looking steeply down, from another corner
    "high-steep": {
        **QHD,
        "frames": 200,
        "camera_x": 14.0,
        "camera_y": -13.0,
        "camera_height": 12.0,
        "camera_yaw_deg": 135.0,
        "camera_pitch_deg": 35.0,
    },
    # a rolled camera with strong barrel distortion
    "roll-distortion": {
        **QHD,
        "frames": 200,
        "camera_roll_deg": 3.0,
        "distortion_k1": -0.12,
        "distortion_k2": 0.03,
    },
    # image stamps 80 ms late against the LiDAR clock
    "clock-late": {**QHD, "frames": 200, "clock_offset_s": 0.08},
    # image stamps 60 ms early, a 1280 x 720 camera on a 9 m pole
    "clock-early": {
        "frames": 200,
        "width": 1280,
        "height": 720,
        "clock_offset_s": -0.06,
        "camera_height": 9.0,
        "camera_yaw_deg": 30.0,
        "camera_pitch_deg": 24.0,
    },
    # 6 s of a 1080p bag
    "short": {"frames": 60},
    # a 16-channel LiDAR and a 640 x 360 camera over 30 s
    "small-16ch": {**SMALL, "frames": 300},
    # a monochrome camera
    "mono": {**QHD, "frames": 200, "image_format": "mono8"},
    # a 7.5 Hz camera beside a 10 Hz LiDAR
    "slow-camera": {**QHD, "frames": 200, "camera_rate_hz": 7.5},
}


def scenario_bag(folder: Path, name: str, seed: int) -> Path:
    """The scenario's bag for `seed`, simulated once into `folder`."""
    bag = folder / f"{name}_s{seed}"
    if not (bag / "metadata.yaml").exists():
        simulate(SimConfig(seed=seed, **SCENARIOS[name]), bag, force=True)
    return bag


def refine(bag: Path, work: Path) -> dict[str, Any]:
    """`calib refine BAG --json -q`: its summary with exit 0, or the exit code and the last stderr line."""
    result = run_calib("refine", str(bag), "--work", str(work), "--json", "-q")
    if result.returncode != 0:
        lines = [line for line in result.stderr.strip().splitlines() if line.strip()]
        return {"exit": result.returncode, "stage": "refine", "message": lines[-1] if lines else ""}
    summary: dict[str, Any] = json.loads(result.stdout)
    summary["exit"] = 0
    return summary


def moving_objects(work: Path, row: dict[str, Any], H: np.ndarray) -> None:
    """Add the AED of H and of its own floor on the moving objects' true pairs to `row` when objects stand still."""
    _, objects_path = locate_truth(work)
    _, xy, _ = truth_pairs(work, objects_path)
    _, moving_xy, moving_uv = truth_pairs(work, objects_path, min_travel_m=MIN_TRAVEL_M)
    if len(moving_xy) == len(xy) or len(moving_xy) < 8:
        return
    floor, _ = cv2.findHomography(moving_xy, moving_uv, 0)  # least squares, as truth_errors' floor
    row["moving"] = {
        "pairs": len(moving_xy),
        "of": len(xy),
        "aed": aed(reprojection_errors(H, moving_xy, moving_uv)),
        "floor": aed(reprojection_errors(floor, moving_xy, moving_uv)),
    }
    row["moving"]["ratio"] = row["moving"]["aed"] / row["moving"]["floor"]


def judged_ratio(row: dict[str, Any]) -> float:
    """The ratio a run is judged by: on the moving objects' pairs where some objects stand still."""
    return float(row["moving"]["ratio"] if "moving" in row else row["ratio"])


def line(name: str, row: dict[str, Any]) -> str:
    text = format_row(name, row)
    clock = row.get("clock") or {}
    if clock.get("significant"):
        text += f"; clock warning: --time-offset {clock['suggested_time_offset_s']:g}"
        text += "" if clock.get("confirmed", True) else " (not confirmed beside a lead)"
    if row["exit"] != 0 or "moving" not in row:
        return text
    moving = row["moving"]
    text = text.replace("  CONFIDENTLY WRONG", "")
    return (
        f"{text}; moving objects ({moving['pairs']} of {moving['of']} pairs): AED {moving['aed']:.2f} px, floor "
        f"{moving['floor']:.2f} px, ratio {moving['ratio']:.2f}"
        + ("  CONFIDENTLY WRONG" if moving["ratio"] > 2 else "")
    )


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--scenarios", nargs="+", default=list(SCENARIOS), choices=list(SCENARIOS))
    parser.add_argument("--seeds", type=int, nargs="+", default=[1201])
    parser.add_argument("--bags", type=Path, default=None, help="Folder to cache the bags and work dirs in.")
    args = parser.parse_args()
    rows: list[tuple[str, dict[str, Any]]] = []
    with tempfile.TemporaryDirectory() as temporary:
        folder = args.bags or Path(temporary)
        folder.mkdir(parents=True, exist_ok=True)
        for seed in args.seeds:
            for name in args.scenarios:
                bag = scenario_bag(folder, name, seed)
                work = folder / f"{bag.name}.calib"
                summary = refine(bag, work)
                row = describe(work, summary)
                if row["exit"] == 0:
                    moving_objects(work, row, np.array(summary["H"]))
                    row["clock"] = summary.get("clock_offset")
                rows.append((f"{name}, seed {seed}", row))
                print(line(*rows[-1]), flush=True)
    answered = [row for _, row in rows if row["exit"] == 0]
    wrong = sum(judged_ratio(row) > 2 for row in answered)
    close = sum(judged_ratio(row) <= 1.5 for row in answered)
    print(
        f"\n{len(rows)} runs: {close} within 1.5x of the floor, {len(answered) - close - wrong} between 1.5x and 2x, "
        f"{wrong} confidently wrong (> 2x, reported as a calibration), {len(rows) - len(answered)} refused"
    )


if __name__ == "__main__":
    main()
