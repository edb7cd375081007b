"""The refine stage's result as the runner records it: each segment's evidence and the metrics, and its tables.

The evidence of an H (`match/evidence.py`) is its support against the label-free search's distinct
alternatives (match/hypotheses.npz, when the match stage wrote one), its one-to-one matches over all frames,
and its spread under a bootstrap over the frames of its pairs."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from calibrefine_cli.config import Config, scaled_pixels
from calibrefine_cli.geometry.homography import aed, reprojection_errors, rmse
from calibrefine_cli.io.artifacts import read_npz, write_table
from calibrefine_cli.io.detections import DetectionSet
from calibrefine_cli.io.workdir import WorkDir
from calibrefine_cli.match.evidence import Evidence
from calibrefine_cli.refine.iterative import RefineResult, frame_matches

Pair = tuple[int, int, int]  # (frame, camera row, lidar row)


def segment_pairs(det: DetectionSet, H: np.ndarray, config: Config) -> list[Pair]:
    """H's greedy matches in every frame of `det` (refine gate)."""
    gate = scaled_pixels(config.refine, det.image_size[0]).gate_px
    pairs: list[Pair] = []
    for frame in range(det.frames):
        camera_rows, lidar_rows = det.camera_rows[frame], det.lidar_rows[frame]
        lidar_index, camera_index = frame_matches(
            H, det.lidar_xy[lidar_rows], det.camera_uv[camera_rows], gate
        )
        pairs.extend(
            (frame, int(camera_rows[c]), int(lidar_rows[lidar]))
            for lidar, c in zip(lidar_index, camera_index, strict=True)
        )
    return pairs


def pair_errors(det: DetectionSet, H: np.ndarray, pairs: list[Pair]) -> np.ndarray:
    """(K,) pixel errors of H on `pairs`."""
    if not pairs:
        return np.zeros(0)
    return reprojection_errors(H, det.lidar_xy[[p[2] for p in pairs]], det.camera_uv[[p[1] for p in pairs]])


def final_evidence(
    work: Path, det: DetectionSet, H: np.ndarray, pairs: list[Pair], config: Config
) -> Evidence:
    """`match.evidence` of the final H over the frames of `det` (module doc)."""
    from calibrefine_cli.match.bootstrap import SupportScorer, distinct_from
    from calibrefine_cli.match.evidence import combine, frame_bootstrap_spread
    from calibrefine_cli.pipeline.inputs import lidar_up

    gate = scaled_pixels(config.match, det.image_size[0]).bootstrap_gate_px
    support_of = SupportScorer(det, gate, config.match.support_box_fraction, lidar_up(work))
    own = support_of(H)
    matched_xy = det.lidar_xy[[p[2] for p in own.pairs]] if own.pairs else det.lidar_xy
    path = WorkDir(work).hypotheses
    others = list(read_npz(path)["H"]) if path.is_file() else []
    alternatives = [support_of(o) for o in others if distinct_from(o, [H], matched_xy, gate)]
    xy = det.lidar_xy[[p[2] for p in pairs]] if pairs else np.zeros((0, 2))
    uv = det.camera_uv[[p[1] for p in pairs]] if pairs else np.zeros((0, 2))
    pair_frames = np.array([p[0] for p in pairs], np.int64)
    spread = frame_bootstrap_spread(H, xy, uv, pair_frames, gate, seed=config.match.seed)
    return combine(
        own,
        alternatives,
        spread,
        det.image_size[0],
        len(det.paired_frames()),
        sum(len(r) for r in det.camera_rows),
    )


def refine_metrics(
    work: Path, det: DetectionSet, result: RefineResult, config: Config
) -> tuple[dict[str, Any], Evidence]:
    """The refine stage's metrics and the final H's evidence.

    Each segment (the frames one H holds for, split at verified decalibration flags) gets its own evidence;
    the result's evidence is the last segment's: the final H is judged on the frames it holds for."""
    segments = []
    evidence = None
    for segment in result.segments:
        first, last, H = segment.first_frame, segment.last_frame, segment.H
        own = [p for p in result.pairs if first <= p[0] <= last] if segment is result.segments[-1] else []
        part = det.within(first, last)
        matched = segment_pairs(part, H, config)
        evidence = final_evidence(work, part, H, own or matched, config)
        errors = pair_errors(part, H, matched)
        segments.append(
            {
                "first_frame": first,
                "last_frame": last,
                "H": (H / abs(H[2, 2])).tolist(),
                "aed_px": aed(errors) if len(errors) else None,
                "matches": len(errors),
                "confidence": evidence.confidence,
            }
        )
    if evidence is None:
        raise ValueError("a refinement result has at least one segment")
    metrics = {
        "aed_px": aed(result.final_errors),
        "rmse_px": rmse(result.final_errors),
        "evidence": evidence.to_dict(),
        "pairs": len(result.pairs),
        "recalibrations": len(result.evolution),
        "updates": sum(bool(r["updated"]) for r in result.evolution),
        "decalibration_flags": [f for f in result.flags if not f.get("dismissed")],
        "dismissed_flags": [f for f in result.flags if f.get("dismissed")],
        "segments": segments,
    }
    return metrics, evidence


def write_refine_tables(stage_dir: Path, result: RefineResult) -> None:
    """evolution.parquet (one row per recalibration), monitor.parquet (per frame), pairs.parquet (accumulated)."""
    evolution = result.evolution or [
        {
            "interval_start": 0,
            "interval_end": 0,
            "pairs": 0,
            "aed_new_px": np.nan,
            "aed_best_px": np.nan,
            "score_new_px": np.nan,
            "score_best_px": np.nan,
            "updated": False,
        }
    ]
    write_table(
        stage_dir / "evolution.parquet", {k: np.array([r[k] for r in evolution]) for k in evolution[0]}
    )
    write_table(
        stage_dir / "monitor.parquet",
        {k: np.array([r[k] for r in result.monitor]) for k in result.monitor[0]},
    )
    write_table(
        stage_dir / "pairs.parquet",
        {
            "frame": np.array([p[0] for p in result.pairs], np.int64),
            "camera_row": np.array([p[1] for p in result.pairs], np.int64),
            "lidar_row": np.array([p[2] for p in result.pairs], np.int64),
            "error_px": result.final_errors,
        },
    )
