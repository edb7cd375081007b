"""Table helpers shared by the stages."""

from __future__ import annotations

import stat
import subprocess
import sys
from pathlib import Path

import numpy as np

from calibrefine_cli.io.artifacts import rows_by_frame


def test_rows_by_frame_keeps_each_frames_rows_in_table_order_and_gives_empty_frames_none() -> None:
    groups = rows_by_frame(np.array([2, 0, 2, 1, 0]), 4)
    assert [g.tolist() for g in groups] == [[1, 4], [3], [0, 2], []]
    assert [len(g) for g in rows_by_frame(np.zeros(0, np.int64), 3)] == [0, 0, 0]


def test_artifacts_get_the_umask_mode_and_scripts_are_executable(tmp_path: Path) -> None:
    # in a child process with its own umask (the test process's umask stays as it is)
    code = (
        "import os, sys; os.umask(0o027); from pathlib import Path;"
        "from calibrefine_cli.io.artifacts import atomic_open, write_json;"
        "out = Path(sys.argv[1]); write_json(out / 'a.json', {'x': 1});"
        "stream = atomic_open(out / 'run.sh', 'w', executable=True); s = stream.__enter__(); s.write('#!/bin/sh\\n');"
        "stream.__exit__(None, None, None)"
    )
    subprocess.run([sys.executable, "-c", code, str(tmp_path)], check=True)
    assert stat.S_IMODE((tmp_path / "a.json").stat().st_mode) == 0o640  # not mkstemp's 0600
    assert stat.S_IMODE((tmp_path / "run.sh").stat().st_mode) == 0o750
