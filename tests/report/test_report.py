"""`calib report`: every section, gates, JUnit, exports and the 6-DoF extrinsic."""

from __future__ import annotations

import json
import subprocess
from pathlib import Path
from xml.etree import ElementTree

import numpy as np
import pytest

from calibrefine_cli.errors import InputError
from calibrefine_cli.report.extrinsic import camera_info_from_yaml, extrinsic_from_homography
from calibrefine_cli.sim.simulate import SimConfig, ground_homography
from tests.conftest import RefinedSite, run_calib


def calib(*args: str) -> subprocess.CompletedProcess[str]:
    return run_calib(*args)


@pytest.fixture(scope="module")
def finished_run(refined_site: RefinedSite) -> Path:
    return refined_site.work


def test_report_has_every_section_and_exports(finished_run: Path, tmp_path: Path) -> None:
    out = tmp_path / "report"
    result = calib("report", "--work", str(finished_run), "--out", str(out), "--json")
    assert result.returncode == 0, result.stderr
    metrics = json.loads(result.stdout)
    html = (out / "report.html").read_text()
    for section in (
        "Stages",
        "Evidence",
        "Against ground truth",
        "Overlays",
        "Trajectory image",
        "Whole cloud with K and the extrinsic",
        "Per-frame error",
        "Bird's-eye view of the pairs",
        "Error distributions",
        "Iterative refinement evolution",
        "Decalibration monitor",
        "Matcher",
        "Timing profile",
        "Exports",
        "Configuration",
    ):
        assert f"<h2>{section}" in html, section
    assert html.count("data:image/png;base64,") >= 6 and 'src="http' not in html  # self-contained
    assert [s["stage"] for s in metrics["stages"]] == ["Coarse", "Iterative", "Attention"]
    assert json.loads((out / "metrics.json").read_text())["aed_px"] == pytest.approx(metrics["aed_px"])
    H = np.load(out / "H_pixel_from_lidar_ground.npy")
    np.testing.assert_allclose(H, metrics["H_pixel_from_lidar_ground"])
    extrinsic = json.loads((out / "extrinsic.json").read_text())
    assert np.asarray(extrinsic["T_camera_lidar"]).shape == (4, 4)
    assert "static_transform_publisher" in (out / "static_transform_publisher.sh").read_text()
    ElementTree.fromstring((out / "urdf_joint.xml").read_text().split("-->", 1)[1])
    assert "Final stage" in (out / "summary.md").read_text()
    # the simulated clocks agree: the offset is measured, and no warning is given
    assert metrics["clock_offset"] is not None and not metrics["clock_offset"]["significant"]
    assert "image stamps look" not in html
    from calibrefine_cli.report.render import render_markdown

    late = {
        **metrics["clock_offset"],
        "offset_s": -0.07,
        "suggested_time_offset_s": -0.07,
        "significant": True,
        "confirmed": True,
    }
    assert "rerun with --time-offset -0.07." in render_markdown({**metrics, "clock_offset": late}, {})


def test_gates_exit_1_when_exceeded_and_0_otherwise(finished_run: Path, tmp_path: Path) -> None:
    metrics = json.loads(
        calib(
            "report", "--work", str(finished_run), "--out", str(tmp_path / "r"), "--no-figures", "--json"
        ).stdout
    )
    junit = tmp_path / "gates.xml"
    failing = calib(
        "report",
        "--work",
        str(finished_run),
        "--out",
        str(tmp_path / "r"),
        "--no-figures",
        "--max-aed",
        f"{metrics['aed_px'] * 0.5:.4f}",
        "--junit",
        str(junit),
    )
    assert failing.returncode == 1
    assert "aed_px" in failing.stderr and "Traceback" not in failing.stderr
    suites = ElementTree.parse(junit).getroot()
    cases = suites.findall("testsuite/testcase")
    assert [c.get("name") for c in cases] == ["aed_px", "rmse_px", "confidence", "pairs", "coverage"]
    assert cases[0].find("failure") is not None and cases[1].find("failure") is None
    passing = calib(
        "report",
        "--work",
        str(finished_run),
        "--out",
        str(tmp_path / "r"),
        "--no-figures",
        "--max-aed",
        f"{metrics['aed_px'] * 1.5:.4f}",
        "--max-rmse",
        f"{metrics['rmse_px'] * 1.5:.4f}",
    )
    assert passing.returncode == 0, passing.stderr


