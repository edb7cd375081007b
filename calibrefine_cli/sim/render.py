"""Rasterize the scene into a camera image with exact object visibility."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from calibrefine_cli.sim.scene import Box
from calibrefine_cli.sim.sensors import BOX_FACES, CameraModel, box_corners, clip_polygon_near

SUN = np.array([0.35, -0.45, 0.82]) / np.linalg.norm([0.35, -0.45, 0.82])


@dataclass
class RenderedFrame:
    image: np.ndarray  # (H, W, 3) uint8 BGR (distorted when the model has distortion)
    boxes: dict[int, tuple[float, float, float, float]]  # agent id -> amodal box (u0, v0, u1, v1), px
    visible_boxes: dict[int, tuple[float, float, float, float]]  # agent id -> box of visible pixels
    visibility: dict[int, float]  # agent id -> visible fraction of its silhouette


class Renderer:
    """Pinhole rasterizer: warped ground texture, painter-ordered shaded boxes, id buffer."""

    def __init__(
        self, model: CameraModel, texture: np.ndarray, texture_to_world: np.ndarray, seed: int
    ) -> None:
        import cv2

        self.model = model
        self.K = model.intrinsics()
        self.texture = texture
        self.texture_to_world = texture_to_world
        rng = np.random.default_rng(seed)
        self.noise = [rng.normal(0, 3.0, (model.height, model.width, 3)).astype(np.float32) for _ in range(3)]
        self.distortion_maps: tuple[np.ndarray, np.ndarray] | None = None
        if model.distortion_k1 != 0.0 or model.distortion_k2 != 0.0:
            # for every distorted output pixel, the undistorted (pinhole) pixel it shows
            grid = np.stack(np.meshgrid(np.arange(model.width), np.arange(model.height)), axis=-1).reshape(
                -1, 1, 2
            )
            undistorted = cv2.undistortPoints(grid.astype(np.float64), self.K, model.distortion(), P=self.K)
            maps = undistorted.reshape(model.height, model.width, 2).astype(np.float32)
            self.distortion_maps = (maps[..., 0], maps[..., 1])

    def project(self, rotation_cw: np.ndarray, translation_cw: np.ndarray, points: np.ndarray) -> np.ndarray:
        """World points (N, 3) -> distorted pixels (N, 2) (points must be in front of the camera)."""
        camera = points @ rotation_cw.T + translation_cw
        normalized = camera[:, :2] / camera[:, 2:3]
        if self.distortion_maps is not None:
            radius2 = np.sum(normalized**2, axis=1, keepdims=True)
            normalized = normalized * (
                1 + self.model.distortion_k1 * radius2 + self.model.distortion_k2 * radius2**2
            )
        return normalized @ self.K[:2, :2].T + self.K[:2, 2]

    def render(
        self,
        rotation_cw: np.ndarray,
        translation_cw: np.ndarray,
        static: list[Box],
        agents: list[tuple[int, Box]],
        gain: float,
        frame_index: int,
    ) -> RenderedFrame:
        """Render one image for the camera pose X_c = R_cw X_w + t_cw."""
        import cv2

        width, height = self.model.width, self.model.height
        ground_h = self.K @ np.column_stack([rotation_cw[:, 0], rotation_cw[:, 1], translation_cw])
        image = cv2.warpPerspective(
            self.texture,
            ground_h @ self.texture_to_world,
            (width, height),
            flags=cv2.INTER_LINEAR,
            borderMode=cv2.BORDER_CONSTANT,
            borderValue=(95, 105, 100),
        )
        # pixels whose ray points above the horizon show sky
        rotation_wc = rotation_cw.T
        ray_z = rotation_wc[2] @ np.linalg.inv(self.K)
        rows = np.arange(height)[:, None]
        cols = np.arange(width)[None, :]
        sky = (ray_z[0] * cols + ray_z[1] * rows + ray_z[2]) >= -1e-3
        image[sky] = (235, 200, 170)
        ids = np.full((height, width), -1, np.int32)
        camera_position = -rotation_wc @ translation_cw
        drawn: list[tuple[int, Box]] = [(-1, box) for box in static[4:]] + agents
        drawn.sort(
            key=lambda item: -float(np.hypot(item[1].x - camera_position[0], item[1].y - camera_position[1]))
        )
        ordered = [(-1, box) for box in static[:4]] + drawn
        silhouettes: dict[int, list[np.ndarray]] = {}
        for identifier, box in ordered:
            polygons = self._box_polygons(box, rotation_cw, translation_cw, camera_position)
            for polygon, shade in polygons:
                color = tuple(float(min(255.0, c * shade)) for c in box.color)
                cv2.fillConvexPoly(image, polygon, color, lineType=cv2.LINE_8)
                cv2.fillConvexPoly(ids, polygon, identifier, lineType=cv2.LINE_8)
                if identifier >= 0:
                    silhouettes.setdefault(identifier, []).append(polygon)
        noisy = image.astype(np.float32) * gain + self.noise[frame_index % 3]
        image = np.clip(noisy, 0, 255).astype(np.uint8)
        if self.distortion_maps is not None:
            image = cv2.remap(image, *self.distortion_maps, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
            ids = cv2.remap(
                ids.astype(np.float32), *self.distortion_maps, cv2.INTER_NEAREST, borderValue=-1
            ).astype(np.int32)
        boxes, visible_boxes, visibility = {}, {}, {}
        for identifier, box in agents:
            amodal = self._amodal_box(box, rotation_cw, translation_cw)
            if amodal is None:
                continue
            u0, v0, u1, v1 = amodal
            region = ids[int(v0) : int(np.ceil(v1)) + 1, int(u0) : int(np.ceil(u1)) + 1]
            mask = region == identifier
            visible = int(mask.sum())
            offset = np.array([int(u0), int(v0)], np.int32)
            if self.distortion_maps is None:
                silhouette = np.zeros(region.shape, np.uint8)
                for polygon in silhouettes.get(identifier, []):
                    cv2.fillConvexPoly(silhouette, polygon - offset, 1)
                total = int(silhouette.sum())
            else:
                total = self._distorted_silhouette_area(box, rotation_cw, translation_cw)
            boxes[identifier] = amodal
            visibility[identifier] = float(visible / total) if total > 0 else 0.0
            if visible > 0:
                rows_visible, cols_visible = np.nonzero(mask)
                visible_boxes[identifier] = (
                    float(cols_visible.min() + offset[0]),
                    float(rows_visible.min() + offset[1]),
                    float(cols_visible.max() + offset[0] + 1),
                    float(rows_visible.max() + offset[1] + 1),
                )
        return RenderedFrame(image, boxes, visible_boxes, visibility)

    def _box_polygons(
        self, box: Box, rotation_cw: np.ndarray, translation_cw: np.ndarray, camera_position: np.ndarray
    ) -> list[tuple[np.ndarray, float]]:
        corners = box_corners(box)
        center = corners.mean(axis=0)
        out = []
        for face in BOX_FACES:
            points = corners[list(face)]
            face_center = points.mean(axis=0)
            normal = np.cross(points[1] - points[0], points[2] - points[0])
            if np.dot(normal, face_center - center) < 0:
                normal = -normal
            normal /= np.linalg.norm(normal) + 1e-12
            if np.dot(normal, camera_position - face_center) <= 0:
                continue
            camera_points = clip_polygon_near(points @ rotation_cw.T + translation_cw)
            if len(camera_points) < 3:
                continue
            pixels = camera_points[:, :2] / camera_points[:, 2:3] @ self.K[:2, :2].T + self.K[:2, 2]
            pixels = np.clip(pixels, -1e5, 1e5)
            shade = 0.45 + 0.55 * max(0.0, float(normal @ SUN))
            out.append((np.round(pixels).astype(np.int32), shade))
        return out

    def _amodal_box(
        self, box: Box, rotation_cw: np.ndarray, translation_cw: np.ndarray
    ) -> tuple[float, float, float, float] | None:
        corners = box_corners(box)
        camera = corners @ rotation_cw.T + translation_cw
        if np.all(camera[:, 2] < 0.5):
            return None
        dense = _densify(corners) if self.distortion_maps is not None else corners
        dense_camera = dense @ rotation_cw.T + translation_cw
        dense = dense[dense_camera[:, 2] > 0.5]
        if len(dense) == 0:
            return None
        pixels = self.project(rotation_cw, translation_cw, dense)
        u0, v0 = np.clip(pixels.min(axis=0), 0, [self.model.width - 1, self.model.height - 1])
        u1, v1 = np.clip(pixels.max(axis=0), 0, [self.model.width - 1, self.model.height - 1])
        if u1 - u0 < 1 or v1 - v0 < 1:
            return None
        return float(u0), float(v0), float(u1), float(v1)

    def _distorted_silhouette_area(
        self, box: Box, rotation_cw: np.ndarray, translation_cw: np.ndarray
    ) -> int:
        import cv2

        dense = _densify(box_corners(box), 24)
        camera = dense @ rotation_cw.T + translation_cw
        dense = dense[camera[:, 2] > 0.5]
        if len(dense) < 3:
            return 0
        pixels = self.project(rotation_cw, translation_cw, dense).astype(np.float32)
        hull = cv2.convexHull(pixels)
        return round(cv2.contourArea(hull))


def _densify(corners: np.ndarray, steps: int = 8) -> np.ndarray:
    """Points along the 12 edges of a box (for projecting through lens distortion)."""
    edges = [(0, 1), (1, 2), (2, 3), (3, 0), (4, 5), (5, 6), (6, 7), (7, 4), (0, 4), (1, 5), (2, 6), (3, 7)]
    fractions = np.linspace(0, 1, steps)[:, None]
    return np.vstack([corners[a] + fractions * (corners[b] - corners[a]) for a, b in edges])
