"""Fixtures: small bags written by the project's own simulator into temporary folders."""

from __future__ import annotations

from pathlib import Path

import pytest

from calibrefine_cli.sim.simulate import SimConfig, simulate

SMALL = {"frames": 24, "width": 640, "height": 360, "channels": 16, "azimuth_steps": 720, "objects": 16, "camera_rate_hz": 15.0}


@pytest.fixture(scope="session")
def small_bag(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("bags") / "small"
    simulate(SimConfig(seed=5, **SMALL), out)
    return out


def make_bag(folder: Path, name: str, **overrides: object) -> Path:
    settings = {**SMALL, "frames": 6, **overrides}
    out = folder / name
    simulate(SimConfig(**settings), out)  # type: ignore[arg-type]
    return out
