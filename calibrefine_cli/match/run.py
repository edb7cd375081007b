"""Matching: score all camera x LiDAR pairs of each frame and keep one-to-one matches.

Sources of supervision, in order: a given checkpoint (`model`), a label table (`labels`), or none:
the label-free bootstrap finds the site's homography, its consistent pairs become pseudo-labels
(`pseudo_labels`), the CFD is trained on them and then matches every frame (`match_detections`). In that label-free mode the bootstrap H also
acts as a geometric prior: a pair is matchable only when H projects the LiDAR center within
`prior_gate_px` of the camera center (the CFD then decides between the geometrically plausible pairs).
The stage runner (`pipeline/stages.py: run_match`) reads the work dir, picks the source and writes the tables.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from calibrefine_cli.config import MatchConfig, scaled_pixels
from calibrefine_cli.errors import InputError
from calibrefine_cli.geometry.homography import project_in_front, reprojection_errors
from calibrefine_cli.io.detections import DetectionSet
from calibrefine_cli.match.bootstrap import (
    BootstrapResult,
    ascended,
    bootstrap,
    box_gates,
    gated_matches,
)
from calibrefine_cli.match.evidence import Evidence, combine, refuse_unless_confident
from calibrefine_cli.match.smoothing import TRACK_GATE_M, TRACK_GATE_PX, smooth_along_tracks, track_ids
from calibrefine_cli.match.train import PairFilter, TrainingData, score_frames, select_matches, tune_threshold

Progress = Callable[[int, int], None]


def in_view_candidates(det: DetectionSet, H: np.ndarray, margin: float = 0.25) -> list[np.ndarray]:
    """Per frame, the LiDAR rows that H projects in front of the camera and near the image."""
    width, height = det.image_size
    out = []
    for rows in det.lidar_rows:
        uv = project_in_front(H, det.lidar_xy[rows])  # NaN behind the camera: every comparison below is False
        inside = (uv[:, 0] > -margin * width) & (uv[:, 0] < (1 + margin) * width)
        inside &= (uv[:, 1] > -margin * height) & (uv[:, 1] < (1 + margin) * height)
        out.append(rows[inside])
    return out


def prior_mask(H: np.ndarray, uv: np.ndarray, xy: np.ndarray, gate_px: float | np.ndarray) -> np.ndarray:
    """(C, L) 1.0 where H projects LiDAR center xy (L, 2) within the gate of camera center uv (C, 2), else 0.0.

    gate_px: one gate, or (C,) per camera detection (pixels)."""
    projected = project_in_front(H, xy)
    distance = np.linalg.norm(uv[:, None, :] - projected[None, :, :], axis=2)
    return np.where(distance < np.reshape(gate_px, (-1, 1)), 1.0, 0.0)


def geometric_penalty(residual_px: np.ndarray, weight: float, unit_px: float, cap: float = 5.0) -> np.ndarray:
    """Order penalty (logits, same shape) of pairs whose camera center lies `residual_px` from the projected
    LiDAR point mean: weight x min(residual / unit_px, cap); NaN (no projection) counts as the cap."""
    units = np.where(np.isfinite(residual_px), np.asarray(residual_px, float) / unit_px, cap)
    return weight * np.minimum(units, cap)


def center_residuals(H: np.ndarray | None, uv: np.ndarray, xy: np.ndarray) -> np.ndarray:
    """(C, L) pixels from camera centers uv (C, 2) to LiDAR points xy (L, 2, m) projected by H; NaN without H
    or behind the camera."""
    if H is None:
        return np.full((len(uv), len(xy)), np.nan)
    return np.linalg.norm(uv[:, None, :] - project_in_front(H, xy)[None, :, :], axis=2)


def selection_residuals(
    H: np.ndarray | None, det: DetectionSet, rows_c: np.ndarray, rows_l: np.ndarray
) -> np.ndarray:
    """(C, L) pixels the selection's geometric order reads: camera centers of rows_c against the LiDAR point
    means (lidar x, y) of rows_l projected by H (the footprint center sits farther from the points of a merged or
    partly seen cluster)."""
    return center_residuals(H, det.camera_uv[rows_c], det.lidar_xyz[rows_l, :2])


def bootstrap_evidence(result: BootstrapResult, det: DetectionSet) -> Evidence:
    """The evidence of the label-free search's own choice (no bootstrap spread: that is the refine stage's)."""
    return combine(
        result.alternatives[0].support,
        [a.support for a in result.alternatives[1:]],
        None,
        det.image_size[0],
        len(det.paired_frames()),
        sum(len(r) for r in det.camera_rows),
    )


def alternatives_arrays(result: BootstrapResult) -> dict[str, np.ndarray]:
    """hypotheses.npz: the chosen H and its distinct alternatives (K, 3, 3) with their supports, coverages and
    matches (K,)."""
    return {
        "H": np.stack([a.H for a in result.alternatives]),
        "support": np.array([a.support.score for a in result.alternatives], float),
        "coverage": np.array([a.support.coverage for a in result.alternatives], float),
        "matches": np.array([a.support.matches for a in result.alternatives], np.int64),
    }


def read_labels(path: Path, det: DetectionSet) -> set[tuple[int, int]]:
    """Label table (CSV/Parquet): frame, camera_det, lidar_det (detection indices within the frame)."""
    from calibrefine_cli.detect.imports import read_detection_table

    table = read_detection_table(path, ("frame", "camera_det", "lidar_det"))
    positives = set()
    for frame, camera_det, lidar_det in zip(
        table["frame"], table["camera_det"], table["lidar_det"], strict=True
    ):
        frame, camera_det, lidar_det = int(frame), int(camera_det), int(lidar_det)
        if not (
            0 <= frame < det.frames
            and 0 <= camera_det < len(det.camera_rows[frame])
            and 0 <= lidar_det < len(det.lidar_rows[frame])
        ):
            raise InputError(
                f"{path}: label (frame {frame}, camera_det {camera_det}, lidar_det {lidar_det}) names no detection"
            )
        positives.add((int(det.camera_rows[frame][camera_det]), int(det.lidar_rows[frame][lidar_det])))
    if not positives:
        raise InputError(f"{path}: the label table is empty")
    return positives


@dataclass(frozen=True)
class PseudoLabels:
    """The label-free search's H and the training labels it gives (pairs as (frame, camera row, lidar row))."""

    result: BootstrapResult
    evidence: Evidence
    positive_pairs: list[tuple[int, int, int]]  # within the size-relative pseudo-positive gate
    uncertain_pairs: list[tuple[int, int, int]]  # within the wider uncertain gate: left out of the loss
    residual_px: np.ndarray  # (len(positive_pairs) + len(uncertain_pairs),) pixels under result.H

    def apply(self, data: TrainingData, det: DetectionSet) -> None:
        """Set the training data's positives, ignored pairs and per-frame LiDAR candidates."""
        data.positives = {(c, lidar_row) for _, c, lidar_row in self.positive_pairs}
        data.ignored = {(c, lidar_row) for _, c, lidar_row in self.uncertain_pairs}
        data.lidar_candidates = in_view_candidates(det, self.result.H)

    def table(self) -> dict[str, np.ndarray]:
        """pseudo_labels.parquet: frame, camera_row, lidar_row, residual_px, positive."""
        labelled = self.positive_pairs + self.uncertain_pairs
        return {
            "frame": np.array([p[0] for p in labelled], np.int64),
            "camera_row": np.array([p[1] for p in labelled], np.int64),
            "lidar_row": np.array([p[2] for p in labelled], np.int64),
            "residual_px": np.asarray(self.residual_px, float),
            "positive": np.arange(len(labelled)) < len(self.positive_pairs),
        }

    def document(self) -> dict[str, Any]:
        """bootstrap.json: the search's H, its support and evidence, and the label counts."""
        positives = {(c, lidar_row) for _, c, lidar_row in self.positive_pairs}
        return {
            "H_pixel_from_lidar_ground": self.result.H,
            "support": self.result.support,
            "hypotheses": self.result.hypotheses,
            "candidate_track_pairs": self.result.candidate_track_pairs,
            "evidence": self.evidence.to_dict(),
            "gated_pairs": len(self.positive_pairs) + len(self.uncertain_pairs),
            "pseudo_positive_pairs": len(positives),
            "ignored_pairs": len(self.uncertain_pairs),
        }


