import subprocess
import sys
from pathlib import Path

import yaml

from tests.conftest import run_calib


def test_config_file_values_reach_the_effective_config(tmp_path: Path) -> None:
    config = tmp_path / "site.yaml"
    config.write_text("lidar:\n  eps_m: 0.9\nrefine:\n  interval_frames: 50\n")
    result = run_calib("--config", str(config), "config", "dump")
    assert result.returncode == 0, result.stderr
    effective = yaml.safe_load(result.stdout)
    assert effective["lidar"]["eps_m"] == 0.9 and effective["refine"]["interval_frames"] == 50
    defaults = yaml.safe_load(run_calib("config", "dump").stdout)
    assert effective["lidar"]["min_points"] == defaults["lidar"]["min_points"]  # untouched keys keep defaults


def test_bad_config_files_exit_2_naming_the_key(tmp_path: Path) -> None:
    cases = {
        "lidar:\n  epsilon: 1.0\n": "lidar.epsilon",
        "lidr:\n  eps_m: 1.0\n": "lidr",
        "lidar:\n  eps_m: wide\n": "lidar.eps_m",
        "lidar: [1, 2\n": "not valid YAML",
    }
    for text, named in cases.items():
        config = tmp_path / "bad.yaml"
        config.write_text(text)
        result = run_calib("--config", str(config), "config", "dump")
        assert result.returncode == 2, (text, result.stderr)
        assert named in result.stderr and "Traceback" not in result.stderr, result.stderr


def test_ctrl_c_exits_130_with_one_line_and_leaves_no_partial_bag(tmp_path: Path) -> None:
    import os
    import signal
    import time

    out = tmp_path / "bag"
    process = subprocess.Popen(
        [sys.executable, "-m", "calibrefine_cli.cli.app", "simulate", "--out", str(out), "--frames", "2000"],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        # a test runner started in the background of a non-interactive shell (`cmd &`) ignores SIGINT, and a
        # child inherits that: Ctrl-C must reach calib as it does in a terminal
        preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL),
    )
    deadline = time.time() + 120
    while not out.exists() and time.time() < deadline:  # the bag is being written: the loop has started
        time.sleep(0.05)
    assert out.exists(), "simulate never started writing"
    time.sleep(0.5)
    process.send_signal(signal.SIGINT)
    _, stderr = process.communicate(timeout=120)
    assert process.returncode == 130, stderr
    assert "interrupted" in stderr and "Traceback" not in stderr
    assert not out.exists() and not os.path.exists(str(out) + ".truth.json")
