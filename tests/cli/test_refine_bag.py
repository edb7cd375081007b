"""`calib refine BAG --json`: every stage, cached, H close to the simulator's truth."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np

from calibrefine_cli.sim.simulate import SimConfig, simulate


def calib(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "calibrefine_cli.cli.app", *args], capture_output=True, text=True, timeout=900)


def test_refine_bag_end_to_end_with_attention_and_cache(tmp_path: Path) -> None:
    bag = tmp_path / "site"
    simulate(SimConfig(seed=21, frames=80, width=640, height=360, channels=16, azimuth_steps=720, objects=18), bag)
    result = calib("refine", str(bag), "--json", "-q", "--attention", "--attention-epochs", "6", "--epochs", "6")
    assert result.returncode == 0, result.stderr
    summary = json.loads(result.stdout)
    H = np.array(summary["H"])
    assert H.shape == (3, 3) and summary["stage"] == "attention"
    assert Path(summary["calibration_file"]).is_file()
    # H against truth: on the true object-center pairs it is within 1.6x of the best homography (the floor)
    truth = summary["truth"]
    assert truth["iterative"]["aed_px"] < 1.6 * truth["floor"]["aed_px"], truth
    assert truth["attention"]["aed_px"] <= 1.01 * truth["iterative"]["aed_px"], truth
    # a second run reuses every stage
    again = calib("refine", str(bag), "--json", "-q", "--attention", "--attention-epochs", "6", "--epochs", "6")
    assert again.returncode == 0, again.stderr
    assert set(json.loads(again.stdout)["skipped"]) == {"extract", "detect", "match", "coarse", "refine", "attention"}


def test_refine_without_bag_or_work_is_a_usage_error(tmp_path: Path) -> None:
    result = calib("refine")
    assert result.returncode == 2
    assert "give a bag" in result.stdout + result.stderr
    assert "Traceback" not in result.stdout + result.stderr
