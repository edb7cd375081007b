"""Short and sparse captures: is the label-free calibration right, or does it refuse?

Usage: python benchmarks/short_captures.py [--seeds 601 602 603 604 605] [--bags DIR] [--auto]

For every seed: a 32-sweep 1080p / 32-channel bag of the simulated intersection (3.2 s), and bring-your-own
boxes made from the simulator's truth, as a dataset's labels would be:
- LiDAR boxes for every object with at least one LiDAR hit, in the camera's view or not;
- camera boxes (the visible part) for every object at least 30 % visible in the image.
Matrix: {32 consecutive frames labelled, 16 of 32 (every other), 8 of 32 (every fourth)} x {clean boxes,
noisy boxes: 3 px / 0.2 m noise, 10 % of the boxes dropped, 10 % false boxes on each side}. With --auto,
the automatic detectors on 32- and 100-sweep bags as well.

Each run is `calib extract` -> `calib detect` (the box files) -> `calib match` -> `calib coarse` ->
`calib refine --json`; it prints the truth-pair AED of the result against the floor (the homography fitted
to the true pairs) and the confidence the tool reported, or the refusal. A run is "confidently wrong" when
it is reported as a calibration while more than 2x the floor.
"""

from __future__ import annotations

import argparse
import csv
import json
import subprocess
import sys
import tempfile
from pathlib import Path
from typing import Any

import numpy as np
from common import site_bag

# the seeds the short-capture search was tuned on; the default matrix uses others
TUNING_SEEDS = (501, 502)
STRIDES = {32: 1, 16: 2, 8: 4}  # labelled frames of 32 -> every n-th frame


