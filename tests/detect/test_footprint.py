import cv2
import numpy as np

from calibrefine_cli.detect.footprint import complete_footprints

LENGTH, WIDTH = 4.5, 1.8  # m


def visible_faces(center: np.ndarray, seen_fraction: float, rng: np.random.Generator) -> np.ndarray:
    """(64, 2) points on the faces of an x-aligned car that face the sensor at the origin: the whole near
    end face and the near side face over `seen_fraction` of its length from that end."""
    near_x = center[0] - LENGTH / 2 if center[0] > 0 else center[0] + LENGTH / 2
    into = 1.0 if center[0] > 0 else -1.0
    near_y = center[1] - WIDTH / 2 if center[1] > 0 else center[1] + WIDTH / 2
    end = np.column_stack(
        [np.full(24, near_x), rng.uniform(center[1] - WIDTH / 2, center[1] + WIDTH / 2, 24)]
    )
    side_x = near_x + into * rng.uniform(0, seen_fraction * LENGTH, 40)
    side = np.column_stack([side_x, np.full(40, near_y)])
    return np.vstack([end, side]) + rng.normal(0, 0.02, (64, 2))


def test_completed_centers_of_a_partly_seen_moving_car_are_its_true_centers() -> None:
    """A car drives along x, 10 m beside the sensor; the LiDAR sees one end and 40-100 % of one side.
    The visible rectangles' centers are off by ~0.5 m toward the sensor; completed ones are within 0.15 m."""
    rng = np.random.default_rng(0)
    frames = 30
    truth = np.column_stack([np.linspace(6.0, 30.0, frames), np.full(frames, 10.0)])
    fractions = np.minimum(1.0, rng.uniform(0.4, 1.6, frames))  # the whole side in about half the frames
    points = np.stack([visible_faces(c, f, rng) for c, f in zip(truth, fractions, strict=True)])
    rect = np.array([cv2.minAreaRect(p.astype(np.float32))[0] for p in points], np.float64)
    completed = complete_footprints(rect, points, [np.array([i]) for i in range(frames)])
    assert np.linalg.norm(rect - truth, axis=1).mean() > 0.5
    assert np.linalg.norm(completed - truth, axis=1).mean() < 0.15


def test_still_and_untracked_clusters_keep_their_rectangle_centers() -> None:
    rng = np.random.default_rng(1)
    still = np.tile([[12.0, -6.0]], (10, 1))  # a waiting car: no heading from motion
    points = np.stack([visible_faces(c, 0.5, rng) for c in still])
    rect = still + 0.3
    np.testing.assert_array_equal(complete_footprints(rect, points, [np.array([i]) for i in range(10)]), rect)
    lone = complete_footprints(rect[:1], points[:1], [np.array([0])])  # one frame: on no track
    np.testing.assert_array_equal(lone, rect[:1])
