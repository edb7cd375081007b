"""Coarse calibration: RANSAC over the matched centers, block-based sampling, final fit."""

from __future__ import annotations

import contextlib
from dataclasses import dataclass

import numpy as np

from calibrefine_cli.config import CoarseConfig
from calibrefine_cli.errors import DegenerateError
from calibrefine_cli.geometry.homography import (
    HomographyFit,
    aed,
    fit_homography,
    reprojection_errors,
    rmse,
)
from calibrefine_cli.geometry.sampling import block_sample


@dataclass(frozen=True)
class CoarseResult:
    H: np.ndarray
    inliers: np.ndarray  # (N,) bool over the matched pairs
    sampled: np.ndarray  # indices of the block-sampled inliers the final fit used
    errors: np.ndarray  # (N,) px for every matched pair under H

    def metrics(self) -> dict[str, float]:
        return {
            "aed_px": aed(self.errors[self.inliers]),
            "rmse_px": rmse(self.errors[self.inliers]),
            "aed_all_pairs_px": aed(self.errors),
            "pairs": len(self.errors),
            "inliers": int(self.inliers.sum()),
            "sampled": len(self.sampled),
        }


def coarse_calibration(
    xy: np.ndarray,
    uv: np.ndarray,
    image_size: tuple[int, int],
    config: CoarseConfig,
    scores: np.ndarray | None = None,
    weights: np.ndarray | None = None,
) -> CoarseResult:
    """H from matched pairs LiDAR (N, 2) [m] -> pixels (N, 2): RANSAC, block sampling of inliers, refit.

    Only pairs whose match score (N,) reaches `min_score` enter the fit (all pairs when fewer than
    `min_sampled` do, when those alone cannot fix H, or when their inliers fill fewer than `min_sampled` blocks); errors and inliers cover every pair. weights (N, 2) scale each pair's u and v in the
    robust refinement (`fit_homography`; 0 for a center coordinate the image border biases). Block sampling keeps one inlier per block on
    every (stride + 1)-th block; when that leaves fewer than `min_sampled` pairs it keeps every block,
    and when even that is too few it uses all inliers.
    """
    weight = np.ones((len(xy), 2)) if weights is None else np.asarray(weights, float)

    def ransac(index: np.ndarray) -> HomographyFit:
        return fit_homography(
            xy[index], uv[index], config.ransac_threshold_px, config.ransac_iterations, weights=weight[index]
        )

    first: HomographyFit | None = None
    if scores is not None and config.min_score > 0:
        confident = np.flatnonzero(np.asarray(scores) >= config.min_score)
        if len(confident) >= config.min_sampled:
            # the confident matches alone may not fix H (one object's repeated pairs on a line, or wrong matches
            # that put the horizon through the data): then all pairs, as when too few are confident
            with contextlib.suppress(DegenerateError):
                fit_index, first = confident, ransac(confident)
            # nor may they stand for the view when they fill a few blocks of it: their H is extrapolated over the
            # rest (one car's 35 matches in one block, seed 1203 with 4 objects, fitted an H 2,300 px off elsewhere)
            if first is not None and _confined(uv[confident[first.inliers]], image_size, config):
                first = None
    if first is None:
        fit_index = np.arange(len(xy))
        first = ransac(fit_index)
    inlier_index = fit_index[first.inliers]
    sampled = inlier_index[block_sample(uv[inlier_index], image_size, config.block_px, config.block_stride)]
    if len(sampled) < config.min_sampled and config.block_stride > 0:
        # too few pairs after skipping blocks: keep every block instead (spread still evened out)
        sampled = inlier_index[block_sample(uv[inlier_index], image_size, config.block_px, 0)]
    if len(sampled) < config.min_sampled:
        sampled = inlier_index
    if len(sampled) >= 8:
        try:
            final = fit_homography(
                xy[sampled],
                uv[sampled],
                config.ransac_threshold_px,
                config.ransac_iterations,
                weights=weight[sampled],
            )
            H = final.H
        except Exception:
            H = first.H
    else:
        sampled, H = inlier_index, first.H
    errors = reprojection_errors(H, xy, uv)
    return CoarseResult(H, errors <= config.ransac_threshold_px, sampled, errors)


def _confined(uv: np.ndarray, image_size: tuple[int, int], config: CoarseConfig) -> bool:
    """Whether camera points (N, 2) px fill fewer than `min_sampled` blocks of the image."""
    return len(block_sample(uv, image_size, config.block_px, 0)) < config.min_sampled
