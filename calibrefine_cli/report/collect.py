"""Gather a finished work directory's results into one metrics document (the source of every report view)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from calibrefine_cli import __version__
from calibrefine_cli.errors import InputError
from calibrefine_cli.io.artifacts import load_manifest, read_table
from calibrefine_cli.io.workdir import WorkDir
from calibrefine_cli.refine.choice import StageScore
from calibrefine_cli.refine.files import DIRECTION, Calibration

STAGES = ("coarse", "refine", "attention")
STAGE_NAMES = {"coarse": "Coarse", "refine": "Iterative", "attention": "Attention"}
TIMED = ("extract", "detect", "match", "coarse", "refine", "attention")


UPSTREAM = {"coarse": "match", "refine": "coarse", "attention": "refine"}


def is_current(work: Path, stage: str) -> bool:
    """The stage finished and was computed from the upstream stage's present result (not a stale leftover)."""
    manifest = load_manifest(work / stage)
    if manifest is None or not (work / stage / "calibration.json").exists():
        return False
    parent = load_manifest(work / UPSTREAM[stage])
    return parent is not None and manifest.get("inputs", {}).get(UPSTREAM[stage]) == parent.get("run_id")


def final_stage(work: Path) -> str:
    """The stage whose H is the result: of the current calibration stages, the best by the common score
    (`refine/choice.py`), never a later stage that explains the frames worse than an earlier one."""
    return stage_choice(work)[0]


def current_stages(work: Path) -> list[str]:
    """The calibration stages (of STAGES, in order) that finished on their upstream's present result."""
    return [stage for stage in STAGES if is_current(work, stage)]


def stage_choice(work: Path) -> tuple[str, dict[str, StageScore]]:
    """(the chosen stage directory, every current stage's common scores) of a finished work directory."""
    from calibrefine_cli.config import RefineConfig, scaled_pixels
    from calibrefine_cli.io.detections import load_detections
    from calibrefine_cli.refine.choice import choose_stage, score_stage

    current = current_stages(work)
    if not current:
        raise InputError(
            f"{work}: no finished calibration stage (coarse/refine); run `calib refine` on the bag first"
        )
    params = (load_manifest(WorkDir(work).refine) or {}).get("params") if "refine" in current else None
    known = {f for f in RefineConfig.__dataclass_fields__}
    refine = RefineConfig(**{k: v for k, v in (params or {}).items() if k in known})
    det = load_detections(work)
    refine = scaled_pixels(refine, det.image_size[0])
    frames = list(range(det.frames))
    if "refine" in current:  # the frames the final H holds for: the refine stage's last segment
        segments = Calibration.load(WorkDir(work).calibration("refine")).metrics.get("segments") or []
        if segments:
            frames = list(range(int(segments[-1]["first_frame"]), int(segments[-1]["last_frame"]) + 1))
    scores = {
        stage: score_stage(
            Calibration.load(WorkDir(work).calibration(stage)).H,
            det,
            frames,
            refine.gate_px,
            refine.score_cap_px,
        )
        for stage in current
    }
    return choose_stage(scores, current), scores


def stage_matrices(work: Path) -> dict[str, np.ndarray]:
    """H of every finished calibration stage, keyed by stage directory name."""
    out = {}
    for stage in STAGES:
        if is_current(work, stage):
            out[stage] = Calibration.load(WorkDir(work).calibration(stage)).H
    return out


def stage_pairs(work: Path, with_height: bool = False) -> Any:
    """The pairs every stage is scored on in the report: the iterative stage's accumulated pairs.

    Returns frames (N,), LiDAR centers xy (N, 2) [m], camera centers uv (N, 2) [px] and, with
    `with_height`, the LiDAR centers' z (N,) [m]. Falls back to the match stage's pairs when the refine
    stage has not run.
    """
    from calibrefine_cli.io.detections import load_detections

    det = load_detections(work)
    refine_pairs = WorkDir(work).refined_pairs
    if refine_pairs.exists():
        table = read_table(refine_pairs)
        if len(table["frame"]):
            rows_l, rows_c = table["lidar_row"], table["camera_row"]
            out = (table["frame"].astype(np.int64), det.lidar_xy[rows_l], det.camera_uv[rows_c])
            return (*out, det.lidar_xyz[rows_l, 2]) if with_height else out
    table = read_table(WorkDir(work).matched_pairs)
    rows_l, rows_c = table["lidar_row"], table["camera_row"]
    out = (table["frame"].astype(np.int64), det.lidar_xy[rows_l], det.camera_uv[rows_c])
    return (*out, det.lidar_xyz[rows_l, 2]) if with_height else out