def write_truth_boxes(
    objects_path: Path,
    out: Path,
    stride: int,
    noisy: bool,
    seed: int,
    image_size: tuple[int, int] = (1920, 1080),
) -> tuple[Path, Path]:
    """Camera and LiDAR box CSVs (the `calib detect` import format) from the simulator's objects table."""
    import pyarrow.parquet as pq

    table = pq.read_table(objects_path).to_pydict()
    columns = {k: np.asarray(v) for k, v in table.items()}
    rng = np.random.default_rng(seed)
    frames = np.unique(columns["frame"])
    labelled = set(frames[::stride].tolist())
    width, height = image_size
    camera_rows: list[list[Any]] = []
    lidar_rows: list[list[Any]] = []
    for index in range(len(columns["frame"])):
        frame = int(columns["frame"][index])
        if frame not in labelled:
            continue
        if noisy and rng.random() < 0.1:
            pass  # this object's LiDAR box is dropped
        elif columns["hits"][index] >= 1:
            center = np.array([columns[k][index] for k in ("cx", "cy", "cz")], float)
            if noisy:
                center[:2] += rng.normal(0, 0.2, 2)
            lidar_rows.append(
                [int(columns["cloud_stamp_ns"][index]), *center.tolist()]
                + [float(columns[k][index]) for k in ("sx", "sy", "sz", "yaw")]
            )
        if noisy and rng.random() < 0.1:
            continue  # this object's camera box is dropped
        if bool(columns["in_image"][index]) and columns["visibility"][index] >= 0.3:
            box = np.array(
                [columns[k][index] for k in ("visible_u0", "visible_v0", "visible_u1", "visible_v1")]
            )
            if noisy:
                box = box + rng.normal(0, 3.0, 4)
            if box[2] - box[0] > 2 and box[3] - box[1] > 2:
                camera_rows.append([int(columns["image_stamp_ns"][index]), *box.tolist()])
    if noisy:  # 10 % false boxes on each side, in labelled frames
        camera_stamps = {
            int(f): int(s) for f, s in zip(columns["frame"], columns["image_stamp_ns"], strict=True)
        }
        cloud_stamps = {
            int(f): int(s) for f, s in zip(columns["frame"], columns["cloud_stamp_ns"], strict=True)
        }
        for _ in range(max(1, len(camera_rows) // 10)):
            frame = int(rng.choice(sorted(labelled)))
            w, h = rng.uniform(30, 250), rng.uniform(30, 200)
            u, v = rng.uniform(0, width - w), rng.uniform(height * 0.3, height - h)
            camera_rows.append([camera_stamps[frame], u, v, u + w, v + h])
        for _ in range(max(1, len(lidar_rows) // 10)):
            frame = int(rng.choice(sorted(labelled)))
            x, y = rng.uniform(-40, 40, 2)
            lidar_rows.append([cloud_stamps[frame], x, y, -5.0, 4.0, 1.8, 1.5, rng.uniform(-np.pi, np.pi)])
    camera_csv, lidar_csv = out / "camera.csv", out / "lidar.csv"
    with camera_csv.open("w", newline="") as handle:
        writer = csv.writer(handle)
        writer.writerow(["stamp_ns", "x0", "y0", "x1", "y1"])
        writer.writerows(camera_rows)
    with lidar_csv.open("w", newline="") as handle:
        writer = csv.writer(handle)
        writer.writerow(["stamp_ns", "cx", "cy", "cz", "sx", "sy", "sz", "yaw"])
        writer.writerows(lidar_rows)
    return camera_csv, lidar_csv


def run_calib(*args: str) -> tuple[int, str, str]:
    result = subprocess.run(
        [sys.executable, "-m", "calibrefine_cli.cli.app", *args], capture_output=True, text=True
    )
    return result.returncode, result.stdout, result.stderr


def calibrate(bag: Path, work: Path, boxes: tuple[Path, Path] | None) -> dict[str, Any]:
    """Run the stages one by one; the refine summary, or the refusal / error line."""
    steps: list[list[str]] = [["extract", str(bag), "--work", str(work), "-q"]]
    detect = ["detect", "--work", str(work), "-q"]
    if boxes is not None:
        detect += ["--camera-detections", str(boxes[0]), "--lidar-detections", str(boxes[1])]
    steps += [detect, ["match", "--work", str(work), "-q"], ["coarse", "--work", str(work)]]
    steps.append(["refine", "--work", str(work), "--json", "-q"])
    for step in steps:
        code, stdout, stderr = run_calib(*step)
        if code != 0:
            lines = [line for line in stderr.strip().splitlines() if line.strip()]
            return {"exit": code, "stage": step[0], "message": lines[-1] if lines else ""}
    summary: dict[str, Any] = json.loads(stdout)
    summary["exit"] = 0
    return summary


def truth_aed(work: Path, H: np.ndarray) -> tuple[float, float]:
    """(AED of H, AED of the floor) on the bag's true pairs, pixels."""
    from calibrefine_cli.truth.evaluate import truth_errors

    truth = truth_errors(work, {"result": H})
    assert truth is not None, "the benchmark bags carry simulator truth"
    return truth["result"]["aed_px"], truth["floor"]["aed_px"]


def describe(work: Path, summary: dict[str, Any]) -> dict[str, Any]:
    row: dict[str, Any] = {"exit": summary["exit"]}
    if summary["exit"] != 0:
        row["message"] = f"{summary['stage']}: {summary['message']}"
        return row
    aed, floor = truth_aed(work, np.array(summary["H"]))
    row.update(
        aed=aed,
        floor=floor,
        ratio=aed / floor,
        reported_aed=summary.get("aed_px"),
        confidence=(summary.get("evidence") or {}).get("confidence"),
    )
    return row


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--seeds", type=int, nargs="+", default=[601, 602, 603, 604, 605])
    parser.add_argument("--bags", type=Path, default=None, help="Folder to cache the simulated bags in.")
    parser.add_argument("--labelled", type=int, nargs="+", default=[32, 16, 8])
    parser.add_argument("--noise", choices=["clean", "noisy", "both"], default="both")
    parser.add_argument(
        "--auto", action="store_true", help="Also the automatic detectors (32 and 100 sweeps)."
    )
    args = parser.parse_args()
    noises = [False, True] if args.noise == "both" else [args.noise == "noisy"]
    rows: list[tuple[str, dict[str, Any]]] = []
    with tempfile.TemporaryDirectory() as temporary:
        bags = args.bags or Path(temporary)
        bags.mkdir(parents=True, exist_ok=True)
        for seed in args.seeds:
            bag = site_bag(bags, seed, 32)
            objects = bag.parent / f"{bag.name}.objects.parquet"
            for labelled in args.labelled:
                for noisy in noises:
                    name = f"seed {seed}, {labelled:2d} of 32 labelled, {'noisy' if noisy else 'clean'}"
                    folder = Path(temporary) / f"s{seed}_l{labelled}_{int(noisy)}"
                    folder.mkdir()
                    boxes = write_truth_boxes(objects, folder, STRIDES[labelled], noisy, seed)
                    work = folder / "work"
                    rows.append((name, describe(work, calibrate(bag, work, boxes))))
                    print(format_row(*rows[-1]), flush=True)
            if args.auto:
                for frames in (32, 100):
                    auto_bag = site_bag(bags, seed, frames)
                    work = Path(temporary) / f"s{seed}_auto{frames}"
                    rows.append(
                        (
                            f"seed {seed}, automatic detectors, {frames} sweeps",
                            describe(work, calibrate(auto_bag, work, None)),
                        )
                    )
                    print(format_row(*rows[-1]), flush=True)
    print_summary(rows)


def format_row(name: str, row: dict[str, Any]) -> str:
    if row["exit"] != 0:
        return f"{name}: refused/failed (exit {row['exit']}) {row['message']}"
    confidence = row.get("confidence")
    confidence_text = f"{confidence:.2f}" if isinstance(confidence, float) else "-"
    flag = "  CONFIDENTLY WRONG" if row["ratio"] > 2 else ""
    return (
        f"{name}: truth-pair AED {row['aed']:.2f} px, floor {row['floor']:.2f} px, ratio {row['ratio']:.2f}, "
        f"reported AED {row['reported_aed']:.2f} px, confidence {confidence_text}{flag}"
    )


def print_summary(rows: list[tuple[str, dict[str, Any]]]) -> None:
    answered = [row for _, row in rows if row["exit"] == 0]
    wrong = [row for row in answered if row["ratio"] > 2]
    close = [row for row in answered if row["ratio"] <= 1.5]
    refused = [row for _, row in rows if row["exit"] != 0]
    print(
        f"\n{len(rows)} runs: {len(close)} within 1.5x of the floor, {len(answered) - len(close) - len(wrong)} "
        f"between 1.5x and 2x, {len(wrong)} confidently wrong (> 2x, reported as a calibration), {len(refused)} refused"
    )


if __name__ == "__main__":
    main()
