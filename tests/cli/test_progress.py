"""Progress on stderr when it is a pipe or a file: plain periodic lines, never rich bars, never wrapped."""

from __future__ import annotations

import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

from calibrefine_cli.cli.common import PlainProgress


class FakeClock:
    def __init__(self) -> None:
        self.now = 100.0

    def __call__(self) -> float:
        return self.now


def test_plain_progress_prints_at_most_every_interval_and_on_completion(
    capsys: pytest.CaptureFixture[str],
) -> None:
    clock = FakeClock()
    with PlainProgress(every_s=5.0, clock=clock) as plain:
        update = plain("detect")
        for done in range(1, 11):  # 10 frames, one per second
            clock.now += 1.0
            update(done, 10)
    lines = capsys.readouterr().err.splitlines()
    # one line at 5 s (5 frames, 1.0/s) and one at completion (10 frames after 10 s)
    assert lines == ["detect: 5/10, 1.0/s, 5 s", "detect: 10/10, 1.0/s, 10 s"]


def test_plain_progress_heartbeat_names_a_stage_that_reports_nothing(
    capsys: pytest.CaptureFixture[str],
) -> None:
    import time

    with PlainProgress(every_s=0.05) as plain:
        plain("match")
        time.sleep(0.5)
    lines = capsys.readouterr().err.splitlines()
    assert lines and all(re.fullmatch(r"match: working, \d+ s", line) for line in lines)


def test_piped_stderr_gets_plain_stage_lines_and_no_bar_and_no_wrapping(
    small_bag: Path, tmp_path: Path
) -> None:
    # a narrow console (COLUMNS=40) would break the 70-character pairing line if the console wrapped
    result = subprocess.run(
        [
            sys.executable,
            "-m",
            "calibrefine_cli.cli.app",
            "extract",
            str(small_bag),
            "-w",
            str(tmp_path / "w"),
        ],
        capture_output=True,
        text=True,
        timeout=300,
        env={**os.environ, "COLUMNS": "40"},
    )
    assert result.returncode == 0, result.stderr
    lines = result.stderr.splitlines()
    assert any(re.fullmatch(r"extract: 24/24, [\d.]+/s, \d+ s", line) for line in lines), lines
    assert "\x1b[" not in result.stderr  # no cursor movement or colour codes in a log
    pairing = [line for line in lines if line.startswith("pairs ")]
    assert len(pairing) == 1 and pairing[0].endswith(" ms") and len(pairing[0]) > 40, lines