def run_configuration(work: Path) -> dict[str, Any]:
    """The parameters each finished stage ran with, shaped like `calib config dump` (the detect stage's
    `camera` and `lidar` sections at the top), so that `calib --config` accepts the block as it is."""
    configuration: dict[str, Any] = {}
    for stage in TIMED:
        params = (load_manifest(WorkDir(work).stage(stage)) or {}).get("params")
        if not params:
            continue
        if stage == "detect":  # a pooled work dir's detect params name its captures instead
            configuration.update({side: params[side] for side in ("camera", "lidar") if side in params})
        else:
            configuration[stage] = params
    return configuration


def collect(work: Path) -> dict[str, Any]:
    """metrics.json content: final H and metrics, per-stage table, truth, matcher, timing, configuration."""
    from calibrefine_cli.geometry.homography import aed, reprojection_errors, rmse

    if not work.is_dir():
        raise InputError(f"{work}: no such work directory; run `calib refine BAG --work {work}` first")
    final, scores = stage_choice(work)
    final_calibration = Calibration.load(WorkDir(work).calibration(final))
    matrices = stage_matrices(work)
    frames, xy, uv = stage_pairs(work)
    extract = load_manifest(WorkDir(work).extract) or {}
    frame_count = int(extract.get("counts", {}).get("frames", 0)) or int(
        frames.max() + 1 if len(frames) else 0
    )
    table = []
    for stage, H in matrices.items():
        own = Calibration.load(WorkDir(work).calibration(stage)).metrics
        errors = reprojection_errors(H, xy, uv)
        table.append(
            {
                "stage": STAGE_NAMES[stage],
                "directory": stage,
                "aed_px": float(own["aed_px"]),
                "rmse_px": float(own["rmse_px"]),
                "pairs": int(own.get("pairs", 0)),
                "common_aed_px": aed(errors),
                "common_rmse_px": rmse(errors),
                "common_pairs": len(errors),
                "frames": frame_count,
                **scores[stage].to_dict(),
            }
        )
    # every stage's truth-pair errors: the last current stage's document holds them all
    truth = Calibration.load(WorkDir(work).calibration(current_stages(work)[-1])).truth
    timings = {}
    for stage in TIMED:
        manifest = load_manifest(work / stage)
        if manifest is not None:
            seconds = float(manifest.get("seconds") or 0.0)
            timings[stage] = {
                "seconds": seconds,
                "ms_per_frame": 1000 * seconds / frame_count if frame_count else float("nan"),
            }
    matcher = _matcher_metrics(work)
    configuration = run_configuration(work)
    refine_metrics = (
        Calibration.load(WorkDir(work).calibration("refine")).metrics if "refine" in matrices else {}
    )
    return {
        "work": str(work.resolve()),
        "bag": extract.get("bag_path"),
        "tool_version": __version__,
        "stage": STAGE_NAMES[final],
        "H_pixel_from_lidar_ground": final_calibration.H.tolist(),
        "direction": DIRECTION,
        "aed_px": float(final_calibration.metrics["aed_px"]),
        "rmse_px": float(final_calibration.metrics["rmse_px"]),
        "image_width": final_calibration.image_size[0],
        "image_height": final_calibration.image_size[1],
        "frames": frame_count,
        "stages": table,
        "common_pairs_definition": "every stage's H scored on the same pairs: the iterative stage's accumulated greedy matches",
        "stage_choice": "the stage with the lowest score_px (refine/choice.py: the fair truncated mean over every camera box of the frames the final H holds for); a tie goes to the later stage",
        "pairs": scores[final].matched_boxes,
        "coverage": scores[final].coverage,
        "truth": truth,
        "matcher": matcher,
        # the evidence that H is the calibration (match/evidence.py); confidence None when the run predates it
        "evidence": refine_metrics.get("evidence"),
        "clock_offset": refine_metrics.get("clock_offset"),
        "confidence": (refine_metrics.get("evidence") or {}).get("confidence"),
        "decalibration_flags": refine_metrics.get("decalibration_flags", []),
        "dismissed_flags": refine_metrics.get("dismissed_flags", []),
        "timings": timings,
        "configuration": configuration,
    }


def _matcher_metrics(work: Path) -> dict[str, Any]:
    manifest = load_manifest(WorkDir(work).match)
    if manifest is None:
        return {}
    counts = manifest.get("counts", {})
    out: dict[str, Any] = {
        "source": counts.get("source"),
        "matches": counts.get("matches"),
        "frames_with_matches": counts.get("frames_with_matches"),
    }
    training = counts.get("training")
    if training:
        out["validation_on_training_labels"] = training.get("validation")
        out["training_seconds"] = training.get("seconds")
    try:
        from calibrefine_cli.truth.evaluate import locate_truth, score_matches

        _, objects_path = locate_truth(work)
        out["against_truth"] = score_matches(work, objects_path)
    except InputError:
        pass
    return out
