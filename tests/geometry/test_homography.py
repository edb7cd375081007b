import numpy as np
import pytest

from calibrefine_cli.errors import DegenerateError
from calibrefine_cli.geometry.homography import dlt, fit_homography, project, reprojection_errors
from calibrefine_cli.geometry.sampling import block_sample, greedy_match, match_points

H_TRUE = np.array([[631.4, -516.0, 1270.5], [109.4, 23.2, 4576.7], [0.52, 0.11, 1.0]])


def plausible_pairs(rng: np.random.Generator, count: int) -> tuple[np.ndarray, np.ndarray]:
    xy = rng.uniform([5, -20], [45, 20], (count * 3, 2))
    uv = project(H_TRUE, xy)
    inside = (uv[:, 0] > 0) & (uv[:, 0] < 1920) & (uv[:, 1] > 0) & (uv[:, 1] < 1080)
    return xy[inside][:count], uv[inside][:count]


def test_dlt_recovers_exact_homography() -> None:
    xy, uv = plausible_pairs(np.random.default_rng(0), 30)
    H = dlt(xy, uv)
    assert np.abs(reprojection_errors(H, xy, uv)).max() < 1e-6


def test_ransac_round_trip_with_noise_and_outliers() -> None:
    rng = np.random.default_rng(1)
    xy, uv = plausible_pairs(rng, 200)
    noisy = uv + rng.normal(0, 2.0, uv.shape)
    outliers = rng.choice(len(uv), 60, replace=False)
    noisy[outliers] = rng.uniform([0, 0], [1920, 1080], (60, 2))
    fit = fit_homography(xy, noisy, threshold_px=8.0)
    clean = np.setdiff1d(np.arange(len(uv)), outliers)
    # recovered within 2.5 px (noise sigma 2 px) of the true projection over the clean points
    assert np.mean(reprojection_errors(fit.H, xy[clean], uv[clean])) < 2.5
    assert fit.inliers[outliers].mean() < 0.1


@pytest.mark.parametrize(
    "case, message",
    [("few", "at least 4"), ("collinear", "collinear"), ("clustered", "clustered")],
)
def test_degenerate_inputs_raise(case: str, message: str) -> None:
    rng = np.random.default_rng(2)
    if case == "few":
        xy, uv = plausible_pairs(rng, 3)
    elif case == "collinear":
        xy = np.column_stack([np.linspace(10, 40, 20), np.full(20, 3.0)])
        uv = project(H_TRUE, xy)
    else:
        xy = rng.normal([20, 0], 0.05, (20, 2))
        uv = project(H_TRUE, xy)
    with pytest.raises(DegenerateError, match=message):
        fit_homography(xy, uv)


def test_mapping_through_infinity_is_rejected() -> None:
    rng = np.random.default_rng(3)
    xy = rng.uniform([-30, -30], [30, 30], (40, 2))  # spans both sides of the horizon line of H_TRUE
    uv = project(H_TRUE, xy)
    with pytest.raises(DegenerateError):
        fit_homography(xy, uv, robust=False)


def test_block_sampling_keeps_one_pair_per_block_nearest_center() -> None:
    pixels = np.array([[10, 10], [40, 45], [60, 70], [150, 20], [190, 190], [120, 120]], float)
    kept = block_sample(pixels, (200, 200), 100, stride=0)
    blocks = {(int(p[0] // 100), int(p[1] // 100)) for p in pixels[kept]}
    assert len(blocks) == len(kept) == 3
    assert 1 in kept  # (40, 45) is nearest to (50, 50)
    assert set(block_sample(pixels, (200, 200), 100, stride=1).tolist()) == {1}


def test_greedy_matching_leaves_unmatchable_objects_unmatched() -> None:
    projected = np.array([[100.0, 100.0], [500.0, 500.0], [900.0, 100.0]])
    camera = np.array([[104.0, 98.0], [505.0, 497.0]])
    pairs = match_points(projected, camera, gate_px=20.0)
    assert sorted(pairs) == [(0, 0), (1, 1)]
    cost = np.array([[1.0, 2.0], [1.5, 50.0]])
    assert greedy_match(cost, gate=10.0) == [(0, 0)]  # greedy, not Hungarian: row 1 stays unmatched


def test_projection_jacobian_matches_finite_differences() -> None:
    from calibrefine_cli.geometry.homography import _projected, projection_jacobian

    xy, _ = plausible_pairs(np.random.default_rng(4), 25)
    parameters = (H_TRUE / H_TRUE[2, 2]).ravel()[:8]
    analytic = projection_jacobian(parameters, xy)
    numeric = np.zeros_like(analytic)
    for k in range(8):
        step = 1e-6 * max(1.0, abs(parameters[k]))
        high, low = parameters.copy(), parameters.copy()
        high[k] += step
        low[k] -= step
        numeric[:, k] = ((_projected(high, xy)[0] - _projected(low, xy)[0]) / (2 * step)).ravel()
    np.testing.assert_allclose(analytic, numeric, rtol=1e-5, atol=1e-6 * np.abs(numeric).max())


def test_block_balance_weights_give_every_occupied_block_the_same_total() -> None:
    from calibrefine_cli.geometry.sampling import block_balance_weights

    rng = np.random.default_rng(6)
    busy = rng.uniform([0, 0], [40, 40], (30, 2))  # 30 pairs in one 40 px block (a busy lane)
    quiet = np.array([[100.0, 100.0], [300.0, 20.0], [1919.0, 1079.0]])  # one pair each in three others
    weights = block_balance_weights(np.vstack([busy, quiet]), (1920, 1080), 40)
    np.testing.assert_allclose(weights[:30], 1 / 30)
    np.testing.assert_allclose(weights[30:], 1.0)
    np.testing.assert_allclose(block_balance_weights(quiet, (1920, 1080), 0), 1.0)  # 0: equal weights


def test_ground_jacobian_matches_finite_differences() -> None:
    from calibrefine_cli.geometry.homography import ground_jacobian, project

    xy = np.array([[10.0, -5.0], [30.0, 12.0], [45.0, 0.5]])
    step = 1e-5
    numeric = np.stack(
        [(project(H_TRUE, xy + step * e) - project(H_TRUE, xy - step * e)) / (2 * step) for e in np.eye(2)],
        axis=-1,
    )  # (N, 2 pixels, 2 ground axes)
    np.testing.assert_allclose(ground_jacobian(H_TRUE, xy), numeric, rtol=1e-6)