def test_min_confidence_gate_fails_below_and_passes_at_the_runs_confidence(
    finished_run: Path, tmp_path: Path
) -> None:
    out = str(tmp_path / "r")
    metrics = json.loads(
        calib("report", "--work", str(finished_run), "--out", out, "--no-figures", "--json").stdout
    )
    confidence = metrics["confidence"]
    assert 0.0 <= confidence <= 1.0 and metrics["evidence"]["confidence"] == confidence
    assert (
        json.loads((tmp_path / "r" / "metrics.json").read_text())["evidence"]["weakest"]
        in metrics["evidence"]["terms"]
    )
    common = ("report", "--work", str(finished_run), "--out", out, "--no-figures", "--force")
    passing = calib(*common, "--min-confidence", f"{max(0.0, confidence - 1e-4):.6f}")
    assert passing.returncode == 0, passing.stderr
    if confidence < 1.0:
        failing = calib(*common, "--min-confidence", f"{min(1.0, confidence + 1e-3):.6f}")
        assert failing.returncode == 1 and "confidence" in failing.stderr
    for nonsense in ("1.5", "-0.1", "nan"):
        wrong = calib(*common, "--min-confidence", nonsense)
        assert wrong.returncode == 2 and "--min-confidence" in wrong.stderr, wrong.stderr


def test_pairs_and_coverage_gates_use_the_chosen_stages_common_scores(
    finished_run: Path, tmp_path: Path
) -> None:
    out = str(tmp_path / "r")
    metrics = json.loads(
        calib("report", "--work", str(finished_run), "--out", out, "--no-figures", "--json").stdout
    )
    chosen = next(row for row in metrics["stages"] if row["stage"] == metrics["stage"])
    assert (
        metrics["pairs"] == chosen["matched_boxes"] > 0
        and 0.0 < metrics["coverage"] == chosen["coverage"] <= 1.0
    )
    # never a stage that explains the frames clearly worse than another (within the bootstrap's noise: 2 %)
    assert chosen["score_px"] <= 1.02 * min(row["score_px"] for row in metrics["stages"])
    common = ("report", "--work", str(finished_run), "--out", out, "--no-figures", "--force")
    assert (
        calib(
            *common, "--min-pairs", str(metrics["pairs"]), "--min-coverage", f"{metrics['coverage']:.6f}"
        ).returncode
        == 0
    )
    failing = calib(*common, "--min-pairs", str(metrics["pairs"] + 1))
    assert failing.returncode == 1 and "pairs" in failing.stderr
    failing = calib(*common, "--min-coverage", f"{min(1.0, metrics['coverage'] + 0.01):.6f}")
    assert failing.returncode == 1 and "coverage" in failing.stderr
    assert calib(*common, "--min-coverage", "1.5").returncode == 2


def test_compare_writes_one_case_per_metric_per_run(finished_run: Path, tmp_path: Path) -> None:
    junit = tmp_path / "compare.xml"
    result = calib(
        "report", "--compare", str(finished_run), str(finished_run), "--junit", str(junit), "--json"
    )
    assert result.returncode == 0, result.stderr
    assert len(json.loads(result.stdout)["runs"]) == 2
    assert len(ElementTree.parse(junit).getroot().findall("testsuite")) == 2


def test_missing_inputs_give_one_line_and_exit_2(tmp_path: Path) -> None:
    for args in (("report", "--work", str(tmp_path / "nowhere")), ("report", "--work", str(tmp_path))):
        result = calib(*args)
        assert result.returncode == 2
        assert "Traceback" not in result.stderr and len(result.stderr.strip().splitlines()) <= 2


def test_foreign_out_folder_needs_force(finished_run: Path, tmp_path: Path) -> None:
    (tmp_path / "mine.txt").write_text("keep me")
    result = calib("report", "--work", str(finished_run), "--out", str(tmp_path), "--no-figures")
    assert result.returncode == 2 and "--force" in result.stderr
    assert (tmp_path / "mine.txt").read_text() == "keep me"


def test_extrinsic_from_simulated_H_and_true_K_matches_truth() -> None:
    config = SimConfig(seed=3)
    rng = np.random.default_rng(0)
    for _ in range(5):
        yaw, pitch = rng.uniform(-np.pi, np.pi), rng.uniform(0.1, 0.5)
        # LiDAR (x forward, y left, z up) -> camera optical (x right, y down, z forward), camera tilted down by pitch
        base = np.array([[0.0, -1.0, 0.0], [0.0, 0.0, -1.0], [1.0, 0.0, 0.0]])
        tilt = np.array(
            [[1.0, 0.0, 0.0], [0.0, np.cos(pitch), np.sin(pitch)], [0.0, -np.sin(pitch), np.cos(pitch)]]
        )
        turn = np.array([[np.cos(yaw), np.sin(yaw), 0.0], [-np.sin(yaw), np.cos(yaw), 0.0], [0.0, 0.0, 1.0]])
        R = tilt @ base @ turn
        T = np.eye(4)
        T[:3, :3] = R
        T[:3, 3] = rng.uniform(-1, 1, 3)
        K = np.array([[config.focal_px, 0, 960.0], [0, config.focal_px, 540.0], [0, 0, 1]])
        plane = (0.01, -0.02, -6.0)
        H = ground_homography(K, T, np.array(plane))
        ahead = np.linalg.inv(R) @ np.array([0.0, 0.0, 1.0])
        in_view = np.array([[ahead[0] * 20 + dx, ahead[1] * 20 + dy] for dx, dy in ((0, 0), (2, 1), (-1, 2))])
        recovered = extrinsic_from_homography(H * 3.7, K, plane, in_view)
        angle = np.degrees(
            np.arccos(np.clip((np.trace(recovered.T_camera_lidar[:3, :3].T @ R) - 1) / 2, -1, 1))
        )
        assert angle < 1e-3  # degrees
        assert np.linalg.norm(recovered.translation - T[:3, 3]) < 1e-3  # metres
        assert recovered.residual < 1e-6


