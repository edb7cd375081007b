import numpy as np

from calibrefine_cli.config import RefineConfig
from calibrefine_cli.geometry.homography import project, reprojection_errors
from calibrefine_cli.match.frames import DetectionSet
from calibrefine_cli.refine.iterative import iterative_refinement
from tests.detections import detection_set

H_TRUE = np.array([[631.4, -516.0, 1270.5], [109.4, 23.2, 4576.7], [0.52, 0.11, 1.0]])


def synthetic(
    frames: int, rng: np.random.Generator, bump_frame: int | None = None, bump_px: float = 0.0
) -> DetectionSet:
    uv_all: list[np.ndarray] = []
    xy_all: list[np.ndarray] = []
    for frame in range(frames):
        xy = rng.uniform([6, -25], [50, 25], (14, 2))
        uv = project(H_TRUE, xy)
        inside = (uv[:, 0] > 0) & (uv[:, 0] < 1920) & (uv[:, 1] > 0) & (uv[:, 1] < 1080)
        uv = uv[inside] + rng.normal(0, 2.0, (inside.sum(), 2))
        if bump_frame is not None and frame >= bump_frame:
            uv = uv + np.array([bump_px, 0.0])
        extra = rng.uniform([0, 0], [1920, 1080], (2, 2))  # camera-only objects
        uv = np.vstack([uv, extra])
        xy_all.append(xy)
        uv_all.append(uv)
    return detection_set(uv_all, xy_all)


def truth_aed(H: np.ndarray) -> float:
    grid = np.stack(np.meshgrid(np.linspace(8, 45, 12), np.linspace(-20, 20, 12)), -1).reshape(-1, 2)
    uv = project(H_TRUE, grid)
    inside = (uv[:, 0] > 0) & (uv[:, 0] < 1920) & (uv[:, 1] > 0) & (uv[:, 1] < 1080)
    return float(reprojection_errors(H, grid[inside], uv[inside]).mean())


def test_algorithm_1_improves_a_perturbed_coarse_matrix() -> None:
    det = synthetic(300, np.random.default_rng(0))
    perturbed = H_TRUE @ np.array([[1.01, 0.004, 0.15], [-0.003, 0.99, 0.1], [0.0, 0.0, 1.0]])
    before = truth_aed(perturbed)
    result = iterative_refinement(det, perturbed, RefineConfig(interval_frames=50))
    after = truth_aed(result.H)
    assert before > 8.0 and after < 0.3 * before and after < 1.5
    assert any(row["updated"] for row in result.evolution)
    assert not result.flags


def test_bump_is_flagged_and_recovered() -> None:
    det = synthetic(400, np.random.default_rng(1), bump_frame=150, bump_px=12.0)
    result = iterative_refinement(det, H_TRUE, RefineConfig(interval_frames=100))
    assert len(result.flags) == 1
    flag = result.flags[0]
    assert 150 <= flag["flagged_frame"] <= 200
    assert 0 <= flag["reconverged_frame"] <= 350
    bumped = np.array([[1, 0, 12.0], [0, 1, 0], [0, 0, 1]]) @ H_TRUE
    grid = np.stack(np.meshgrid(np.linspace(8, 45, 10), np.linspace(-20, 20, 10)), -1).reshape(-1, 2)
    uv = project(bumped, grid)
    inside = (uv[:, 0] > 0) & (uv[:, 0] < 1920) & (uv[:, 1] > 0) & (uv[:, 1] < 1080)
    assert reprojection_errors(result.H, grid[inside], uv[inside]).mean() < 2.5
