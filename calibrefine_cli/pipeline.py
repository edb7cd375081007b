"""Stage orchestration with DVC-style caching over a work directory.

Each `run_*` function checks the stage's manifest against its parameters and its inputs'
fingerprints (the bag's content fingerprint, or the upstream stage's run id), skips an up-to-date
stage, and otherwise reruns it; a rerun changes its run id, so every downstream stage reruns too.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from calibrefine_cli.config import Config, to_dict
from calibrefine_cli.errors import ArtifactError
from calibrefine_cli.io.artifacts import begin_stage, file_fingerprint, load_manifest, stage_is_current, stage_run_id

ProgressFactory = Callable[[str], Callable[[int, int], None] | None]


def _no_progress(_: str) -> None:
    return None


@dataclass(frozen=True)
class StageResult:
    stage: str
    skipped: bool
    manifest: dict[str, Any]


def _finished(stage_dir: Path, stage: str, skipped: bool) -> StageResult:
    manifest = load_manifest(stage_dir)
    if manifest is None:
        raise ArtifactError(f"{stage_dir}: stage {stage} wrote no manifest")
    return StageResult(stage, skipped, manifest)


def run_extract(
    bag: Path, work: Path, config: Config, force: bool = False, progress: ProgressFactory = _no_progress
) -> StageResult:
    from calibrefine_cli.io.bag import check_bag_path
    from calibrefine_cli.io.extract import extract_bag

    check_bag_path(bag)
    stage_dir = work / "extract"
    params = to_dict(config.extract)
    inputs = {"bag": file_fingerprint(bag)}
    if not force and stage_is_current(stage_dir, params, inputs):
        return _finished(stage_dir, "extract", True)
    previous = load_manifest(stage_dir)
    if previous is not None and not force and previous.get("inputs", {}).get("bag") != inputs["bag"]:
        raise ArtifactError(
            f"{work}: holds the extract of another bag ({previous.get('bag_path')}); "
            "pass --force to replace it or choose another --work"
        )
    run = begin_stage(stage_dir, "extract", params, inputs)
    counts = extract_bag(bag, stage_dir, config.extract, progress("extract"))
    outputs = ["frames.parquet", "images.bin", "clouds.bin"]
    if (stage_dir / "camera_info.json").exists():
        outputs.append("camera_info.json")
    run.finish(outputs, counts, {"bag_path": str(bag.resolve())})
    return _finished(stage_dir, "extract", False)


def upstream(work: Path, *stages: str) -> dict[str, str]:
    """Fingerprints (run ids) of finished upstream stages; a clear error if one is missing."""
    return {stage: stage_run_id(work / stage) for stage in stages}


def bag_path_of(work: Path) -> Path | None:
    manifest = load_manifest(work / "extract")
    if manifest is None or "bag_path" not in manifest:
        return None
    return Path(manifest["bag_path"])


def run_detect(work: Path, config: Config, force: bool = False, progress: ProgressFactory = _no_progress) -> StageResult:
    from calibrefine_cli.detect.run import detect_frames
    from calibrefine_cli.io.extract import FrameStore

    stage_dir = work / "detect"
    params = {"camera": to_dict(config.camera), "lidar": to_dict(config.lidar)}
    inputs = upstream(work, "extract")
    for key in ("camera", "lidar"):
        file_option = params[key]["detections_file"]
        if file_option:
            inputs[f"{key}_detections"] = file_fingerprint(Path(file_option))
    if not force and stage_is_current(stage_dir, params, inputs):
        return _finished(stage_dir, "detect", True)
    run = begin_stage(stage_dir, "detect", params, inputs)
    counts = detect_frames(FrameStore(work / "extract"), stage_dir, config.camera, config.lidar, progress("detect"))
    run.finish(["camera.parquet", "lidar.parquet", "crops.npz", "points.npz", "ground.json"], counts)
    return _finished(stage_dir, "detect", False)


def run_match(work: Path, config: Config, force: bool = False, progress: ProgressFactory = _no_progress) -> StageResult:
    from calibrefine_cli.match.run import match_stage

    stage_dir = work / "match"
    params = to_dict(config.match)
    inputs = upstream(work, "detect")
    for key in ("model", "labels"):
        if params[key]:
            inputs[key] = file_fingerprint(Path(params[key]))
    if not force and stage_is_current(stage_dir, params, inputs):
        return _finished(stage_dir, "match", True)
    run = begin_stage(stage_dir, "match", params, inputs)
    counts = match_stage(work, stage_dir, config.match, progress("match"))
    outputs = ["pairs.parquet"] + [name for name in ("model.pt", "bootstrap.json") if (stage_dir / name).exists()]
    run.finish(outputs, counts)
    return _finished(stage_dir, "match", False)
