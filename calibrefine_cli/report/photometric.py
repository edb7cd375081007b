"""Refine T_camera_lidar on the points themselves: the LiDAR's ground intensity against the camera's background.

Lane markings, tar seams, manhole covers and kerbs are bright or dark alike in the LiDAR's intensity and in the
image. With the ground points of many sweeps pooled and the camera's background (the per-pixel median of undistorted
grey frames, which removes the traffic), the extrinsic that maximizes the correlation between each point's intensity
and the grey value at its projection is the one where the two textures overlap (the idea of livox_camera_calib's
edge alignment and of koide3's mutual information, on the ground texture). The search is coarse to fine (the
background blurred by 6, 3 and 1.5 px at 1920 px width) with Powell's method over a 6-vector (rotation vector,
translation) started from PnP. Its uncertainty: the 90th percentile, over bootstrap resamples of the sweeps the
points come from, of how far the fine search moves; the report states at least `shift_moves` of a pixel, what the
texture cannot tell apart.

Conventions as in `report/extrinsic.py`: p_camera = R p_lidar + t, metres; pixels of the undistorted image, K.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

# blur of the background per search level, pixels at 1920 px width (coarse to fine)
BLUR_LEVELS_PX = (6.0, 3.0, 1.5)
# scale of the search variables: one unit is this much rotation (rad) / translation (m)
ROTATION_UNIT_RAD, TRANSLATION_UNIT_M = 0.002, 0.05
# Powell starts per blur level at most
RESTARTS = 3
# a refinement that gains less correlation than this over its start, or ends below MIN_CORRELATION, is not used
MIN_GAIN, MIN_CORRELATION = 0.02, 0.15
# ROS camera_info distortion models that OpenCV's fisheye module undistorts
FISHEYE_MODELS = ("equidistant", "fisheye")


@dataclass(frozen=True)
class GroundTexture:
    """What the search compares: LiDAR ground points with their intensity, and the camera's background."""

    points: np.ndarray  # (N, 3) float64, LiDAR frame, m
    intensity: np.ndarray  # (N,) float64, the sensor's units
    sweeps: np.ndarray  # (N,) int64, the sweep each point came from
    background: np.ndarray  # (H, W) float32, undistorted grey background, 0-255


@dataclass(frozen=True)
class TextureFit:
    T_camera_lidar: np.ndarray  # (4, 4)
    correlation_start: float  # Pearson correlation of intensity and grey at the start (finest blur)
    correlation: float  # the same at the result
    uncertainty_m: float | None  # 90th percentile translation move over sweep resamples, m
    uncertainty_deg: float | None  # the same for the rotation, degrees

    @property
    def improved(self) -> bool:
        """Whether the texture settled the extrinsic (else keep the start)."""
        return self.correlation >= MIN_CORRELATION and self.correlation - self.correlation_start >= MIN_GAIN


def _compose(T: np.ndarray, step: np.ndarray) -> np.ndarray:
    """T moved by a scaled 6-vector: rotation vector (ROTATION_UNIT_RAD) applied on the left, translation added."""
    from scipy.spatial.transform import Rotation

    moved = np.eye(4)
    moved[:3, :3] = Rotation.from_rotvec(step[:3] * ROTATION_UNIT_RAD).as_matrix() @ T[:3, :3]
    moved[:3, 3] = T[:3, 3] + step[3:] * TRANSLATION_UNIT_M
    return moved