def pseudo_labels(det: DetectionSet, config: MatchConfig, up: float, automatic: bool) -> PseudoLabels:
    """The label-free bootstrap's H and its pseudo-labels; refused (AmbiguousError) below
    `config.min_confidence`. up: +1 when the LiDAR sits above its ground plane (`pipeline.inputs.lidar_up`);
    automatic: the detections came from background models (the refusal then says what they need)."""
    pixels = scaled_pixels(config, det.image_size[0])
    result = bootstrap(
        det,
        gate_px=pixels.bootstrap_gate_px,
        hypotheses=config.bootstrap_hypotheses,
        seed=config.seed,
        camera_track_gate_px=TRACK_GATE_PX * (det.image_size[0] / 1920.0),
        frame_samples=config.bootstrap_frame_samples,
        box_fraction=config.support_box_fraction,
        up=up,
    )
    evidence = bootstrap_evidence(result, det)
    if evidence.confidence < config.min_confidence:
        # before refusing: its hypotheses climbed on the support itself (`bootstrap.ascended`), kept where that is
        # better evidenced; only a search that would be refused changes, every answer it gives stays as it was
        climbed = ascended(result, det, pixels.bootstrap_gate_px, config.support_box_fraction, up)
        climbed_evidence = bootstrap_evidence(climbed, det)
        if climbed_evidence.confidence > evidence.confidence:
            result, evidence = climbed, climbed_evidence
    refuse_unless_confident(evidence, config.min_confidence, automatic)
    # pseudo-positives: pairs the bootstrap H puts within the size-relative pseudo-positive gate;
    # pairs within the wider uncertain gate are left out of the loss, every other pair is "differ"
    # (measured on the held-out Table I bag: the fixed 20 px gate finds 73.5 % of the true pairs at
    # 95.7 % precision, the 0.15-box-height gate 77.2 % at 95.4 %, 0.2 box heights 80.4 % at 94.7 %)
    positive_pairs = gated_matches(
        result.H, det, pixels.pseudo_positive_px, config.pseudo_positive_box_fraction
    )
    positives = {(c, lidar_row) for _, c, lidar_row in positive_pairs}
    uncertain_pairs = [
        pair
        for pair in gated_matches(result.H, det, pixels.bootstrap_gate_px, config.uncertain_box_fraction)
        if (pair[1], pair[2]) not in positives
    ]
    labelled = positive_pairs + uncertain_pairs
    residual = (
        reprojection_errors(
            result.H, det.lidar_xy[[p[2] for p in labelled]], det.camera_uv[[p[1] for p in labelled]]
        )
        if labelled
        else np.zeros(0)
    )
    return PseudoLabels(result, evidence, positive_pairs, uncertain_pairs, np.asarray(residual, float))


