"""Camera motion from the images: the registration recovers a known image shift through moving traffic, and the step
test finds a camera's move in a series of shifts, and nothing in noise, drift-free excursions or a short passage."""

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from calibrefine_cli.config import Config, scaled_pixels
from calibrefine_cli.detect.motion import ImageMotion, MotionSettings, camera_moves
from calibrefine_cli.io.artifacts import read_table
from calibrefine_cli.pipeline import run_detect, run_extract
from calibrefine_cli.pipeline.inputs import recorded_camera_moves
from tests.conftest import make_bag

SETTINGS = MotionSettings(frames=5, threshold=10.0, min_shift_px=3.0, persist=20)


def scene(width: int = 1920, height: int = 1080, seed: int = 0) -> np.ndarray:
    """(H, W, 3) uint8: a static view with structure at every scale (smoothed noise and lines like road markings)."""
    rng = np.random.default_rng(seed)
    noise = cv2.GaussianBlur(rng.uniform(0, 255, (height, width)).astype(np.float32), (0, 0), 6)
    image = cv2.normalize(noise, None, 40, 200, cv2.NORM_MINMAX).astype(np.uint8)
    for _ in range(30):
        x0, y0, x1, y1 = rng.integers(0, width, 2).tolist() + rng.integers(0, height, 2).tolist()
        cv2.line(image, (x0, y0), (x1, y1), 240, 6)
    return cv2.cvtColor(image, cv2.COLOR_GRAY2BGR)


def shifted(image: np.ndarray, du: float, dv: float) -> np.ndarray:
    moved = np.array([[1.0, 0.0, du], [0.0, 1.0, dv]], np.float32)
    size = (image.shape[1], image.shape[0])
    return np.asarray(cv2.warpAffine(image, moved, size, borderMode=cv2.BORDER_REFLECT))


def test_the_registration_recovers_an_image_shift_through_traffic() -> None:
    view = scene()
    motion = ImageMotion(view, 1920)
    frame = shifted(view, 6.3, -2.4)  # a 0.3 deg pan and a little tilt at f = 1150 px
    rng = np.random.default_rng(1)
    for _ in range(12):  # vehicles that were not in the first frame
        x, y = int(rng.integers(0, 1700)), int(rng.integers(300, 950))
        cv2.rectangle(frame, (x, y), (x + 200, y + 110), tuple(int(c) for c in rng.integers(0, 255, 3)), -1)
    du, dv, response = motion.shift(frame)
    # within 0.8 px: the correlation peak is interpolated on a thumbnail a quarter of the width
    assert du == pytest.approx(6.3, abs=0.8) and dv == pytest.approx(-2.4, abs=0.8)
    assert response > 0.5
    # at half size (as the detect stage decodes 1080p), still in full-resolution pixels
    half = ImageMotion(cv2.resize(view, (960, 540), interpolation=cv2.INTER_AREA), 1920)
    du, dv, _ = half.shift(cv2.resize(shifted(view, 6.3, -2.4), (960, 540), interpolation=cv2.INTER_AREA))
    assert du == pytest.approx(6.3, abs=0.8) and dv == pytest.approx(-2.4, abs=0.8)
    with pytest.raises(ValueError, match="does not match"):
        motion.shift(view[:500])


def noisy_series(frames: int, seed: int, spread: float = 0.2) -> np.ndarray:
    return np.random.default_rng(seed).normal(0.0, spread, (frames, 2))


def test_a_step_that_holds_is_a_move_at_its_frame() -> None:
    shifts = noisy_series(300, 2)
    shifts[150:] += [-5.9, 0.4]  # a 0.25 deg pan at 1920 px (f = 1350 px)
    moves = camera_moves(shifts, SETTINGS)
    assert [move.frame for move in moves] == [150]
    assert moves[0].shift == pytest.approx([-5.9, 0.4], abs=0.3)
    # a second move later, back part of the way
    shifts[240:] += [0.0, 4.0]
    assert [move.frame for move in camera_moves(shifts, SETTINGS)] == [150, 240]


def test_noise_excursions_and_short_passages_are_not_moves() -> None:
    shifts = noisy_series(300, 3)
    assert camera_moves(shifts, SETTINGS) == []
    # a bus across the view pulls the registration for a second: the level does not hold
    shifts[100:110] += [6.0, 0.0]
    assert camera_moves(shifts, SETTINGS) == []
    # a step under min_shift_px, however clean, is not a move (1.5 px: a crowded stable scene's largest)
    clean = np.zeros((300, 2))
    clean[150:] += [1.5, 0.0]
    clean += noisy_series(300, 4, 0.01)
    assert camera_moves(clean, SETTINGS) == []
    # a move that the recording ends too soon to hold for `persist` frames
    late = noisy_series(300, 5)
    late[290:] += [8.0, 0.0]
    assert camera_moves(late, SETTINGS) == []
    assert camera_moves(noisy_series(10, 6), SETTINGS) == []


def test_the_detect_stage_registers_every_frame_and_a_bumped_camera_shows_one_move(tmp_path: Path) -> None:
    # 6 s of a 640 x 360 camera panned by 1 deg at frame 30 (about 6.7 px at this width); the truth's image motion
    # is what the bump's homography does to the image's center
    bag = make_bag(tmp_path, "bumped", frames=60, bump_frame=30, bump_deg=1.0, seed=3)
    work = tmp_path / "work"
    run_extract(bag, work, Config())
    run_detect(work, Config())
    table = read_table(work / "detect" / "camera_motion.parquet")
    assert table["frame"].tolist() == list(range(60))
    moves = recorded_camera_moves(work, scaled_pixels(Config().refine, 640))
    assert [move.frame for move in moves] == [30]
    truth = json.loads((tmp_path / "bumped.truth.json").read_text())
    before = np.array(truth["H_pixel_from_lidar_ground"])
    after = np.array(truth["bump"]["H_pixel_from_lidar_ground_after"])
    center = np.array([[[320.0, 180.0]]])
    expected = cv2.perspectiveTransform(center, after @ np.linalg.inv(before))[0, 0] - center[0, 0]
    assert moves[0].shift == pytest.approx(expected, abs=0.8)
    # the same camera without the bump: no move
    still = make_bag(tmp_path, "still", frames=60, seed=3)
    run_extract(still, tmp_path / "still_work", Config())
    run_detect(tmp_path / "still_work", Config())
    assert recorded_camera_moves(tmp_path / "still_work", scaled_pixels(Config().refine, 640)) == []