def test_bad_camera_info_is_an_input_error() -> None:
    with pytest.raises(InputError, match="camera_info"):
        camera_info_from_yaml("image_width: 640\n")


def test_a_work_dir_given_as_the_argument_is_reported_as_with_work_and_q_silences_it(
    finished_run: Path, tmp_path: Path
) -> None:
    by_option = calib(
        "report", "--work", str(finished_run), "--out", str(tmp_path / "a"), "--no-figures", "--json"
    )
    by_argument = calib(
        "report", str(finished_run), "--out", str(tmp_path / "b"), "--no-figures", "--json", "-q"
    )
    assert by_option.returncode == 0 and by_argument.returncode == 0, by_argument.stderr
    assert json.loads(by_argument.stdout)["aed_px"] == json.loads(by_option.stdout)["aed_px"]
    assert (tmp_path / "b" / "report.html").is_file()
    assert "report:" in by_option.stderr and by_argument.stderr.strip() == ""  # -q: no summary line
    two = calib("report", str(finished_run), str(finished_run), "--out", str(tmp_path / "c"))
    assert two.returncode == 2 and "--compare" in two.stderr and len(two.stderr.strip().splitlines()) == 1
    assert not (tmp_path / "c").exists()


def test_no_figures_never_replaces_a_report_that_has_figures(
    refined_site: RefinedSite, tmp_path: Path
) -> None:
    out = tmp_path / "report"
    out.mkdir()
    (out / ".calibrefine-report").touch()
    with_figures = "<html><img src='data:image/png;base64,AAAA'></html>"
    (out / "report.html").write_text(with_figures)
    refused = run_calib("report", "-w", str(refined_site.work), "--out", str(out), "--no-figures")
    assert refused.returncode == 2 and "holds a report with figures" in refused.stderr
    assert (out / "report.html").read_text() == with_figures and not (out / "metrics.json").exists()
    forced = run_calib("report", "-w", str(refined_site.work), "--out", str(out), "--no-figures", "--force")
    assert forced.returncode == 0, forced.stderr
    assert "data:image/png" not in (out / "report.html").read_text()


def test_the_report_warns_when_a_later_stage_is_not_the_result() -> None:
    from calibrefine_cli.report.render import stage_warning

    stages = [{"stage": "Coarse"}, {"stage": "Iterative"}]
    assert stage_warning({"stage": "Iterative", "stages": stages}) is None
    warning = stage_warning({"stage": "Coarse", "stages": stages})
    assert (
        warning is not None and "Iterative stage explains the frames worse than the Coarse stage" in warning
    )


def test_the_extrinsic_is_refined_on_the_ground_texture_and_its_uncertainty_covers_its_error(
    finished_run: Path, tmp_path: Path
) -> None:
    from scipy.spatial.transform import Rotation

    from calibrefine_cli.truth.evaluate import locate_truth

    result = calib("report", "--work", str(finished_run), "--out", str(tmp_path / "r"), "--no-figures")
    assert result.returncode == 0, result.stderr
    extrinsic = json.loads((tmp_path / "r" / "extrinsic.json").read_text())
    assert "ground texture" in extrinsic["method"] and extrinsic["texture_correlation"] > 0.5
    T = np.asarray(extrinsic["T_camera_lidar"])
    truth = np.asarray(json.loads(locate_truth(finished_run)[0].read_text())["T_camera_lidar"])
    translation = float(np.linalg.norm(T[:3, 3] - truth[:3, 3]))
    rotation = float(np.degrees(Rotation.from_matrix(T[:3, :3] @ truth[:3, :3].T).magnitude()))
    # this 80-frame capture's extrinsic moves with the CFD's training noise: 0.06 m / 0.21 deg at 0.3.8, 0.10 m /
    # 0.31 deg at 0.3.9 (training in passes of 48 crops, docs/models.md), against a stated 0.22 m / 0.74 deg
    assert translation < 0.15 and rotation < 0.4, (translation, rotation)
    uncertainty = extrinsic["uncertainty"]
    assert uncertainty["translation_m"] >= translation and uncertainty["rotation_deg"] >= rotation
