import numpy as np

from calibrefine_cli.config import CoarseConfig
from calibrefine_cli.geometry.homography import project, reprojection_errors
from calibrefine_cli.refine.coarse import coarse_calibration

H_TRUE = np.array([[631.4, -516.0, 1270.5], [109.4, 23.2, 4576.7], [0.52, 0.11, 1.0]])
H_WRONG = H_TRUE @ np.array([[1.0, 0.0, 3.0], [0.0, 1.0, -2.0], [0.0, 0.0, 1.0]])  # 3 m / 2 m off


def pairs(rng: np.random.Generator, count: int, H: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    xy = rng.uniform([8, -20], [45, 20], (count, 2))
    return xy, project(H, xy) + rng.normal(0, 2.0, (count, 2))


def test_coarse_fit_uses_the_confident_matches() -> None:
    """60 true pairs scored 0.99 beside 150 coherent wrong pairs scored 0.6: plain RANSAC follows the wrong
    majority, the min_score fit recovers the true H within 3 px, and its errors still cover all 210 pairs."""
    rng = np.random.default_rng(0)
    good_xy, good_uv = pairs(rng, 60, H_TRUE)
    bad_xy, bad_uv = pairs(rng, 150, H_WRONG)
    xy, uv = np.vstack([good_xy, bad_xy]), np.vstack([good_uv, bad_uv])
    scores = np.r_[np.full(60, 0.99), np.full(150, 0.6)]
    grid = np.stack(np.meshgrid(np.linspace(10, 40, 8), np.linspace(-15, 15, 8)), -1).reshape(-1, 2)
    plain = coarse_calibration(xy, uv, (1920, 1080), CoarseConfig(block_px=40))
    confident = coarse_calibration(xy, uv, (1920, 1080), CoarseConfig(block_px=40), scores)
    assert reprojection_errors(plain.H, grid, project(H_TRUE, grid)).mean() > 20.0
    assert reprojection_errors(confident.H, grid, project(H_TRUE, grid)).mean() < 3.0
    assert len(confident.errors) == 210 and confident.inliers[:60].mean() > 0.95


def test_too_few_confident_matches_fall_back_to_all_pairs() -> None:
    rng = np.random.default_rng(1)
    xy, uv = pairs(rng, 120, H_TRUE)
    scores = np.full(120, 0.6)
    scores[:10] = 0.99  # fewer than min_sampled (32) confident pairs
    result = coarse_calibration(xy, uv, (1920, 1080), CoarseConfig(block_px=40), scores)
    assert np.isin(result.sampled, np.arange(10, 120)).any()
    grid = np.stack(np.meshgrid(np.linspace(10, 40, 8), np.linspace(-15, 15, 8)), -1).reshape(-1, 2)
    assert reprojection_errors(result.H, grid, project(H_TRUE, grid)).mean() < 3.0


def test_centers_of_boxes_cut_by_the_image_border_have_no_weight_across_it() -> None:
    """Near objects' boxes cut by the bottom of an 800 px high image: the visible box's center lies above the
    object's. With no weight on those centers' v (weights) H is within 2.5 px of the truth on a ground grid,
    and closer than a fit that trusts them."""
    rng = np.random.default_rng(2)
    width, height = 1920, 800
    xy = rng.uniform([8, -20], [45, 20], (400, 2))
    uv = project(H_TRUE, xy)
    half = 0.25 * (uv[:, 1] - 250)  # half box height, px: nearer objects (lower in the image) are larger
    seen = (uv[:, 0] > 0) & (uv[:, 0] < width) & (uv[:, 1] > 0) & (uv[:, 1] - half < height - 1)
    xy, uv, half = xy[seen], uv[seen], half[seen]
    boxes = np.column_stack([uv[:, 0] - 0.6 * half, uv[:, 1] - half, uv[:, 0] + 0.6 * half, uv[:, 1] + half])
    boxes = np.clip(boxes, 0, [width - 1, height - 1, width - 1, height - 1])
    centers = np.column_stack([boxes[:, [0, 2]].mean(1), boxes[:, [1, 3]].mean(1)]) + rng.normal(
        0, 2, uv.shape
    )
    cut_u = (boxes[:, 0] <= 2) | (boxes[:, 2] >= width - 3)
    cut_v = boxes[:, 3] >= height - 3
    assert 20 <= cut_v.sum() <= len(cut_v) // 3
    weights = np.column_stack([~cut_u, ~cut_v]).astype(float)
    grid = np.stack(np.meshgrid(np.linspace(10, 40, 8), np.linspace(-15, 15, 8)), -1).reshape(-1, 2)

    def grid_error(center_weights: np.ndarray | None) -> float:
        H = coarse_calibration(
            xy, centers, (width, height), CoarseConfig(block_px=40), None, center_weights
        ).H
        return float(reprojection_errors(H, grid, project(H_TRUE, grid)).mean())

    trusted, weighted = grid_error(None), grid_error(weights)
    assert weighted < 2.5 and weighted < 0.6 * trusted


def test_confident_matches_on_one_line_fall_back_to_all_pairs() -> None:
    """40 confident pairs of one object driving along a lane (collinear, a min_score fit of them is degenerate)
    beside 120 pairs spread over the view scored lower: the fit uses all pairs instead of failing, within 3 px."""
    rng = np.random.default_rng(3)
    xy, uv = pairs(rng, 120, H_TRUE)
    lane = np.column_stack([np.linspace(10, 40, 40), np.full(40, 2.0)])
    xy, uv = np.vstack([lane, xy]), np.vstack([project(H_TRUE, lane), uv])
    scores = np.r_[np.full(40, 0.99), np.full(120, 0.6)]
    result = coarse_calibration(xy, uv, (1920, 1080), CoarseConfig(block_px=40), scores)
    assert np.isin(result.sampled, np.arange(40, 160)).any()
    grid = np.stack(np.meshgrid(np.linspace(10, 40, 8), np.linspace(-15, 15, 8)), -1).reshape(-1, 2)
    assert reprojection_errors(result.H, grid, project(H_TRUE, grid)).mean() < 3.0


def test_confident_matches_of_one_object_in_a_few_blocks_fall_back_to_all_pairs() -> None:
    """40 confident pairs of one car in one place (a 6 x 2 m patch, 4 blocks of the image) beside 150 pairs
    spread over the view scored lower: a fit of the patch alone is wrong elsewhere, so the fit uses all pairs,
    within 3 px (min_sampled 4, which the patch fills, keeps the patch's fit, far off)."""
    rng = np.random.default_rng(4)
    xy, uv = pairs(rng, 150, H_TRUE)
    patch = rng.uniform([28, 4], [34, 6], (40, 2))
    patch_uv = project(H_TRUE, patch) + rng.normal(0, 2.0, (40, 2))
    xy, uv = np.vstack([patch, xy]), np.vstack([patch_uv, uv])
    scores = np.r_[np.full(40, 0.99), np.full(150, 0.6)]
    grid = np.stack(np.meshgrid(np.linspace(10, 40, 8), np.linspace(-15, 15, 8)), -1).reshape(-1, 2)
    result = coarse_calibration(xy, uv, (1920, 1080), CoarseConfig(block_px=40), scores)
    assert reprojection_errors(result.H, grid, project(H_TRUE, grid)).mean() < 3.0
    kept = coarse_calibration(xy, uv, (1920, 1080), CoarseConfig(block_px=40, min_sampled=4), scores)
    assert reprojection_errors(kept.H, grid, project(H_TRUE, grid)).mean() > 20.0
