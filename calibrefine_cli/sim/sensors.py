"""Sensor models: a spinning multi-channel LiDAR (ray cast) and a pinhole camera (rasterized)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from calibrefine_cli.sim.scene import Box


def rotation_zyx(yaw: float, pitch: float, roll: float) -> np.ndarray:
    """(3, 3) rotation R = Rz(yaw) @ Ry(pitch) @ Rx(roll), radians."""
    cz, sz, cy, sy, cx, sx = (
        np.cos(yaw),
        np.sin(yaw),
        np.cos(pitch),
        np.sin(pitch),
        np.cos(roll),
        np.sin(roll),
    )
    rz = np.array([[cz, -sz, 0], [sz, cz, 0], [0, 0, 1]])
    ry = np.array([[cy, 0, sy], [0, 1, 0], [-sy, 0, cy]])
    rx = np.array([[1, 0, 0], [0, cx, -sx], [0, sx, cx]])
    return rz @ ry @ rx


def look_at(position: np.ndarray, target: np.ndarray) -> np.ndarray:
    """R_world_camera for an optical frame (x right, y down, z forward) looking at `target`."""
    forward = target - position
    forward = forward / np.linalg.norm(forward)
    right = np.cross(forward, np.array([0.0, 0.0, 1.0]))
    right /= np.linalg.norm(right)
    down = np.cross(forward, right)
    return np.stack([right, down, forward], axis=1)


def transform(rotation: np.ndarray, translation: np.ndarray) -> np.ndarray:
    out = np.eye(4)
    out[:3, :3] = rotation
    out[:3, 3] = translation
    return out


def box_corners(box: Box) -> np.ndarray:
    """(8, 3) world corners; 0-3 bottom, 4-7 top, counter-clockwise seen from above."""
    half_l, half_w = box.length / 2, box.width / 2
    local = np.array([[half_l, half_w], [-half_l, half_w], [-half_l, -half_w], [half_l, -half_w]])
    c, s = np.cos(box.yaw), np.sin(box.yaw)
    xy = local @ np.array([[c, s], [-s, c]]) + np.array([box.x, box.y])
    bottom = np.column_stack([xy, np.full(4, box.z0)])
    top = np.column_stack([xy, np.full(4, box.z0 + box.height)])
    return np.vstack([bottom, top])


BOX_FACES = ((0, 1, 2, 3), (4, 7, 6, 5), (0, 3, 7, 4), (1, 0, 4, 5), (2, 1, 5, 6), (3, 2, 6, 7))


@dataclass(frozen=True)
class LidarModel:
    channels: int = 32
    azimuth_steps: int = 1800
    min_elevation_deg: float = -25.0
    max_elevation_deg: float = 15.0
    rate_hz: float = 10.0
    range_noise_m: float = 0.02
    max_range_m: float = 120.0

    def directions(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(R, 3) unit ray directions in the LiDAR frame, ring index (R,), azimuth fraction (R,)."""
        elevation = np.radians(np.linspace(self.min_elevation_deg, self.max_elevation_deg, self.channels))
        azimuth = np.arange(self.azimuth_steps) * (2 * np.pi / self.azimuth_steps)
        el, az = np.meshgrid(elevation, azimuth, indexing="ij")
        directions = np.stack([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)], axis=-1)
        ring = np.repeat(np.arange(self.channels), self.azimuth_steps)
        fraction = np.tile(np.arange(self.azimuth_steps) / self.azimuth_steps, self.channels)
        return directions.reshape(-1, 3), ring, fraction


def cast_rays(
    origin: np.ndarray, directions: np.ndarray, boxes: list[Box], max_range: float
) -> tuple[np.ndarray, np.ndarray]:
    """Nearest hit distance (R,) (inf: none) and hit box index (R,) (-1: ground, -2: none).

    The ground is the plane z = 0 (the road); sidewalks and everything else are boxes.
    """
    count = directions.shape[0]
    best = np.full(count, np.inf)
    which = np.full(count, -2, np.int64)
    down = directions[:, 2] < -1e-9
    ground_t = np.where(down, -origin[2] / np.where(down, directions[:, 2], -1.0), np.inf)
    ground_t = np.where(ground_t > 0, ground_t, np.inf)
    hit_ground = ground_t < best
    best[hit_ground] = ground_t[hit_ground]
    which[hit_ground] = -1
    for index, box in enumerate(boxes):
        c, s = np.cos(box.yaw), np.sin(box.yaw)
        center = np.array([box.x, box.y, box.z0 + box.height / 2])
        distance_to_box = np.linalg.norm(center - origin) - 0.5 * np.sqrt(
            box.length**2 + box.width**2 + box.height**2
        )
        if distance_to_box > max_range:
            continue
        relative = origin - center
        local_origin = np.array(
            [c * relative[0] + s * relative[1], -s * relative[0] + c * relative[1], relative[2]]
        )
        local_dirs = np.column_stack(
            [
                c * directions[:, 0] + s * directions[:, 1],
                -s * directions[:, 0] + c * directions[:, 1],
                directions[:, 2],
            ]
        )
        half = np.array([box.length / 2, box.width / 2, box.height / 2])
        with np.errstate(divide="ignore", invalid="ignore"):
            inverse = 1.0 / local_dirs
            t1 = (-half - local_origin) * inverse
            t2 = (half - local_origin) * inverse
        t_near = np.nanmax(np.minimum(t1, t2), axis=1)
        t_far = np.nanmin(np.maximum(t1, t2), axis=1)
        hit = (t_far >= np.maximum(t_near, 0.0)) & (t_near > 0) & (t_near < best)
        best[hit] = t_near[hit]
        which[hit] = index
    best[best > max_range] = np.inf
    which[~np.isfinite(best)] = -2
    return best, which


@dataclass(frozen=True)
class CameraModel:
    width: int = 1920
    height: int = 1080
    focal_px: float = 1150.0  # at 1920 px width; scaled with the width
    rate_hz: float = 15.0
    distortion_k1: float = 0.0
    distortion_k2: float = 0.0
    jpeg_quality: int = 90

    def intrinsics(self) -> np.ndarray:
        focal = self.focal_px * self.width / 1920.0
        return np.array([[focal, 0.0, self.width / 2.0], [0.0, focal, self.height / 2.0], [0.0, 0.0, 1.0]])

    def distortion(self) -> np.ndarray:
        return np.array([self.distortion_k1, self.distortion_k2, 0.0, 0.0, 0.0])


def clip_polygon_near(points: np.ndarray, near: float = 0.05) -> np.ndarray:
    """Sutherland-Hodgman clip of a camera-frame polygon (P, 3) against z >= near."""
    out = []
    count = len(points)
    for index in range(count):
        current, following = points[index], points[(index + 1) % count]
        inside_current, inside_following = current[2] >= near, following[2] >= near
        if inside_current:
            out.append(current)
        if inside_current != inside_following:
            fraction = (near - current[2]) / (following[2] - current[2])
            out.append(current + fraction * (following - current))
    return np.array(out) if out else np.zeros((0, 3))


def distort_normalized(xy: np.ndarray, k1: float, k2: float) -> np.ndarray:
    """Apply radial distortion to normalized image coordinates (N, 2)."""
    radius2 = np.sum(xy**2, axis=1, keepdims=True)
    return xy * (1 + k1 * radius2 + k2 * radius2**2)
