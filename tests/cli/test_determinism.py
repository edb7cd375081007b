"""Same input, options and seed give the same calibration, bit for bit, under any load and thread count."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

from tests.conftest import RefinedSite

BUSY = "import time\nend = time.time() + 600\nwhile time.time() < end: pass\n"


def calibrate(bag: Path, work: Path, environment: dict[str, str]) -> list[list[float]]:
    result = subprocess.run(
        [
            sys.executable,
            "-m",
            "calibrefine_cli.cli.app",
            "refine",
            str(bag),
            "--work",
            str(work),
            "--json",
            "-q",
        ],
        capture_output=True,
        text=True,
        timeout=900,
        env={**os.environ, **environment},
    )
    assert result.returncode == 0, result.stderr
    H: list[list[float]] = json.loads(result.stdout)["H"]
    return H


def test_one_bag_twice_under_load_and_other_thread_counts_gives_the_same_H(
    refined_site: RefinedSite, tmp_path: Path
) -> None:
    bag = (
        refined_site.bag
    )  # 80 frames that determine H (the 24-frame small bag is rightly refused: 319 px off)
    quiet = calibrate(bag, tmp_path / "quiet", {})
    hogs = [subprocess.Popen([sys.executable, "-c", BUSY]) for _ in range(2)]  # two busy cores beside the run
    try:
        loaded = calibrate(bag, tmp_path / "loaded", {"OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"})
    finally:
        for hog in hogs:
            hog.kill()
            hog.wait()
    assert loaded == quiet  # floats from JSON: every bit of H
    pairs = [(tmp_path / run / "match" / "pairs.parquet").read_bytes() for run in ("quiet", "loaded")]
    assert pairs[0] == pairs[1]
    coarse = [
        json.loads((tmp_path / run / "coarse" / "calibration.json").read_text())
        for run in ("quiet", "loaded")
    ]
    assert coarse[0]["H_pixel_from_lidar_ground"] == coarse[1]["H_pixel_from_lidar_ground"]
