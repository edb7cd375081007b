"""Fixtures: small bags written by the project's own simulator into temporary folders."""

from __future__ import annotations

import json
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pytest

from calibrefine_cli.sim.simulate import SimConfig, simulate

SMALL: dict[str, Any] = {
    "frames": 24,
    "width": 640,
    "height": 360,
    "channels": 16,
    "azimuth_steps": 720,
    "objects": 16,
    "camera_rate_hz": 15.0,
}


@pytest.fixture(scope="session")
def small_bag(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("bags") / "small"
    simulate(SimConfig(seed=5, **SMALL), out)
    return out


def make_bag(folder: Path, name: str, **overrides: object) -> Path:
    settings = {**SMALL, "frames": 6, **overrides}
    out = folder / name
    simulate(SimConfig(**settings), out)
    return out


@dataclass(frozen=True)
class RefinedSite:
    bag: Path
    work: Path
    summary: dict[str, Any]


def run_calib(*args: str) -> subprocess.CompletedProcess[str]:
    """`calib ARGS` in a subprocess, as a user runs it."""
    return subprocess.run(
        [sys.executable, "-m", "calibrefine_cli.cli.app", *args], capture_output=True, text=True, timeout=900
    )


REFINE_ARGS = ("--json", "-q", "--attention", "--attention-epochs", "6", "--epochs", "6")


@pytest.fixture(scope="session")
def refined_site(tmp_path_factory: pytest.TempPathFactory) -> RefinedSite:
    """A small simulated site taken through `calib refine BAG --attention` once, shared by the CLI and report tests."""
    bag = tmp_path_factory.mktemp("site") / "site"
    simulate(
        SimConfig(seed=21, frames=80, width=640, height=360, channels=16, azimuth_steps=720, objects=18), bag
    )
    result = run_calib("refine", str(bag), *REFINE_ARGS)
    assert result.returncode == 0, result.stderr
    return RefinedSite(bag, bag.parent / "site.calib", strict_json(result.stdout))


def _reject_constant(token: str) -> None:
    raise ValueError(f"{token} is not standard JSON")


def strict_json(text: str) -> Any:
    """Parse `text` as standard JSON (RFC 8259): NaN and Infinity are errors, as in JavaScript's JSON.parse."""
    return json.loads(text, parse_constant=_reject_constant)
