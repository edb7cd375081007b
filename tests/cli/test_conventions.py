"""CLI conventions every command shares: -q silences the summary lines, --help shows each option's config key
and default, `calib config dump --describe` documents every parameter, and an empty scene is a clear error."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import yaml

from calibrefine_cli.config import Config, descriptions, to_dict
from calibrefine_cli.sim.simulate import SimConfig, simulate
from tests.conftest import RefinedSite, run_calib


def _calib_wide(*args: str) -> subprocess.CompletedProcess[str]:
    """`calib ARGS` with a console wide enough that no help line wraps."""
    return subprocess.run(
        [sys.executable, "-m", "calibrefine_cli.cli.app", *args],
        capture_output=True,
        text=True,
        timeout=120,
        env={**os.environ, "COLUMNS": "250"},
    )


def test_help_shows_each_option_config_key_and_default() -> None:
    coarse = _calib_wide("coarse", "--help").stdout
    assert "(config coarse.ransac_threshold_px, default 25.0)" in coarse
    assert "(config coarse.block_px, default 80)" in coarse
    match = _calib_wide("match", "--help").stdout
    # --threshold names a different parameter in `calib match` than in `calib coarse`
    assert "(config match.threshold, default None)" in match
    refine = _calib_wide("refine", "--help").stdout
    assert "(config extract.max_dt_s, default 0.05)" in refine
    assert "(config refine.gate_px, default 40.0)" in refine


def test_config_dump_describe_documents_every_parameter_and_reads_back(tmp_path: Path) -> None:
    described = descriptions()
    keys = {f"{section}.{key}" for section, values in to_dict(Config()).items() for key in values}
    assert set(described) == keys
    assert all(text.strip() for text in described.values()), [k for k, v in described.items() if not v]
    assert described["refine.gate_px"].startswith("pixels")
    result = _calib_wide("config", "dump", "--describe")
    assert result.returncode == 0, result.stderr
    assert "  # pixels: greedy-match distance gate\n  gate_px: 40.0\n" in result.stdout
    path = tmp_path / "described.yaml"
    path.write_text(result.stdout)
    assert yaml.safe_load(result.stdout) == to_dict(Config())
    again = run_calib("--config", str(path), "config", "dump")
    assert again.returncode == 0, again.stderr
    assert yaml.safe_load(again.stdout) == to_dict(Config())


def test_quiet_silences_the_summary_lines(refined_site: RefinedSite, tmp_path: Path) -> None:
    work = tmp_path / "copy.calib"
    shutil.copytree(refined_site.work, work)
    loud = run_calib("coarse", "-w", str(work), "--force")
    assert loud.returncode == 0, loud.stderr
    assert "coarse H: AED" in loud.stderr
    quiet = run_calib("coarse", "-w", str(work), "--force", "-q")
    assert quiet.returncode == 0, quiet.stderr
    assert quiet.stderr == ""


def test_a_scene_without_objects_exits_2_saying_nothing_was_detected(tmp_path: Path) -> None:
    bag = tmp_path / "empty"
    simulate(
        SimConfig(seed=3, frames=24, width=640, height=360, channels=16, azimuth_steps=720, objects=0), bag
    )
    result = run_calib("refine", str(bag), "-q")
    assert result.returncode == 2
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and "no objects detected in one of the sensors" in lines[0]
    # which sensor saw nothing, over how many frames, and what the automatic detectors need
    assert "none in 24 frames" in lines[0] and "camera" in lines[0], lines[0]
    assert "may need box files (calib detect --camera-detections FILE" in lines[0], lines[0]
    assert not (tmp_path / "empty.calib" / "match" / "manifest.json").exists()


def test_the_configuration_block_of_a_run_is_a_config_file(refined_site: RefinedSite, tmp_path: Path) -> None:
    from calibrefine_cli.report.collect import run_configuration

    block = run_configuration(refined_site.work)
    assert set(block) == {"extract", "camera", "lidar", "match", "coarse", "refine", "attention"}
    path = tmp_path / "run.yaml"
    path.write_text(yaml.safe_dump(block))
    result = run_calib("--config", str(path), "config", "dump")
    assert result.returncode == 0, result.stderr
    effective = yaml.safe_load(result.stdout)
    assert all(effective[section] == values for section, values in block.items())
    assert effective["attention"]["enabled"] is True  # the fixture ran --attention; the default is off


def test_a_command_given_a_bag_works_in_the_bag_calib_folder_beside_it(tmp_path: Path) -> None:
    bag = tmp_path / "site"
    simulate(
        SimConfig(seed=4, frames=4, width=320, height=180, channels=8, azimuth_steps=360, objects=4), bag
    )
    result = run_calib("extract", str(bag), "-q")
    assert result.returncode == 0, result.stderr
    assert (tmp_path / "site.calib" / "extract" / "manifest.json").is_file()