def correlation(
    T: np.ndarray,
    points: np.ndarray,
    intensity: np.ndarray,
    image: np.ndarray,
    K: np.ndarray,
    weights: np.ndarray | None = None,
) -> float:
    """Weighted Pearson correlation of intensity (N,) and the grey of `image` (H, W) float32 at the pinhole
    projections of points (N, 3) through K and T; points behind the camera or outside the image do not count."""
    import cv2

    camera = points @ T[:3, :3].T + T[:3, 3]
    depth = camera[:, 2]
    front = depth > 0.5
    pixels = (camera[front] / depth[front, None]) @ K.T
    height, width = image.shape
    inside = (
        (pixels[:, 0] >= 0) & (pixels[:, 0] <= width - 1) & (pixels[:, 1] >= 0) & (pixels[:, 1] <= height - 1)
    )
    if inside.sum() < 100:
        return -1.0
    u, v = pixels[inside, 0].astype(np.float32), pixels[inside, 1].astype(np.float32)
    # cv2.remap reads a map of at most 32767 columns: sample in rows of 4096
    count = len(u)
    rows = -(-count // 4096)
    padded = rows * 4096
    map_u = np.zeros(padded, np.float32)
    map_v = np.zeros(padded, np.float32)
    map_u[:count], map_v[:count] = u, v
    grey = cv2.remap(
        image,
        map_u.reshape(rows, 4096),
        map_v.reshape(rows, 4096),
        cv2.INTER_LINEAR,
        borderMode=cv2.BORDER_REPLICATE,
    ).ravel()[:count]
    values = intensity[front][inside]
    weight = np.ones(count) if weights is None else weights[front][inside]
    total = weight.sum()
    if total <= 0:
        return -1.0
    centred_grey = grey - (weight * grey).sum() / total
    centred_values = values - (weight * values).sum() / total
    spread = np.sqrt((weight * centred_grey**2).sum() * (weight * centred_values**2).sum())
    return float((weight * centred_grey * centred_values).sum() / spread) if spread > 0 else -1.0


def _blurred(background: np.ndarray, sigma_px: float) -> np.ndarray:
    import cv2

    return np.asarray(cv2.GaussianBlur(background, (0, 0), sigma_px), np.float32)


def _search(
    T: np.ndarray,
    texture: GroundTexture,
    K: np.ndarray,
    images: list[np.ndarray],
    weights: np.ndarray | None,
) -> np.ndarray:
    """T after Powell's method on each blurred image in turn (coarse to fine); on each, Powell starts again from
    its result (fresh directions: the optimum lies on a long, flat ridge) until a start gains less than 1e-4, at
    most RESTARTS times."""
    from scipy.optimize import minimize

    for image in images:
        best = -correlation(T, texture.points, texture.intensity, image, K, weights)
        for _ in range(RESTARTS):
            found = minimize(
                lambda step, image=image, start=T: (
                    -correlation(_compose(start, step), texture.points, texture.intensity, image, K, weights)
                ),
                np.zeros(6),
                method="Powell",
                options={"xtol": 0.05, "ftol": 1e-5, "maxfev": 1500},
            )
            T = _compose(T, np.asarray(found.x, float))
            gained, best = best - float(found.fun), float(found.fun)
            if gained < 1e-4:
                break
    return T


def _pixels(T: np.ndarray, points: np.ndarray, K: np.ndarray) -> np.ndarray:
    """(N, 2) pinhole projections of points (N, 3) in front of the camera, pixels."""
    camera = points @ T[:3, :3].T + T[:3, 3]
    return np.asarray((camera[:, :2] / camera[:, 2:3]) * K[[0, 1], [0, 1]] + K[:2, 2])


def shift_moves(T: np.ndarray, points: np.ndarray, K: np.ndarray, shift_px: float) -> tuple[float, float]:
    """The largest translation (m) and rotation (deg) of T (4, 4) that moves the projections of points (N, 3)
    by shift_px RMS: what a texture aligned to shift_px cannot tell apart (from the mean of J^T J over the
    points, J the (2, 6) derivative of a pixel by the scaled 6-vector). Its largest part is usually a turn traded
    against a move along the ground (nearly the same picture of a plane)."""
    base = _pixels(T, points, K)
    step = 1e-3
    columns = [(_pixels(_compose(T, step * np.eye(6)[axis]), points, K) - base) / step for axis in range(6)]
    J = np.stack(columns, axis=-1)  # (N, 2, 6)
    information = np.einsum("nki,nkj->ij", J, J) / len(points)
    covariance = np.linalg.pinv(information) * shift_px**2
    rotation = np.sqrt(max(np.linalg.eigvalsh(covariance[:3, :3]).max(), 0.0)) * ROTATION_UNIT_RAD
    translation = np.sqrt(max(np.linalg.eigvalsh(covariance[3:, 3:]).max(), 0.0)) * TRANSLATION_UNIT_M
    return float(translation), float(np.degrees(rotation))


def refine_on_texture(
    T_start: np.ndarray, texture: GroundTexture, K: np.ndarray, resamples: int = 4, seed: int = 0
) -> TextureFit:
    """The extrinsic (4, 4) whose projection of the ground points best matches intensity to grey, from T_start
    (e.g. PnP), with K (3, 3) of the undistorted background; the uncertainty from `resamples` bootstrap resamples
    of the sweeps, each searched again at the finest blur from the result."""
    from calibrefine_cli.geometry.sampling import frame_resamples
    from calibrefine_cli.report.extrinsic import pose_difference

    width = texture.background.shape[1]
    images = [_blurred(texture.background, sigma * width / 1920.0) for sigma in BLUR_LEVELS_PX]
    start = correlation(T_start, texture.points, texture.intensity, images[-1], K)
    T = _search(np.asarray(T_start, float), texture, K, images, None)
    end = correlation(T, texture.points, texture.intensity, images[-1], K)
    moves_m, moves_deg = [], []
    for sample in frame_resamples(texture.sweeps, resamples, seed):
        weights = np.bincount(sample, minlength=len(texture.sweeps)).astype(np.float64)
        refit = _search(T, texture, K, images[-1:], weights)
        move_m, move_deg = pose_difference(refit, T)
        moves_m.append(move_m)
        moves_deg.append(move_deg)
    return TextureFit(
        T,
        start,
        end,
        float(np.percentile(moves_m, 90)) if moves_m else None,
        float(np.percentile(moves_deg, 90)) if moves_deg else None,
    )


def ground_texture(
    clouds: list[np.ndarray],
    images: list[np.ndarray],
    plane: tuple[float, float, float],
    K: np.ndarray,
    D: np.ndarray,
    T_start: np.ndarray,
    distortion_model: str = "plumb_bob",
    max_points: int = 40000,
    band_m: float = 0.15,
    seed: int = 0,
) -> GroundTexture | None:
    """The search's input from sweeps (each (N, >= 4) x, y, z [m], intensity) and camera frames (each (H, W, 3)
    uint8 BGR) of a static camera: the points within band_m of the ground z = a x + b y + c that T_start (4, 4)
    projects into the image (at most max_points, drawn with `seed`), and the median of the frames undistorted by
    (K, D) of `distortion_model` (ROS names; "equidistant" is OpenCV's fisheye). None when the clouds carry no
    intensity variation or too few ground points are in view."""
    import cv2

    K, D = np.asarray(K, np.float64), np.asarray(D, np.float64)
    a, b, c = plane
    height, width = images[0].shape[:2]
    chosen_points, chosen_intensity, chosen_sweeps = [], [], []
    for sweep, cloud in enumerate(clouds):
        cloud = np.asarray(cloud, np.float64)
        if cloud.shape[1] < 4 or len(cloud) == 0:
            continue
        finite = np.isfinite(cloud[:, :4]).all(axis=1)
        ground = finite & (np.abs(cloud[:, 2] - (a * cloud[:, 0] + b * cloud[:, 1] + c)) < band_m)
        points = cloud[ground, :3]
        front = points @ T_start[2, :3] + T_start[2, 3] > 1.0
        pixels = np.zeros((len(points), 2))
        pixels[front] = _pixels(T_start, points[front], K)
        margin_u, margin_v = 0.03 * width, 0.03 * height
        inside = (
            front
            & (pixels[:, 0] > margin_u)
            & (pixels[:, 0] < width - margin_u)
            & (pixels[:, 1] > margin_v)
            & (pixels[:, 1] < height - margin_v)
        )
        chosen_points.append(points[inside])
        chosen_intensity.append(cloud[ground, 3][inside])
        chosen_sweeps.append(np.full(int(inside.sum()), sweep, np.int64))
    if not chosen_points:
        return None
    points = np.concatenate(chosen_points)
    intensity = np.concatenate(chosen_intensity)
    sweeps = np.concatenate(chosen_sweeps)
    if len(points) < 2000 or np.std(intensity) <= 1e-6 * max(1.0, float(np.abs(intensity).max())):
        return None
    if len(points) > max_points:
        keep = np.sort(np.random.default_rng(seed).choice(len(points), max_points, replace=False))
        points, intensity, sweeps = points[keep], intensity[keep], sweeps[keep]
    if distortion_model in FISHEYE_MODELS:
        map_x, map_y = cv2.fisheye.initUndistortRectifyMap(
            K, D[:4], np.eye(3), K, (width, height), cv2.CV_32FC1
        )
    else:
        map_x, map_y = cv2.initUndistortRectifyMap(K, D, None, K, (width, height), cv2.CV_32FC1)
    greys = [
        cv2.remap(cv2.cvtColor(image, cv2.COLOR_BGR2GRAY), map_x, map_y, cv2.INTER_LINEAR) for image in images
    ]
    background = np.median(np.stack(greys), axis=0).astype(np.float32)
    return GroundTexture(points, intensity, sweeps, background)
