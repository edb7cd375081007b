"""The ground-texture refinement of the extrinsic recovers a known pose from a textured ground."""

from __future__ import annotations

import cv2
import numpy as np
from scipy.spatial.transform import Rotation

from calibrefine_cli.report.photometric import ground_texture, refine_on_texture, shift_moves

K = np.array([[1000.0, 0.0, 640.0], [0.0, 1000.0, 360.0], [0.0, 0.0, 1.0]])
WIDTH, HEIGHT = 1280, 720


def true_pose() -> np.ndarray:
    """A camera 2 m above the LiDAR's ground (z = -2), looking along the LiDAR's x axis, 12 deg down."""
    axes = np.array([[0.0, -1.0, 0.0], [0.0, 0.0, -1.0], [1.0, 0.0, 0.0]])
    T = np.eye(4)
    T[:3, :3] = Rotation.from_euler("x", -0.21).as_matrix() @ axes
    T[:3, 3] = [0.1, 0.4, -0.3]
    return T


def textured_scene(seed: int) -> tuple[list[np.ndarray], list[np.ndarray], np.ndarray]:
    """Sweeps (x, y, z, intensity) of the ground z = -2 whose intensity is the camera image's grey at the true
    projection (plus noise), and camera frames of that ground (BGR)."""
    rng = np.random.default_rng(seed)
    texture = cv2.GaussianBlur(rng.uniform(0, 255, (HEIGHT, WIDTH)).astype(np.float32), (0, 0), 4.0)
    texture = cv2.normalize(texture, None, 0, 255, cv2.NORM_MINMAX)
    T = true_pose()
    clouds = []
    for _ in range(6):
        xy = np.column_stack([rng.uniform(4, 40, 6000), rng.uniform(-15, 15, 6000)])
        points = np.column_stack([xy, np.full(len(xy), -2.0)])
        camera = points @ T[:3, :3].T + T[:3, 3]
        pixels = (camera[:, :2] / camera[:, 2:3]) * K[[0, 1], [0, 1]] + K[:2, 2]
        u = np.clip(pixels[:, 0], 0, WIDTH - 1).astype(np.float32).reshape(1, -1)
        v = np.clip(pixels[:, 1], 0, HEIGHT - 1).astype(np.float32).reshape(1, -1)
        grey = cv2.remap(texture, u, v, cv2.INTER_LINEAR).ravel()
        intensity = 0.4 * grey + 5.0 + rng.normal(0, 4.0, len(grey))
        clouds.append(np.column_stack([points, intensity]))
    image = cv2.cvtColor(texture.astype(np.uint8), cv2.COLOR_GRAY2BGR)
    return clouds, [image] * 3, T


def errors(T: np.ndarray, truth: np.ndarray) -> tuple[float, float]:
    return (
        float(np.linalg.norm(T[:3, 3] - truth[:3, 3])),
        float(np.degrees(Rotation.from_matrix(T[:3, :3] @ truth[:3, :3].T).magnitude())),
    )


def test_the_texture_recovers_a_pose_pnp_left_0_3_m_and_0_8_deg_off() -> None:
    clouds, images, truth = textured_scene(3)
    start = truth.copy()
    start[:3, :3] = Rotation.from_rotvec(np.radians([0.5, -0.4, 0.45])).as_matrix() @ truth[:3, :3]
    start[:3, 3] += [0.2, -0.15, 0.16]
    texture = ground_texture(clouds, images, (0.0, 0.0, -2.0), K, np.zeros(5), start)
    assert texture is not None and 10000 < len(texture.points) <= 36000
    fit = refine_on_texture(start, texture, K, resamples=4)
    assert fit.improved and fit.correlation > 0.9 > fit.correlation_start
    translation, rotation = errors(fit.T_camera_lidar, truth)
    assert translation < 0.03 and rotation < 0.05, (translation, rotation)
    floor_m, floor_deg = shift_moves(fit.T_camera_lidar, texture.points, K, 1.0)
    assert floor_m >= translation and floor_deg >= rotation and floor_m < 0.2 and floor_deg < 0.3
    assert fit.uncertainty_m is not None and fit.uncertainty_m < 0.05


def test_clouds_without_intensity_or_ground_in_view_give_no_texture() -> None:
    clouds, images, truth = textured_scene(4)
    flat = [np.column_stack([cloud[:, :3], np.full(len(cloud), 7.0)]) for cloud in clouds]
    assert ground_texture(flat, images, (0.0, 0.0, -2.0), K, np.zeros(5), truth) is None
    # the plane 5 m below the points: nothing is within the ground band
    assert ground_texture(clouds, images, (0.0, 0.0, -7.0), K, np.zeros(5), truth) is None


def test_a_fisheye_frame_is_undistorted_with_the_fisheye_model() -> None:
    clouds, images, truth = textured_scene(5)
    texture = images[0][:, :, 0].astype(np.float32)
    coefficients = np.array([0.05, -0.01, 0.002, 0.0])
    # the fisheye image: each of its pixels shows the undistorted texture where the lens maps it from
    grid = (
        np.stack(np.meshgrid(np.arange(WIDTH), np.arange(HEIGHT)), axis=-1)
        .reshape(-1, 1, 2)
        .astype(np.float64)
    )
    source = (
        cv2.fisheye.undistortPoints(grid, K, coefficients, P=K).reshape(HEIGHT, WIDTH, 2).astype(np.float32)
    )
    fisheye = cv2.remap(texture, source[..., 0], source[..., 1], cv2.INTER_LINEAR)
    frames = [cv2.cvtColor(fisheye.astype(np.uint8), cv2.COLOR_GRAY2BGR)] * 3
    found = ground_texture(clouds, frames, (0.0, 0.0, -2.0), K, coefficients, truth, "equidistant")
    plain = ground_texture(clouds, frames, (0.0, 0.0, -2.0), K, coefficients, truth, "plumb_bob")
    assert found is not None and plain is not None
    centre = (slice(200, 520), slice(300, 980))
    error = np.abs(found.background[centre] - texture[centre]).mean()
    assert error < 3.0 and error < 0.5 * np.abs(plain.background[centre] - texture[centre]).mean()
