"""Every artifact path of a work directory, named once.

A work directory holds one folder per stage (`extract/`, `detect/`, `match/`, `coarse/`, `refine/`,
`attention/`) and the report (`report/`); each stage folder holds its artifacts and a `manifest.json`
(`io/artifacts.py`). Code that reads or writes an artifact takes its path from a `WorkDir`, so the layout
lives here and in `docs/artifacts.md` only.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

STAGES = ("extract", "detect", "match", "coarse", "refine", "attention")
BAG_SUFFIXES = (".bag", ".mcap", ".db3")


def default_work_dir(bag: Path) -> Path:
    """`<bag>.calib` beside the bag (its .bag / .mcap / .db3 suffix dropped)."""
    stem = bag.name[: -len(bag.suffix)] if bag.suffix in BAG_SUFFIXES else bag.name
    return bag.parent / f"{stem}.calib"


def bag_path_of(work: Path) -> Path | None:
    """The bag the work directory's extract stage read (its manifest's `bag_path`), or None."""
    from calibrefine_cli.io.artifacts import load_manifest

    manifest = load_manifest(work / "extract")
    if manifest is None or "bag_path" not in manifest:
        return None
    return Path(manifest["bag_path"])


@dataclass(frozen=True)
class WorkDir:
    """The artifact paths under `root`."""

    root: Path

    def stage(self, name: str) -> Path:
        """The folder of stage `name` (one of STAGES, or "report")."""
        return self.root / name

    def manifest(self, stage: str) -> Path:
        return self.root / stage / "manifest.json"

    def calibration(self, stage: str) -> Path:
        """calibration.json of a calibrating stage (coarse, refine, attention)."""
        return self.root / stage / "calibration.json"

    # extract
    @property
    def extract(self) -> Path:
        return self.root / "extract"

    @property
    def frames(self) -> Path:
        return self.root / "extract" / "frames.parquet"

    @property
    def camera_info(self) -> Path:
        return self.root / "extract" / "camera_info.json"

    # detect
    @property
    def detect(self) -> Path:
        return self.root / "detect"

    @property
    def camera_table(self) -> Path:
        return self.root / "detect" / "camera.parquet"

    @property
    def lidar_table(self) -> Path:
        return self.root / "detect" / "lidar.parquet"

    @property
    def camera_motion(self) -> Path:
        return self.root / "detect" / "camera_motion.parquet"

    @property
    def crops(self) -> Path:
        return self.root / "detect" / "crops.npy"

    @property
    def points(self) -> Path:
        return self.root / "detect" / "points.npy"

    @property
    def ground(self) -> Path:
        return self.root / "detect" / "ground.json"

    # match
    @property
    def match(self) -> Path:
        return self.root / "match"

    @property
    def matched_pairs(self) -> Path:
        return self.root / "match" / "pairs.parquet"

    @property
    def hypotheses(self) -> Path:
        return self.root / "match" / "hypotheses.npz"

    @property
    def model(self) -> Path:
        return self.root / "match" / "model.pt"

    @property
    def extrinsic_cache(self) -> Path:
        """The 6-DoF extrinsic the last report found, with the key of what it depends on (`report/exports.py`)."""
        return self.root / "extrinsic_cache.json"

    @property
    def site_model_fallback(self) -> Path:
        """Why a site model (`--model`) was set aside for this bag, and for which model and detections."""
        return self.root / "site_model_fallback.json"

    # coarse
    @property
    def coarse_residuals(self) -> Path:
        return self.root / "coarse" / "residuals.parquet"

    # refine
    @property
    def refine(self) -> Path:
        return self.root / "refine"

    @property
    def refined_pairs(self) -> Path:
        return self.root / "refine" / "pairs.parquet"

    @property
    def monitor(self) -> Path:
        return self.root / "refine" / "monitor.parquet"

    @property
    def evolution(self) -> Path:
        return self.root / "refine" / "evolution.parquet"

    # report
    @property
    def report(self) -> Path:
        return self.root / "report"

    @property
    def report_html(self) -> Path:
        return self.root / "report" / "report.html"
