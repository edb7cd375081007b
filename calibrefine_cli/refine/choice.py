"""The honest stage choice: every stage's H scored on the same evidence, and the result is the best one.

A stage's own AED is measured on the pairs that stage matched, so a stage that matches fewer pairs looks better.
Here every H is scored by the iterative stage's fair score (`refine.iterative.fair_score`) on the same frames, the
frames the final H holds for (the refine stage's last segment): the truncated mean over every camera box of
those frames of its matched distance, an unmatched box counting the cap. Matching less never helps. A later stage
replaces an earlier one unless it is clearly worse: its score at least `MARGIN` (2 %) higher, and higher in at least
95 % of 400 paired bootstrap resamples of the frames. The score is agreement with the detections (box centers),
not with the ground contact points a calibration should map, so a fraction of a percent says nothing about
accuracy: on a 300-sweep bag the iterative H scored 0.3 % worse than the coarse one, consistently over frames,
while its truth-pair AED was 2 % better (11.85 against 12.10 px). The README sample's two once-degraded iterative
stages (truth-pair AED 12.11 -> 15.98 and 12.67 -> 20.20 px, from false decalibration flags) scored 2.3 % and 4.9 %
worse than their coarse H, which is then the result. Beside the score, each H gets the share of camera boxes
it matches within the gate and the image coverage of those matches (the share of image cells, 1/8 of the image
width square, holding one).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from calibrefine_cli.geometry.homography import reprojection_errors
from calibrefine_cli.io.detections import DetectionSet
from calibrefine_cli.refine.iterative import frame_matches

COVERAGE_CELLS = 8  # image cells across the width for the coverage measure
MARGIN = 0.02  # a later stage's score this much higher (relative) can make it the worse one


@dataclass(frozen=True)
class StageScore:
    score_px: float  # fair truncated mean over every camera box of the scored frames, pixels
    matched_boxes: int  # camera boxes matched within the gate
    matched_share: float  # of all camera boxes of the scored frames
    coverage: float  # share of image cells (COVERAGE_CELLS across) that hold a matched box
    frame_totals: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))  # (F, 2): truncated sum, boxes

    def to_dict(self) -> dict[str, float | int]:
        return {
            "score_px": self.score_px,
            "matched_boxes": self.matched_boxes,
            "matched_share": self.matched_share,
            "coverage": self.coverage,
        }


def score_stage(
    H: np.ndarray, det: DetectionSet, frames: list[int], gate_px: float, cap_px: float
) -> StageScore:
    """The common scores of one H on `frames` (gate and cap in pixels, at this image's width)."""
    width, height = det.image_size
    cell = width / COVERAGE_CELLS
    columns, rows = COVERAGE_CELLS, max(int(np.ceil(height / cell)), 1)
    occupied = np.zeros((rows, columns), bool)
    matched = boxes = 0
    totals = np.zeros((len(frames), 2))
    for index, frame in enumerate(frames):
        camera_rows, lidar_rows = det.camera_rows[frame], det.lidar_rows[frame]
        boxes += len(camera_rows)
        uv = det.camera_uv[camera_rows]
        lidar_index, camera_index = frame_matches(H, det.lidar_xy[lidar_rows], uv, gate_px)
        distances = np.full(len(camera_rows), cap_px)
        if len(camera_index):
            distances[camera_index] = np.minimum(
                reprojection_errors(H, det.lidar_xy[lidar_rows][lidar_index], uv[camera_index]), cap_px
            )
        totals[index] = distances.sum(), len(camera_rows)
        matched += len(camera_index)
        if len(camera_index):
            places = uv[camera_index]
            column = np.clip((places[:, 0] // cell).astype(int), 0, columns - 1)
            row = np.clip((places[:, 1] // cell).astype(int), 0, rows - 1)
            occupied[row, column] = True
    return StageScore(
        float(totals[:, 0].sum() / totals[:, 1].sum()) if boxes else float("inf"),
        matched,
        matched / boxes if boxes else 0.0,
        float(occupied.mean()),
        totals,
    )


def worse_with_confidence(
    later: StageScore, earlier: StageScore, resamples: int = 400, seed: int = 0
) -> bool:
    """Whether `later` scores at least MARGIN higher than `earlier`, and higher in at least 95 % of paired bootstrap
    resamples of the frames."""
    if later.score_px <= (1.0 + MARGIN) * earlier.score_px:
        return False
    frames = len(later.frame_totals)
    if frames == 0 or len(earlier.frame_totals) != frames:
        return True
    picks = np.random.default_rng(seed).integers(0, frames, (resamples, frames))
    boxes = later.frame_totals[picks, 1].sum(axis=1)
    gap = (
        later.frame_totals[picks, 0].sum(axis=1) - earlier.frame_totals[picks, 0].sum(axis=1)
    ) / np.maximum(boxes, 1)
    return bool(np.mean(gap > 0) >= 0.95)


def choose_stage(scores: dict[str, StageScore], order: list[str]) -> str:
    """The result among the stages of `order` (earliest first): each later stage replaces the one chosen so far
    unless it is worse with confidence (`worse_with_confidence`)."""
    best = order[0]
    for stage in order[1:]:
        if stage in scores and not worse_with_confidence(scores[stage], scores[best]):
            best = stage
    return best