@dataclass(frozen=True)
class Matches:
    """The match stage's output: every scored pair it kept and the one-to-one matches."""

    candidates: dict[str, np.ndarray]  # candidates.parquet: frame, camera_row, lidar_row, score, residual_px
    pairs: dict[str, np.ndarray]  # pairs.parquet: frame, rows, per-frame det indices, u, v, x, y, score
    counts: dict[str, Any]


def match_detections(
    model: Any,
    data: TrainingData,
    config: MatchConfig,
    prior_H: np.ndarray | None,
    validation_frames: list[int] | None = None,
) -> Matches:
    """Score every camera x LiDAR pair of every frame with the CFD and select one-to-one matches.

    prior_H: the label-free search's H (a pair is matchable only within its prior gate), or None.
    validation_frames: frames held out of training on a label table: the threshold is tuned on them."""
    import torch

    det = data.detections
    pixels = scaled_pixels(config, det.image_size[0])
    reference = model.reference_homography.cpu().numpy() if float(model.has_reference) > 0 else None
    scores = score_frames(
        model,
        data,
        list(range(det.frames)),
        torch.device(config.device),
        plausible_pairs(det, config, prior_H, reference),
    )
    if config.track_window_frames > 0:
        camera_track, lidar_track = track_ids(det, TRACK_GATE_PX * (det.image_size[0] / 1920.0), TRACK_GATE_M)
        scores = smooth_along_tracks(
            scores, camera_track, lidar_track, config.track_window_frames, config.track_own_weight
        )
    counts: dict[str, Any] = {}
    threshold = config.threshold if config.threshold is not None else 0.5
    if config.threshold is None and prior_H is not None:
        # label-free: the pseudo-labels leave out the true pairs with larger offsets (the uncertain gate), so
        # the CFD scores those low and an F1-best threshold on pseudo-labels is erratic (0.1 to 0.9 across
        # bags). A fixed low threshold keeps them: inside the prior gate the CFD's ranking decides and its
        # score only vetoes pairs it is sure differ (best mean F1 against truth on 4 bags other than the Table I
        # test bag, benchmarks/match_threshold.py); the coarse fit uses only confident matches (coarse.min_score)
        threshold = config.label_free_threshold
    # the selection's geometric order, against the model's reference homography (the bootstrap's if it has none)
    order_H = reference if reference is not None else prior_H
    residuals = {
        f: selection_residuals(order_H, det, rows_c, rows_l) for f, (_, rows_c, rows_l) in scores.items()
    }
    if config.threshold is None and prior_H is None and validation_frames is not None:
        # trained on --labels: the F1-best threshold on the validation frames, selected in the same order
        validation = {f: scores[f] for f in validation_frames if f in scores}
        if validation:
            penalties = {
                f: geometric_penalty(residuals[f], config.geometry_weight, pixels.geometry_unit_px)
                for f in validation
            }
            threshold, f1 = tune_threshold(validation, data.positives, data.ignored, penalties)
            counts["threshold_f1_on_validation"] = f1
    counts["threshold"] = threshold
    counts["geometry_unit_px"] = pixels.geometry_unit_px  # scaled to this image width
    candidates = candidate_table(scores, residuals, det, config, prior_H)
    selected = select_pairs(candidates, threshold, config.geometry_weight, pixels.geometry_unit_px)
    pairs = pair_table(selected, det)
    counts["matches"] = len(pairs["frame"])
    counts["frames_with_matches"] = len(set(pairs["frame"]))
    return Matches(candidates, pairs, counts)


