"""The saved calibration: `Calibration.save` and `load` are a pair."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import yaml

from calibrefine_cli.errors import ArtifactError, DegenerateError
from calibrefine_cli.refine.files import Calibration


def test_a_calibration_reads_back_as_it_was_saved(tmp_path: Path) -> None:
    H = np.array([[2.0, 0.1, 300.0], [0.05, -1.5, 400.0], [0.0001, 0.002, 2.0]])
    saved = Calibration(H, "coarse", (640, 360), {"aed_px": 4.5, "pairs": 12}, {"truth": {"pairs": 3}})
    json_path, yaml_path = saved.save(tmp_path)
    loaded = Calibration.load(json_path)
    np.testing.assert_allclose(loaded.H, H / 2.0)  # stored with H[2, 2] = 1
    assert (loaded.stage, loaded.image_size, loaded.metrics) == ("coarse", (640, 360), saved.metrics)
    assert loaded.extra == {"truth": {"pairs": 3}} and loaded.truth == {"pairs": 3}
    document = yaml.safe_load(yaml_path.read_text())
    product = np.array(document["H_lidar_ground_from_pixel"]) @ np.array(
        document["H_pixel_from_lidar_ground"]
    )
    np.testing.assert_allclose(product / product[2, 2], np.eye(3), atol=1e-9)  # the inverse, up to scale


def test_a_singular_matrix_is_not_saved_and_a_broken_file_not_loaded(tmp_path: Path) -> None:
    with pytest.raises(DegenerateError):
        Calibration(np.array([[1.0, 2.0, 0.0], [2.0, 4.0, 0.0], [0.0, 0.0, 1.0]]), "coarse", (8, 8), {}).save(
            tmp_path
        )
    assert not (tmp_path / "calibration.json").exists()
    (tmp_path / "calibration.json").write_text('{"stage": "coarse"}')
    with pytest.raises(ArtifactError, match="has no 'H_pixel_from_lidar_ground'"):
        Calibration.load(tmp_path / "calibration.json")
