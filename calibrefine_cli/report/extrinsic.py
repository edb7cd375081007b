"""6-DoF extrinsic T_camera_lidar from the ground-plane homography and the camera intrinsics K.

H maps LiDAR (x, y, 1) on the ground z = a x + b y + c to pixels. A ground point is
p = A (x, y, 1) with A = [[1, 0, 0], [0, 1, 0], [a, b, c]], and its pixel is K (R p + t), so

    K^-1 H = lambda (R A + t e3^T):  R a1 = lambda m1,  R a2 = lambda m2,  R a3 + t = lambda m3,

with a_i the columns of A and m_i those of K^-1 H. lambda follows from |R a_i| = |a_i|, its sign
from the ground lying in front of the camera (positive depth), R from an orthogonal Procrustes fit of
(a1, a2, a1 x a2) onto (lambda m1, lambda m2, lambda^2 m1 x m2), and t = lambda m3 - R a3.

Conventions: T_camera_lidar maps LiDAR-frame points into the camera optical frame (REP 103 optical:
x right, y down, z forward), p_camera = R p_lidar + t, metres. The LiDAR frame is the bag's cloud
frame (REP 103 body: x forward, y left, z up, as the sensor reports it).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from calibrefine_cli.errors import InputError


@dataclass(frozen=True)
class Extrinsic:
    T_camera_lidar: np.ndarray  # (4, 4)
    residual: float  # PnP: median reprojection error of its inliers, px; decomposition: relative misfit of R
    method: str = "homography decomposition"
    uncertainty_m: float | None = None  # 90th percentile translation move over frame resamples, m
    uncertainty_deg: float | None = None  # the same for the rotation, degrees
    texture_correlation: float | None = None  # refined on the ground texture: its final correlation

    @property
    def translation(self) -> np.ndarray:
        return self.T_camera_lidar[:3, 3]

    @property
    def quaternion_xyzw(self) -> np.ndarray:
        """(x, y, z, w) unit quaternion of the rotation, w >= 0 (scipy's Rotation)."""
        from scipy.spatial.transform import Rotation

        q = Rotation.from_matrix(self.T_camera_lidar[:3, :3]).as_quat()
        return q if q[3] >= 0 else -q

    @property
    def rpy(self) -> np.ndarray:
        """Fixed-axis roll, pitch, yaw (URDF convention: R = Rz(yaw) Ry(pitch) Rx(roll)), radians."""
        from scipy.spatial.transform import Rotation

        return Rotation.from_matrix(self.T_camera_lidar[:3, :3]).as_euler("xyz")


def pose_difference(T: np.ndarray, reference: np.ndarray) -> tuple[float, float]:
    """How far the pose T (4, 4) is from `reference` (4, 4): translation (m) and rotation angle (deg)."""
    from scipy.spatial.transform import Rotation

    translation = float(np.linalg.norm(T[:3, 3] - reference[:3, 3]))
    rotation = float(np.degrees(Rotation.from_matrix(T[:3, :3] @ reference[:3, :3].T).magnitude()))
    return translation, rotation


def extrinsic_from_homography(
    H: np.ndarray, K: np.ndarray, plane: tuple[float, float, float], in_view_xy: np.ndarray
) -> Extrinsic:
    """T_camera_lidar from H (3, 3), K (3, 3) and the LiDAR-frame ground plane z = a x + b y + c (m).

    in_view_xy (N, 2) [m]: LiDAR ground points the camera sees (e.g. matched object centers); they fix
    the sign of lambda (they must lie in front of the camera).
    """
    K = np.asarray(K, float)
    if K.shape != (3, 3) or not np.all(np.isfinite(K)) or abs(np.linalg.det(K)) < 1e-9:
        raise InputError(
            "camera intrinsics K must be a finite, invertible 3x3 matrix (check the camera_info file)"
        )
    a, b, c = plane
    if abs(c) < 1e-6:
        raise InputError(
            "the ground plane passes through the LiDAR origin (c = 0); the extrinsic is undetermined"
        )
    A = np.array([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [a, b, c]])
    M = np.linalg.inv(K) @ np.asarray(H, float)
    scale = 0.5 * (
        np.linalg.norm(A[:, 0]) / np.linalg.norm(M[:, 0]) + np.linalg.norm(A[:, 1]) / np.linalg.norm(M[:, 1])
    )
    depth = np.column_stack([in_view_xy, np.ones(len(in_view_xy))]) @ np.asarray(H, float)[2]
    if len(depth) == 0 or not np.isfinite(depth).all():
        raise InputError("no in-view LiDAR points to orient the extrinsic; run the refine stage first")
    lam = scale if np.median(depth) > 0 else -scale
    source = np.column_stack([A[:, 0], A[:, 1], np.cross(A[:, 0], A[:, 1])])
    target = np.column_stack([lam * M[:, 0], lam * M[:, 1], np.cross(lam * M[:, 0], lam * M[:, 1])])
    U, _, Vt = np.linalg.svd(target @ source.T)
    R = U @ np.diag([1.0, 1.0, np.linalg.det(U @ Vt)]) @ Vt
    t = lam * M[:, 2] - R @ A[:, 2]
    residual = float(np.linalg.norm(R @ source - target) / np.linalg.norm(target))
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, t
    return Extrinsic(T, residual)


def camera_info_from_yaml(text: str) -> tuple[np.ndarray, np.ndarray, int, int]:
    """K (3, 3), D (k,), width, height from a ROS camera_info YAML (camera_calibration format)."""
    import yaml

    try:
        document = yaml.safe_load(text)
        K = np.array(document["camera_matrix"]["data"], float).reshape(3, 3)
        D = np.array(document.get("distortion_coefficients", {}).get("data", []), float)
        return K, D, int(document.get("image_width", 0)), int(document.get("image_height", 0))
    except (yaml.YAMLError, KeyError, TypeError, ValueError) as error:
        raise InputError(
            f"not a ROS camera_info YAML with camera_matrix.data (9 numbers): {error}"
        ) from error


def _pnp(points: np.ndarray, pixels: np.ndarray, K: np.ndarray, D: np.ndarray, threshold_px: float) -> Any:
    """(T (4, 4), inlier rows) of RANSAC PnP (SQPnP) refined by Levenberg-Marquardt on the inliers, or None."""
    import cv2

    if len(points) < 6:
        return None
    ok, rvec, tvec, inliers = cv2.solvePnPRansac(
        points, pixels, K, D, reprojectionError=threshold_px, iterationsCount=2000, flags=cv2.SOLVEPNP_SQPNP
    )
    if not ok or inliers is None or len(inliers) < 6:
        return None
    rows = np.asarray(inliers, np.int64).ravel()
    rvec, tvec = cv2.solvePnPRefineLM(points[rows], pixels[rows], K, D, rvec, tvec)
    T = np.eye(4)
    T[:3, :3] = cv2.Rodrigues(rvec)[0]
    T[:3, 3] = np.asarray(tvec).ravel()
    return T, rows


def extrinsic_from_pnp(
    points: np.ndarray,
    pixels: np.ndarray,
    frames: np.ndarray,
    K: np.ndarray,
    D: np.ndarray,
    threshold_px: float,
    resamples: int = 20,
    seed: int = 0,
) -> Extrinsic | None:
    """T_camera_lidar from matched LiDAR object centers (N, 3) m and camera box centers (N, 2) px, with K and the
    distortion D: RANSAC PnP (threshold_px), then Levenberg-Marquardt on the inliers. The uncertainty is the 90th
    percentile, over `resamples` bootstrap resamples of the frames (N,), of how far the refit moves (m, deg).
    None when PnP finds no consistent pose."""

    points, pixels = np.asarray(points, np.float64), np.asarray(pixels, np.float64)
    K, D = np.asarray(K, np.float64), np.asarray(D, np.float64)
    found = _pnp(points, pixels, K, D, threshold_px)
    if found is None:
        return None
    T, rows = found
    import cv2

    projected, _ = cv2.projectPoints(points[rows], cv2.Rodrigues(T[:3, :3])[0], T[:3, 3], K, D)
    residual = float(np.median(np.linalg.norm(projected.reshape(-1, 2) - pixels[rows], axis=1)))
    from calibrefine_cli.geometry.sampling import frame_resamples

    moves_m, moves_deg = [], []
    for sample in frame_resamples(np.asarray(frames), resamples, seed):
        refit = _pnp(points[sample], pixels[sample], K, D, threshold_px)
        if refit is None:
            continue
        move_m, move_deg = pose_difference(refit[0], T)
        moves_m.append(move_m)
        moves_deg.append(move_deg)
    return Extrinsic(
        T,
        residual,
        "PnP (RANSAC SQPnP, then Levenberg-Marquardt) on the refine stage's pairs: LiDAR object centers (x, y, z) "
        "and camera box centers, with K and the distortion",
        float(np.percentile(moves_m, 90)) if moves_m else None,
        float(np.percentile(moves_deg, 90)) if moves_deg else None,
    )