BORDER_MARGIN_PX = 2.0  # a box edge this close to the image border is cut by it (the detectors clip boxes)


def plausible_pairs(
    det: DetectionSet, config: MatchConfig, prior_H: np.ndarray | None, reference: np.ndarray | None
) -> PairFilter | None:
    """The pairs worth the CFD's time (`train.score_frames`; (C, L) bool per frame of camera and LiDAR rows).

    - With the label-free search's H (prior_H): the pairs inside its prior gate, the only ones a label-free run
      may match (`candidate_table` zeroes the rest), so leaving the others out changes no match.
    - With only a model's reference homography: the pairs it projects within the reach of the CFD's residual
      feature (RESIDUAL_CLIP x RESIDUAL_UNIT = 0.2 of the image width) of where the camera box's object center
      may lie (its center; for a box the image border cuts, anywhere across the cut edge: `center_regions`).
      Farther pairs all look alike to the network, and a camera that moved that far is not the model's site.
    - Neither: None (every pair)."""
    from calibrefine_cli.geometry.homography import project_in_front
    from calibrefine_cli.match.model import RESIDUAL_CLIP, RESIDUAL_UNIT

    if prior_H is not None:
        pixels = scaled_pixels(config, det.image_size[0])

        def inside_prior_gate(frame: int, rows_c: np.ndarray, rows_l: np.ndarray) -> np.ndarray:
            gates = box_gates(det, rows_c, pixels.prior_gate_px, config.prior_gate_box_fraction)
            return prior_mask(prior_H, det.camera_uv[rows_c], det.lidar_xy[rows_l], gates) > 0

        return inside_prior_gate
    if reference is None:
        return None
    reach_px = RESIDUAL_CLIP * RESIDUAL_UNIT * det.image_size[0]
    regions = det.center_regions(BORDER_MARGIN_PX)

    def within_reach(frame: int, rows_c: np.ndarray, rows_l: np.ndarray) -> np.ndarray:
        projected = project_in_front(reference, det.lidar_xy[rows_l])[
            None
        ]  # (1, L, 2); NaN behind the camera
        low, high = regions[rows_c, None, :2], regions[rows_c, None, 2:]  # (C, 1, 2)
        with np.errstate(invalid="ignore"):
            outside = np.maximum(np.maximum(low - projected, projected - high), 0.0)
            return np.linalg.norm(outside, axis=2) <= reach_px

    return within_reach


