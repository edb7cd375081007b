"""The saved calibration: JSON and YAML whose keys state the direction of the mapping and the frames."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from calibrefine_cli import __version__
from calibrefine_cli.errors import CalibError, DegenerateError
from calibrefine_cli.io.artifacts import atomic_open, write_json

DIRECTION = (
    "H_pixel_from_lidar_ground maps LiDAR-frame ground-plane points (x, y, 1) [m] to image pixels (u, v, 1)"
)


def calibration_document(
    H: np.ndarray,
    stage: str,
    image_size: tuple[int, int],
    metrics: dict[str, Any],
    extra: dict[str, Any] | None = None,
) -> dict[str, Any]:
    H = np.asarray(H, float)
    try:
        calibration_matrix({"H_pixel_from_lidar_ground": H}, Path(stage))
    except CalibError as error:
        raise DegenerateError(
            f"the {stage} fit is not a finite, invertible homography; the correspondences do not determine one "
            "(record more frames or more moving objects)"
        ) from error
    H = H / abs(float(H[2, 2]))  # keeps the orientation: in-view points have w > 0
    document = {
        "calibrefine_version": __version__,
        "stage": stage,
        "direction": DIRECTION,
        "source_frame": "lidar (x, y on the ground plane, metres; z dropped)",
        "target_frame": "camera image (u right, v down, pixels; raw, undistorted not required)",
        "H_pixel_from_lidar_ground": H.tolist(),
        "H_lidar_ground_from_pixel": (np.linalg.inv(H) / abs(np.linalg.inv(H)[2, 2])).tolist(),
        "image_width": int(image_size[0]),
        "image_height": int(image_size[1]),
        "metrics": metrics,
    }
    if extra:
        document.update(extra)
    return document


def write_calibration(directory: Path, document: dict[str, Any]) -> tuple[Path, Path]:
    """Write calibration.json and calibration.yaml atomically; returns both paths."""
    import json

    import yaml

    from calibrefine_cli.io.artifacts import json_text

    json_path = directory / "calibration.json"
    yaml_path = directory / "calibration.yaml"
    try:
        calibration_matrix(document, json_path)
    except CalibError as error:
        raise DegenerateError(
            f"the {document.get('stage', 'calibration')} fit is not a finite, invertible homography; the "
            "correspondences do not determine one (record more frames or more moving objects)"
        ) from error
    write_json(json_path, document)
    plain = json.loads(json_text(document))
    with atomic_open(yaml_path, "w") as stream:
        stream.write(f"# {DIRECTION}\n")
        yaml.safe_dump(plain, stream, sort_keys=False, default_flow_style=None)
    return json_path, yaml_path


def calibration_matrix(document: dict[str, Any], path: Path) -> np.ndarray:
    """H (3, 3) float64 of a calibration document, checked: present, 3 x 3, finite and invertible."""
    from calibrefine_cli.errors import ArtifactError

    value = document.get("H_pixel_from_lidar_ground")
    try:
        H = np.asarray(value, float)
    except (TypeError, ValueError):
        H = np.zeros(0)
    if H.shape != (3, 3) or not np.isfinite(H).all() or abs(np.linalg.det(H)) < 1e-300 or H[2, 2] == 0:
        reason = (
            "has no 'H_pixel_from_lidar_ground'" if value is None else "holds no finite, invertible 3 x 3 H"
        )
        raise ArtifactError(f"{path}: {reason}; rerun the stage that wrote it with --force")
    return H


def read_calibration(path: Path) -> tuple[np.ndarray, dict[str, Any]]:
    """(H (3, 3), the whole document) of a saved calibration.json, checked (`calibration_matrix`)."""
    from calibrefine_cli.io.artifacts import read_json

    document = read_json(path)
    return calibration_matrix(document, path), document


# the keys every calibration document has (`calibration_document`); the rest is the stage's extra
_DOCUMENT_KEYS = (
    "calibrefine_version",
    "stage",
    "direction",
    "source_frame",
    "target_frame",
    "H_pixel_from_lidar_ground",
    "H_lidar_ground_from_pixel",
    "image_width",
    "image_height",
    "metrics",
)


@dataclass(frozen=True)
class Calibration:
    """A stage's calibration with its paired save (calibration.json + .yaml) and load."""

    H: np.ndarray  # (3, 3) pixels from LiDAR ground (x, y, 1), m
    stage: str  # coarse, iterative or attention
    image_size: tuple[int, int]  # (width, height) pixels
    metrics: dict[str, Any]
    extra: dict[str, Any] = field(default_factory=dict)  # e.g. truth, coarse_metrics

    def document(self) -> dict[str, Any]:
        return calibration_document(self.H, self.stage, self.image_size, self.metrics, self.extra)

    def save(self, directory: Path) -> tuple[Path, Path]:
        """calibration.json and calibration.yaml in `directory`, atomically (`write_calibration`)."""
        return write_calibration(directory, self.document())

    @classmethod
    def load(cls, path: Path) -> Calibration:
        """A saved calibration.json, checked (`calibration_matrix`)."""
        H, document = read_calibration(path)
        return cls(
            H,
            str(document.get("stage", "")),
            (int(document.get("image_width", 0)), int(document.get("image_height", 0))),
            dict(document.get("metrics", {})),
            {k: v for k, v in document.items() if k not in _DOCUMENT_KEYS},
        )

    @property
    def truth(self) -> dict[str, Any] | None:
        """The truth-pair errors a simulated bag's stage stored, or None."""
        value = self.extra.get("truth")
        return value if isinstance(value, dict) else None
