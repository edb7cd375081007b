"""Homography estimation and the paper's error metrics.

H (3, 3) maps LiDAR ground-plane points (x, y, 1) [m] to pixels (u, v, 1). Fitting is a normalized
DLT (Hartley) for minimal and batch fits, OpenCV RANSAC for outlier rejection (cv2.RANSAC: the USAC
variants fail on mirrored homographies, det(H) < 0, which this mapping usually is) with OpenCV's
Levenberg-Marquardt refinement of the reprojection error on the inliers.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from calibrefine_cli.errors import DegenerateError


def project(H: np.ndarray, xy: np.ndarray) -> np.ndarray:
    """(N, 2) pixels of LiDAR ground points (N, 2) [m]; rows mapped to infinity become NaN."""
    homogeneous = np.column_stack([xy, np.ones(len(xy))]) @ H.T
    w = homogeneous[:, 2:3]
    with np.errstate(divide="ignore", invalid="ignore"):
        out = homogeneous[:, :2] / w
    out[np.abs(w[:, 0]) < 1e-12] = np.nan
    return out


def projective_depth(H: np.ndarray, xy: np.ndarray) -> np.ndarray:
    """(N,) third homogeneous coordinate h31 x + h32 y + h33 (its sign says which side of the horizon)."""
    return xy @ H[2, :2] + H[2, 2]


def project_in_front(H: np.ndarray, xy: np.ndarray) -> np.ndarray:
    """(N, 2) pixels of LiDAR points (N, 2); points behind the camera (beyond the horizon) become NaN."""
    projected = project(H, xy)
    projected[projective_depth(H, xy) <= 0] = np.nan
    return projected


def oriented(H: np.ndarray, xy: np.ndarray) -> np.ndarray:
    """H scaled so that |H[2, 2]| = 1 and the LiDAR points xy (N, 2) in view have positive projective depth.

    A homography and its negative map points alike; the sign says which side of the horizon is "in
    front". Every H this tool produces is oriented on the pairs it was fitted to, so `projective_depth > 0`
    means "in front of the camera" (H[2, 2] is -1 when the LiDAR origin's ground point lies behind it).
    """
    scale = H[2, 2] if abs(H[2, 2]) > 1e-12 else np.linalg.norm(H)
    out = H / abs(scale)
    return -out if len(xy) and np.median(projective_depth(out, xy)) < 0 else out


def normalized(H: np.ndarray) -> np.ndarray:
    """H scaled so that ||H||_F = 1 and H[2, 2] >= 0 (a canonical representative)."""
    scaled = H / np.linalg.norm(H)
    return scaled if scaled[2, 2] >= 0 else -scaled


def translated(H: np.ndarray, offset: np.ndarray) -> np.ndarray:
    """H (3, 3) followed by an image translation by offset (2,) px, normalized."""
    translation = np.array([[1.0, 0.0, offset[0]], [0.0, 1.0, offset[1]], [0.0, 0.0, 1.0]])
    shifted = translation @ H
    return np.asarray(shifted / abs(shifted[2, 2]))


def _hartley(points: np.ndarray) -> np.ndarray:
    center = points.mean(axis=0)
    spread = np.sqrt(((points - center) ** 2).sum(axis=1)).mean()
    scale = np.sqrt(2) / max(spread, 1e-12)
    return np.array([[scale, 0, -scale * center[0]], [0, scale, -scale * center[1]], [0, 0, 1]])


def dlt(xy: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """Normalized DLT homography from >= 4 pairs: LiDAR (N, 2) [m] -> pixels (N, 2)."""
    if len(xy) < 4:
        raise DegenerateError(f"a homography needs at least 4 pairs, got {len(xy)}")
    source_t, target_t = _hartley(xy), _hartley(uv)
    source = np.column_stack([xy, np.ones(len(xy))]) @ source_t.T
    target = np.column_stack([uv, np.ones(len(uv))]) @ target_t.T
    rows = np.zeros((2 * len(xy), 9))
    rows[0::2, 0:3] = source
    rows[0::2, 6:9] = -target[:, 0:1] * source
    rows[1::2, 3:6] = source
    rows[1::2, 6:9] = -target[:, 1:2] * source
    _, _, vt = np.linalg.svd(rows)
    H = np.linalg.inv(target_t) @ vt[-1].reshape(3, 3) @ source_t
    return H / H[2, 2] if abs(H[2, 2]) > 1e-12 else H


def batched_dlt(xy: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """Many DLT homographies at once: xy (B, P, 2) [m], uv (B, P, 2) pixels, P >= 4 -> H (B, 3, 3).

    One Hartley normalization over all B x P points (the batch shares a frame), then one batched
    eigen-decomposition of the normal matrices.
    Rows that cannot be normalized (H[2, 2] ~ 0) are returned unscaled.
    """
    source_t, target_t = _hartley(xy.reshape(-1, 2)), _hartley(uv.reshape(-1, 2))
    source = np.concatenate([xy, np.ones((*xy.shape[:2], 1))], axis=2) @ source_t.T
    target = np.concatenate([uv, np.ones((*uv.shape[:2], 1))], axis=2) @ target_t.T
    batch, count = xy.shape[:2]
    rows = np.zeros((batch, 2 * count, 9))
    rows[:, 0::2, 0:3] = source
    rows[:, 0::2, 6:9] = -target[:, :, 0:1] * source
    rows[:, 1::2, 3:6] = source
    rows[:, 1::2, 6:9] = -target[:, :, 1:2] * source
    # the null vector of each (2P, 9) system: the eigenvector of its 9 x 9 normal matrix with the smallest
    # eigenvalue (the last right singular vector; 3-4x cheaper than the batched SVD, and well conditioned
    # after the Hartley normalization)
    _, vectors = np.linalg.eigh(np.transpose(rows, (0, 2, 1)) @ rows)
    H = np.linalg.inv(target_t) @ vectors[:, :, 0].reshape(batch, 3, 3) @ source_t
    scale = H[:, 2, 2]
    ok = np.abs(scale) > 1e-12
    H[ok] /= scale[ok, None, None]
    return H


def batched_project(H: np.ndarray, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Project xy (B, P, 2) with H (B, 3, 3): pixels (B, P, 2) and projective depth (B, P)."""
    homogeneous = np.concatenate([xy, np.ones((*xy.shape[:2], 1))], axis=2) @ np.transpose(H, (0, 2, 1))
    depth = homogeneous[:, :, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        pixels = homogeneous[:, :, :2] / depth[:, :, None]
    return pixels, depth


def reprojection_errors(H: np.ndarray, xy: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """(N,) Euclidean distance between H-projected LiDAR points and their pixels; inf if unmappable."""
    distance = np.linalg.norm(project(H, xy) - uv, axis=1)
    return np.where(np.isfinite(distance), distance, np.inf)


def aed(errors: np.ndarray) -> float:
    """Average Euclidean distance (paper Eq. AED), pixels."""
    return float(np.mean(errors)) if len(errors) else float("nan")


def rmse(errors: np.ndarray) -> float:
    """Root mean square Euclidean distance (paper Eq. RMSE), pixels."""
    return float(np.sqrt(np.mean(errors**2))) if len(errors) else float("nan")


def check_spread(
    xy: np.ndarray, uv: np.ndarray, min_spread_m: float = 1.0, min_spread_px: float = 20.0
) -> None:
    """Raise DegenerateError for fewer than 4 pairs, collinear or clustered points."""
    if len(xy) < 4:
        raise DegenerateError(
            f"only {len(xy)} point pairs; a homography needs at least 4 (record more frames with objects)"
        )
    for points, unit, minimum in ((xy, "m", min_spread_m), (uv, "px", min_spread_px)):
        centered = points - points.mean(axis=0)
        singular = np.linalg.svd(centered, compute_uv=False) / np.sqrt(len(points))
        if singular[0] < minimum:
            raise DegenerateError(
                f"the {len(points)} pairs are clustered (spread {singular[0]:.2f} {unit}); they need to cover the view"
            )
        if singular[1] < max(1e-3 * singular[0], minimum * 0.05):
            raise DegenerateError(
                f"the {len(points)} pairs are collinear (spread across the line {singular[1]:.3f} {unit}); "
                "objects moving along one lane cannot fix a homography"
            )


def check_mapping(H: np.ndarray, xy: np.ndarray) -> None:
    """Raise DegenerateError when H sends part of the LiDAR area in view to (or beyond) infinity."""
    if not np.all(np.isfinite(H)):
        raise DegenerateError("the homography has non-finite entries")
    depth = projective_depth(H, xy)
    if np.any(depth <= 0) and np.any(depth >= 0):
        raise DegenerateError(
            "the homography maps part of the matched LiDAR area to infinity (horizon through the data)"
        )
    scale = np.abs(depth)
    if scale.min() < 1e-6 * scale.max():
        raise DegenerateError("the homography is near-singular over the matched LiDAR area")


@dataclass(frozen=True)
class HomographyFit:
    H: np.ndarray  # (3, 3) LiDAR ground (x, y, 1) -> pixels (u, v, 1), oriented: |H[2, 2]| = 1, in-view w > 0
    inliers: np.ndarray  # (N,) bool
    errors: np.ndarray  # (N,) pixels, for every input pair

    @property
    def aed_px(self) -> float:
        return aed(self.errors[self.inliers])

    @property
    def rmse_px(self) -> float:
        return rmse(self.errors[self.inliers])


def fit_homography(
    xy: np.ndarray,
    uv: np.ndarray,
    threshold_px: float = 25.0,
    iterations: int = 5000,
    robust: bool = True,
    seed: int = 0,
    weights: np.ndarray | None = None,
) -> HomographyFit:
    """Robust homography from pairs LiDAR (N, 2) [m] -> pixels (N, 2), with degeneracy checks.

    RANSAC (OpenCV) gives a start and rejects gross outliers; the reprojection error of every pair is
    then minimized with a robust soft-L1 loss (scipy least_squares, scale threshold_px / 2), so that
    real data whose residuals are not a clean inlier/outlier split (lens distortion, biased centers)
    are not fitted to one lucky consensus set. weights (N, 2) in [0, 1] scale each pair's u and v residual in
    that minimization (0: the coordinate is known to be biased, e.g. the v of a box cut by the image's
    bottom). Inliers: pairs within threshold_px of the final H.

    Raises:
        DegenerateError: too few pairs, collinear or clustered points, or a mapping through infinity.
    """
    import cv2

    xy = np.asarray(xy, np.float64)
    uv = np.asarray(uv, np.float64)
    check_spread(xy, uv)
    if robust:
        cv2.setRNGSeed(seed)
        H, mask = cv2.findHomography(xy, uv, cv2.RANSAC, threshold_px, maxIters=iterations, confidence=0.999)
        if H is None:
            raise DegenerateError(f"RANSAC found no homography consistent with {len(xy)} pairs")
        inliers = mask.ravel().astype(bool)
    else:
        H, _ = cv2.findHomography(xy, uv, 0)
        if H is None:
            raise DegenerateError(f"no homography fits the {len(xy)} pairs")
        inliers = np.ones(len(xy), bool)
    if inliers.sum() < 4:
        raise DegenerateError(f"only {int(inliers.sum())} of {len(xy)} pairs agree on a homography")
    check_spread(xy[inliers], uv[inliers])
    H = H / H[2, 2]
    check_mapping(H, xy[inliers])
    if robust:
        refined = _robust_refinement(H, xy, uv, threshold_px / 2, weights)
        errors = reprojection_errors(refined, xy, uv)
        kept = errors <= threshold_px
        try:
            check_spread(xy[kept], uv[kept])
            check_mapping(refined, xy[kept])
            H, inliers = refined, kept
        except DegenerateError:
            pass  # keep the RANSAC solution
    H = oriented(H, xy[inliers])
    return HomographyFit(H, inliers, reprojection_errors(H, xy, uv))


def _projected(parameters: np.ndarray, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(N, 2) pixels and (N, 1) w of LiDAR points (N, 2) m under H = [h0..h7, 1] (8 parameters)."""
    homogeneous = np.column_stack([xy, np.ones(len(xy))]) @ np.append(parameters, 1.0).reshape(3, 3).T
    w = homogeneous[:, 2:3]
    w = np.where(np.abs(w) < 1e-12, 1e-12, w)
    return homogeneous[:, :2] / w, w


def projection_jacobian(parameters: np.ndarray, xy: np.ndarray) -> np.ndarray:
    """(2N, 8) derivative of the projected (u0, v0, u1, v1, ...) pixels by h0..h7 (h8 = 1), analytic:
    u = (h0 x + h1 y + h2) / w, v = (h3 x + h4 y + h5) / w, w = h6 x + h7 y + 1."""
    image, w = _projected(parameters, xy)
    scaled = np.column_stack([xy, np.ones(len(xy))]) / w  # (N, 3): x/w, y/w, 1/w
    matrix = np.zeros((len(xy), 2, 8))
    matrix[:, 0, 0:3] = scaled
    matrix[:, 1, 3:6] = scaled
    matrix[:, :, 6:8] = -image[:, :, None] * scaled[:, None, :2]
    return matrix.reshape(-1, 8)


def ground_jacobian(H: np.ndarray, xy: np.ndarray) -> np.ndarray:
    """(N, 2, 2) derivative of the projected pixels (u, v) by the ground point (x, y), px/m, under H (3, 3) at
    points xy (N, 2) m: du/dx = (h00 - u h20) / w and so on."""
    homogeneous = np.column_stack([xy, np.ones(len(xy))]) @ H.T
    w = homogeneous[:, 2:3]
    image = homogeneous[:, :2] / w
    return (H[None, :2, :2] - image[:, :, None] * H[None, 2:3, :2]) / w[:, :, None]


def _robust_refinement(
    H: np.ndarray, xy: np.ndarray, uv: np.ndarray, scale_px: float, weights: np.ndarray | None = None
) -> np.ndarray:
    """H minimizing the soft-L1 robust sum of reprojection errors over all pairs (each coordinate scaled by
    weights (N, 2), default 1), from a start H; oriented on xy."""
    from scipy.optimize import least_squares

    scale = np.ones(2 * len(xy)) if weights is None else np.asarray(weights, float).ravel()

    def residuals(parameters: np.ndarray) -> np.ndarray:
        return (_projected(parameters, xy)[0] - uv).ravel() * scale

    start = H / H[2, 2]
    solution = least_squares(
        residuals,
        start.ravel()[:8],
        jac=lambda parameters: projection_jacobian(parameters, xy) * scale[:, None],
        loss="soft_l1",
        f_scale=scale_px,
        x_scale="jac",
        max_nfev=200,
    )
    return oriented(np.append(solution.x, 1.0).reshape(3, 3), xy)