def candidate_table(
    scores: dict[int, tuple[np.ndarray, np.ndarray, np.ndarray]],
    residuals: dict[int, np.ndarray],
    det: DetectionSet,
    config: MatchConfig,
    prior_H: np.ndarray | None,
) -> dict[str, np.ndarray]:
    """Every scored pair with a non-zero probability (inside the prior gate of prior_H, when given)."""
    pixels = scaled_pixels(config, det.image_size[0])
    rows: dict[str, list[np.ndarray]] = {
        k: [] for k in ("frame", "camera_row", "lidar_row", "score", "residual_px")
    }
    for frame, (probabilities, rows_c, rows_l) in scores.items():
        if prior_H is not None:
            gates = box_gates(det, rows_c, pixels.prior_gate_px, config.prior_gate_box_fraction)
            probabilities = probabilities * prior_mask(
                prior_H, det.camera_uv[rows_c], det.lidar_xy[rows_l], gates
            )
        i, j = np.nonzero(probabilities > 0)
        rows["frame"].append(np.full(len(i), frame, np.int64))
        rows["camera_row"].append(np.asarray(rows_c, np.int64)[i])
        rows["lidar_row"].append(np.asarray(rows_l, np.int64)[j])
        rows["score"].append(probabilities[i, j].astype(float))
        rows["residual_px"].append(residuals[frame][i, j])
    return {
        k: np.concatenate(v) if v else np.zeros(0, float if k in ("score", "residual_px") else np.int64)
        for k, v in rows.items()
    }


def pair_table(selected: dict[str, np.ndarray], det: DetectionSet) -> dict[str, np.ndarray]:
    """pairs.parquet of the selected matches: rows, per-frame detection indices, camera (u, v) px, LiDAR (x, y) m."""
    camera_det = np.zeros(len(det.camera_uv), np.int64)
    lidar_det = np.zeros(len(det.lidar_xy), np.int64)
    for frame in range(det.frames):
        camera_det[det.camera_rows[frame]] = np.arange(len(det.camera_rows[frame]))
        lidar_det[det.lidar_rows[frame]] = np.arange(len(det.lidar_rows[frame]))
    camera_rows = selected["camera_row"]
    lidar_rows = selected["lidar_row"]
    return {
        "frame": selected["frame"],
        "camera_row": camera_rows,
        "lidar_row": lidar_rows,
        "camera_det": camera_det[camera_rows],
        "lidar_det": lidar_det[lidar_rows],
        "u": det.camera_uv[camera_rows, 0].astype(float),
        "v": det.camera_uv[camera_rows, 1].astype(float),
        "x": det.lidar_xy[lidar_rows, 0].astype(float),
        "y": det.lidar_xy[lidar_rows, 1].astype(float),
        "score": selected["score"],
    }


def select_pairs(
    candidates: dict[str, np.ndarray],
    threshold: float,
    geometry_weight: float = 0.0,
    geometry_unit_px: float = 38.4,
) -> dict[str, np.ndarray]:
    """One-to-one matches per frame, greedily among the pairs scoring at least `threshold`, from a candidates
    table (frame, camera_row, lidar_row, score, residual_px: every scored pair the match stage kept,
    `candidates.parquet`): by score, or with geometry_weight > 0 in order of logit(score) minus
    `geometric_penalty` of residual_px. Returns the selected rows with the columns frame, camera_row,
    lidar_row, score, ordered by frame."""
    frames = np.asarray(candidates["frame"], np.int64)
    geometric = geometry_weight > 0 and "residual_px" in candidates
    selected: list[np.ndarray] = []
    for frame in np.unique(frames):
        rows = np.flatnonzero(frames == frame)
        cameras, camera_index = np.unique(candidates["camera_row"][rows], return_inverse=True)
        lidars, lidar_index = np.unique(candidates["lidar_row"][rows], return_inverse=True)
        probabilities = np.zeros((len(cameras), len(lidars)))
        probabilities[camera_index, lidar_index] = candidates["score"][rows]
        row_of = np.full(probabilities.shape, -1, np.int64)
        row_of[camera_index, lidar_index] = rows
        penalty = None
        if geometric:
            penalty = np.zeros(probabilities.shape)
            penalty[camera_index, lidar_index] = geometric_penalty(
                np.asarray(candidates["residual_px"], float)[rows], geometry_weight, geometry_unit_px
            )
        matches = select_matches(probabilities, threshold, penalty)
        selected.append(np.array([row_of[i, j] for i, j in matches], np.int64))
    chosen = np.concatenate(selected) if selected else np.zeros(0, np.int64)
    return {
        "frame": frames[chosen],
        "camera_row": np.asarray(candidates["camera_row"], np.int64)[chosen],
        "lidar_row": np.asarray(candidates["lidar_row"], np.int64)[chosen],
        "score": np.asarray(candidates["score"], float)[chosen],
    }
