"""`calib refine A B C --work J`: short captures of one site, each too short alone, calibrate jointly."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np

from calibrefine_cli.geometry.homography import reprojection_errors
from calibrefine_cli.sim.simulate import SimConfig, simulate
from calibrefine_cli.truth.evaluate import locate_truth, truth_pairs
from tests.conftest import SMALL, run_calib, strict_json


def test_three_short_captures_of_one_site_give_one_H_near_truth(small_bag: Path, tmp_path: Path) -> None:
    bags = [small_bag]
    for seed in (6, 7):  # the same site (sensor poses fixed), other traffic
        bags.append(tmp_path / f"capture{seed}")
        simulate(SimConfig(seed=seed, **SMALL), bags[-1])
    alone = run_calib("refine", str(bags[1]), "--work", str(tmp_path / "alone"), "--json", "-q")
    assert alone.returncode == 4 and "do not determine H" in alone.stderr  # 24 frames alone: refused
    assert "--camera-detections" in alone.stderr  # and told what the automatic detectors need
    joint = tmp_path / "site.calib"
    result = run_calib("refine", *map(str, bags), "--work", str(joint), "--json", "-q")
    assert result.returncode == 0, result.stderr
    summary = strict_json(result.stdout)
    assert summary["evidence"]["confidence"] >= 0.25
    xy, uv = [], []
    for bag in bags:
        capture_work = bag.parent / f"{bag.name}.calib"  # each capture's own work dir, reusable on its own
        _, objects = locate_truth(capture_work)
        _, capture_xy, capture_uv = truth_pairs(capture_work, objects, 0)
        xy.append(capture_xy)
        uv.append(capture_uv)
    floor, _ = cv2.findHomography(np.vstack(xy), np.vstack(uv), 0)
    joint_aed = reprojection_errors(np.array(summary["H"]), np.vstack(xy), np.vstack(uv)).mean()
    floor_aed = reprojection_errors(floor, np.vstack(xy), np.vstack(uv)).mean()
    assert joint_aed < 1.5 * floor_aed, (joint_aed, floor_aed)  # measured: 5.61 against 5.17 px
    frames = json.loads((joint / "extract" / "manifest.json").read_text())["counts"]
    assert frames == {"frames": 72, "captures": 3}
    again = run_calib("refine", *map(str, bags), "--work", str(joint), "--json", "-q")
    assert again.returncode == 0, again.stderr
    assert set(strict_json(again.stdout)["skipped"]) >= {"extract", "detect", "match", "coarse", "refine"}
    assert strict_json(again.stdout)["H"] == summary["H"]


def test_several_captures_need_a_joint_work_dir(small_bag: Path) -> None:
    result = run_calib("refine", str(small_bag), str(small_bag), "--json")
    assert result.returncode == 2 and "--work DIR" in result.stderr and "Traceback" not in result.stderr
