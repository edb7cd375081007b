"""`calib refine BAG --json`: every stage, cached, H close to the simulator's truth."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np

from calibrefine_cli.io.artifacts import read_json, read_table
from calibrefine_cli.match.run import select_pairs
from tests.conftest import REFINE_ARGS, RefinedSite, run_calib, strict_json


def test_refine_bag_end_to_end_with_attention(refined_site: RefinedSite) -> None:
    summary = refined_site.summary
    H = np.array(summary["H"])
    # the result is the attention H unless it explains the frames worse with confidence (refine/choice.py)
    assert H.shape == (3, 3) and summary["stage"] in ("attention", "iterative")
    assert set(summary["stage_scores"]) == {"coarse", "refine", "attention"}
    assert Path(summary["calibration_file"]).is_file()
    assert Path(summary["calibration_file"]).parent.name == {"iterative": "refine"}.get(
        summary["stage"], summary["stage"]
    )
    assert summary["skipped"] == []
    # against truth: on the true object-center pairs, within 1.5x of the best homography (the floor)
    truth = summary["truth"]
    assert truth["iterative"]["aed_px"] < 1.5 * truth["floor"]["aed_px"], truth
    assert truth["attention"]["aed_px"] <= 1.01 * truth["iterative"]["aed_px"], truth
    # the pairs table is the greedy selection from the candidates table at the stage's threshold, in the
    # geometric order of its settings
    match = refined_site.work / "match"
    pairs = read_table(match / "pairs.parquet")
    manifest = read_json(match / "manifest.json")
    again = select_pairs(
        read_table(match / "candidates.parquet"),
        manifest["counts"]["threshold"],
        manifest["params"]["geometry_weight"],
        manifest["counts"]["geometry_unit_px"],
    )
    for column in ("frame", "camera_row", "lidar_row", "score"):
        assert np.array_equal(pairs[column], again[column]), column


def test_the_summary_says_its_aed_is_in_sample_and_on_which_pairs(refined_site: RefinedSite) -> None:
    from calibrefine_cli.report.render import refine_summary

    summary = refined_site.summary
    chosen = Path(summary["calibration_file"]).parent.name
    metrics = read_json(refined_site.work / chosen / "calibration.json")["metrics"]
    assert summary["aed_pairs"] == metrics.get("inliers", metrics["pairs"]) > 0
    if chosen == "refine":  # the refine stage's AED is the mean error of its own pairs table
        errors = read_table(refined_site.work / "refine" / "pairs.parquet")["error_px"]
        assert len(errors) == summary["aed_pairs"]
        assert abs(float(np.mean(errors)) - summary["aed_px"]) < 1e-6
    line = refine_summary(summary)[0][0]
    assert f"over the {summary['aed_pairs']} matched pairs it was estimated from (in-sample" in line, line
    assert f"confidence {summary['evidence']['confidence']:.2f}" in line, line


def test_every_json_the_run_wrote_is_standard_json(refined_site: RefinedSite) -> None:
    # label-free training has no class labels, so the match manifest's class accuracies are undefined: null
    written = sorted(refined_site.work.rglob("*.json"))
    assert len(written) >= 6
    for path in written:
        strict_json(path.read_text())
    validation = read_json(refined_site.work / "match" / "manifest.json")["counts"]["training"]["validation"]
    assert validation["image_class_accuracy"] is None
    assert 0.0 <= validation["binary_accuracy"] <= 1.0


def test_second_run_reuses_every_stage_and_a_changed_option_reruns_downstream(
    refined_site: RefinedSite, tmp_path: Path
) -> None:
    again = run_calib("refine", str(refined_site.bag), *REFINE_ARGS)
    assert again.returncode == 0, again.stderr
    assert set(strict_json(again.stdout)["skipped"]) == {
        "extract",
        "detect",
        "match",
        "coarse",
        "refine",
        "attention",
    }
    work = tmp_path / "work"
    shutil.copytree(refined_site.work, work)
    changed = run_calib(
        "refine",
        str(refined_site.bag),
        "--work",
        str(work),
        "--json",
        "-q",
        "--epochs",
        "6",
        "--interval",
        "40",
    )
    assert changed.returncode == 0, changed.stderr
    assert set(json.loads(changed.stdout)["skipped"]) == {"extract", "detect", "match", "coarse"}


def test_refine_without_bag_or_work_is_a_usage_error() -> None:
    result = run_calib("refine")
    assert result.returncode == 2
    assert "give a bag" in result.stdout + result.stderr
    assert "Traceback" not in result.stdout + result.stderr


def test_a_site_model_that_does_not_fit_the_bag_is_set_aside_for_label_free(
    refined_site: RefinedSite, tmp_path: Path
) -> None:
    """The site's matcher on a bag whose camera turned 15 degrees (its reference homography no longer holds):
    the run says so, calibrates the bag label-free within 1.5x of the floor, and a rerun goes straight there."""
    from calibrefine_cli.sim.simulate import SimConfig, simulate

    bag = tmp_path / "moved"
    simulate(
        SimConfig(
            seed=22,
            frames=80,
            width=640,
            height=360,
            channels=16,
            azimuth_steps=720,
            objects=18,
            camera_yaw_deg=60.0,
        ),
        bag,
    )
    model = str(refined_site.work / "match" / "model.pt")
    result = run_calib("refine", str(bag), "--model", model, "--json", "-q", "--epochs", "6")
    assert result.returncode == 0, result.stderr
    assert f"the site model {model} does not fit this bag" in result.stderr
    summary = strict_json(result.stdout)
    assert summary["site_model"]["used"] is False and summary["site_model"]["reason"]
    manifest = read_json(bag.parent / "moved.calib" / "match" / "manifest.json")
    assert manifest["params"]["model"] is None and manifest["counts"]["source"] == "label-free bootstrap"
    truth = summary["truth"]
    assert truth["iterative"]["aed_px"] < 1.5 * truth["floor"]["aed_px"], truth
    again = run_calib("refine", str(bag), "--model", model, "--json", "-q", "--epochs", "6")
    assert again.returncode == 0 and "does not fit this bag" in again.stderr
    assert strict_json(again.stdout)["skipped"] == ["extract", "detect", "match", "coarse", "refine"]
