"""The evidence and metrics of a refinement result: each segment's evidence (the frames one H holds for).

The evidence of an H (`match/evidence.py`) is its support against the label-free search's distinct
alternatives (match/hypotheses.npz, when the match stage wrote one), its one-to-one matches over all frames,
its spread under a bootstrap over the objects (LiDAR tracks) of its pairs, and whether a camera looking at the
ground could make it."""

from __future__ import annotations

from typing import Any

import numpy as np

from calibrefine_cli.config import Config, scaled_pixels
from calibrefine_cli.detect.motion import CameraMove, view_shifts
from calibrefine_cli.geometry.homography import aed, oriented, reprojection_errors, rmse, translated
from calibrefine_cli.io.detections import DetectionSet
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
    det: DetectionSet,
    H: np.ndarray,
    pairs: list[Pair],
    config: Config,
    up: float,
    hypotheses: list[np.ndarray],
    earlier: list[tuple[DetectionSet, np.ndarray, np.ndarray]] | None = None,
) -> Evidence:
    """`match.evidence` of H over the frames of `det` (module doc). up: +1 when the LiDAR sits above its
    ground plane; hypotheses: the label-free search's matrices (3, 3) (none: H has no rival); earlier: the
    detections, H (3, 3) and image offset (2,) px from this segment's view of each earlier segment, whose lead
    over each alternative (moved by that offset) is pooled into H's."""
    from calibrefine_cli.match.bootstrap import SupportScorer, distinct_from
    from calibrefine_cli.match.evidence import block_differences, bootstrap_spread, combine
    from calibrefine_cli.match.search import camera_problem
    from calibrefine_cli.match.smoothing import lidar_track_ids

    gate = scaled_pixels(config.match, det.image_size[0]).bootstrap_gate_px
    support_of = SupportScorer(det, gate, config.match.support_box_fraction, up)
    own = support_of(H)
    own_rows = {p[2] for p in own.pairs}
    alternatives, distinct = [], []
    for other in hypotheses:
        support = support_of(other)
        # distinct where either matches: an H that agrees with a rival on its own few matches but not on the many the
        # rival explains (the search's H, say, where the refinement drifted off it) still has that rival
        rows = sorted(own_rows | {p[2] for p in support.pairs})
        if distinct_from(other, [H], det.lidar_xy[rows] if rows else det.lidar_xy, gate):
            alternatives.append(support)
            distinct.append(other)
    earlier_leads = [np.zeros(0)] * len(distinct)
    for segment_det, segment_H, offset in earlier or []:
        scorer = SupportScorer(segment_det, gate, config.match.support_box_fraction, up)
        segment_own = scorer(segment_H)
        for index, other in enumerate(distinct):
            rival = scorer(translated(other, offset) if offset.any() else other)
            # as in the lead itself: not where H covers less of the image (static clutter)
            if segment_own.coverage >= rival.coverage:
                earlier_leads[index] = np.concatenate(
                    [earlier_leads[index], block_differences(segment_own, rival)]
                )
    xy = det.lidar_xy[[p[2] for p in pairs]] if pairs else np.zeros((0, 2))
    uv = det.camera_uv[[p[1] for p in pairs]] if pairs else np.zeros((0, 2))
    # the spread resamples objects (their LiDAR tracks), not frames: a short capture's frames repeat its few objects
    pair_objects = lidar_track_ids(det)[[p[2] for p in pairs]] if pairs else np.zeros(0, np.int64)
    facing = oriented(H, xy) if len(xy) else H  # in-view points at positive projective depth
    spread = bootstrap_spread(H, xy, uv, pair_objects, gate, seed=config.match.seed)
    return combine(
        own,
        alternatives,
        spread,
        det.image_size[0],
        len(det.paired_frames()),
        sum(len(r) for r in det.camera_rows),
        earlier_leads,
        camera_checked=True,
        camera_problem=camera_problem(facing, det.image_size, up) if len(xy) else None,
    )


def refine_metrics(
    det: DetectionSet,
    result: RefineResult,
    config: Config,
    up: float,
    hypotheses: list[np.ndarray],
    camera_moves: list[CameraMove] | None = None,
) -> tuple[dict[str, Any], Evidence]:
    """The refine stage's metrics and the final H's evidence (up, hypotheses: `final_evidence`).

    Each segment (the frames one H holds for, split at verified decalibration flags) gets its own evidence;
    the result's evidence is the last segment's: the final H is judged on the frames it holds for. The
    hypotheses are the first view's (`detect.motion.in_first_view`): after camera_moves, each segment's rivals
    are moved by the image shift of its first frame, as its own H was."""
    segments = []
    evidence = None
    earlier: list[tuple[DetectionSet, np.ndarray, np.ndarray]] = []
    view_shift = view_shifts(camera_moves or [], det.frames)
    for segment in result.segments:
        first, last, H = segment.first_frame, segment.last_frame, segment.H
        own = [p for p in result.pairs if first <= p[0] <= last] if segment is result.segments[-1] else []
        part = det.within(first, last)
        matched = segment_pairs(part, H, config)
        shift = view_shift[min(first, det.frames - 1)] if det.frames else np.zeros(2)
        rivals = [translated(other, shift) for other in hypotheses] if shift.any() else hypotheses
        relative = [(segment_det, segment_H, offset - shift) for segment_det, segment_H, offset in earlier]
        evidence = final_evidence(part, H, own or matched, config, up, rivals, relative)
        earlier.append((part, H, shift))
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
