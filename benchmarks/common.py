"""Shared helpers for the benchmark and accuracy scripts: cached simulated bags of one site."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path
from typing import Any

from calibrefine_cli.sim.simulate import SimConfig, simulate


def site_bag(folder: Path, seed: int, frames: int = 300, **overrides: Any) -> Path:
    """A 1080p / 32-channel bag of the default site (sensor poses fixed; `seed` moves the traffic), cached."""
    name = f"site_s{seed}_f{frames}" + "".join(f"_{k}{v}" for k, v in sorted(overrides.items()))
    bag = folder / name
    if not (bag / "metadata.yaml").exists() and not bag.with_suffix(".bag").exists():
        # whatever is at the path is not a finished bag of the cache (a dangling link, a foreign file): replace it
        simulate(SimConfig(seed=seed, frames=frames, **overrides), bag, force=True)
    return bag


def run_calib(*args: str) -> subprocess.CompletedProcess[str]:
    """Run the CLI as a user would; the caller reads the exit code."""
    return subprocess.run(
        [sys.executable, "-m", "calibrefine_cli.cli.app", *args], capture_output=True, text=True
    )


def calib(*args: str) -> subprocess.CompletedProcess[str]:
    """Run the CLI as a user would; raise with its stderr when it fails."""
    result = run_calib(*args)
    if result.returncode != 0:
        raise SystemExit(f"calib {' '.join(args)} failed ({result.returncode}):\n{result.stderr[-2000:]}")
    return result


# a small site (640 x 360, 16 channels, a 15 Hz camera) and a second camera pose (9 m high, turned 30 degrees,
# tilted 24 degrees down), shared by benchmarks/batch.py and benchmarks/short_capture_fits.py
SMALL = {
    "width": 640,
    "height": 360,
    "channels": 16,
    "azimuth_steps": 720,
    "objects": 16,
    "camera_rate_hz": 15.0,
}
OTHER_POSE = {"camera_height": 9.0, "camera_yaw_deg": 30.0, "camera_pitch_deg": 24.0}
