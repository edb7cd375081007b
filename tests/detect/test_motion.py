"""Camera motion from the images: the registration recovers a known image shift through moving traffic, and the step
test finds a camera's move in a series of shifts, and nothing in noise, drift-free excursions or a short passage."""

import dataclasses
import json
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pytest

from calibrefine_cli.config import Config, scaled_pixels
from calibrefine_cli.detect.motion import (
    CameraMove,
    ImageMotion,
    MotionSettings,
    camera_moves,
    in_first_view,
    view_shifts,
)
from calibrefine_cli.io.artifacts import read_table
from calibrefine_cli.pipeline import run_detect, run_extract, run_match
from calibrefine_cli.pipeline.inputs import recorded_camera_moves
from tests.conftest import make_bag
from tests.detections import detection_set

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


@pytest.fixture(scope="module")
def bumped(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict[str, Any]]:
    """6 s of a 640 x 360 camera panned by 1 deg at frame 30 (about 6.7 px at this width), extracted and
    detected: its work dir and truth."""
    folder = tmp_path_factory.mktemp("bumped")
    bag = make_bag(folder, "bumped", frames=60, bump_frame=30, bump_deg=1.0, seed=3)
    work = folder / "work"
    run_extract(bag, work, Config())
    run_detect(work, Config())
    return work, json.loads((folder / "bumped.truth.json").read_text())


def test_the_detect_stage_registers_every_frame_and_a_bumped_camera_shows_one_move(
    tmp_path: Path, bumped: tuple[Path, dict[str, Any]]
) -> None:
    # the truth's image motion is what the bump's homography does to the image's center
    work, truth = bumped
    table = read_table(work / "detect" / "camera_motion.parquet")
    assert table["frame"].tolist() == list(range(60))
    moves = recorded_camera_moves(work, scaled_pixels(Config().refine, 640))
    assert [move.frame for move in moves] == [30]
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


def test_boxes_after_each_move_are_moved_back_into_the_first_view() -> None:
    moves = [CameraMove(3, np.array([5.0, -2.0])), CameraMove(5, np.array([1.0, 1.0]))]
    assert view_shifts(moves, 7).tolist() == [[0, 0]] * 3 + [[5, -2]] * 2 + [[6, -1]] * 2
    rng = np.random.default_rng(1)
    centers = [rng.uniform(0, 600, (k % 3 + 1, 2)) for k in range(7)]
    boxes = [np.column_stack([uv - 10, uv + 10]) for uv in centers]
    det = detection_set(centers, [rng.uniform(0, 30, (2, 2)) for _ in range(7)], (640, 360), boxes)
    registered = in_first_view(det, moves)
    for frame, rows in enumerate(det.camera_rows):
        expected = det.camera_uv[rows] - view_shifts(moves, 7)[frame]
        assert np.allclose(registered.camera_uv[rows], expected)
    assert np.array_equal(registered.camera_boxes, det.camera_boxes)  # the border's cuts are the image's own
    assert in_first_view(det, []) is det


def test_one_homography_explains_a_moved_camera_in_its_first_view() -> None:
    # 40 frames of 8 objects, the camera moved by (9, -4) px at frame 20: the raw boxes are two views, no H fits
    # both; moved back into the first view, the fit recovers the first view's H
    H = np.array([[-40.0, -900.0, 8000.0], [-5.0, -20.0, 9000.0], [0.0, -1.0, 30.0]])
    move = CameraMove(20, np.array([9.0, -4.0]))
    rng = np.random.default_rng(4)
    lidar, camera = [], []
    for frame in range(40):
        xy = rng.uniform([-8, 2], [8, 25], (8, 2))
        uv = cv2.perspectiveTransform(xy[None], H)[0] + rng.normal(0, 0.5, (8, 2))
        lidar.append(xy)
        camera.append(uv + (move.shift if frame >= 20 else 0.0))
    det = detection_set(camera, lidar, (1920, 1080))
    for registered, worst in ((det, None), (in_first_view(det, [move]), 2.0)):
        fitted, _ = cv2.findHomography(registered.lidar_xy, registered.camera_uv, 0)
        residual = np.linalg.norm(
            cv2.perspectiveTransform(registered.lidar_xy[None], fitted)[0] - registered.camera_uv, axis=1
        )
        if worst is None:
            assert np.median(residual) > 3.0
        else:
            assert np.median(residual) < worst
            ground = registered.lidar_xy[None]
            assert (
                np.abs(cv2.perspectiveTransform(ground, fitted) - cv2.perspectiveTransform(ground, H)).max()
                < 2.0
            )


def test_the_match_stage_matches_a_moved_camera_in_the_first_view(
    bumped: tuple[Path, dict[str, Any]],
) -> None:
    # its pairs after the move are the boxes less the move's shift (the coarse stage fits them), and the move is one
    # of its inputs (another registration reruns it)
    work, _ = bumped
    # the truth's labels and a few training steps: the registration, not the CFD, is under test
    match = dataclasses.replace(Config().match, labels="truth", epochs=1, max_steps=5)
    config = dataclasses.replace(Config(), match=match)
    run_match(work, config)
    move = recorded_camera_moves(work, scaled_pixels(config.refine, 640))[0]
    manifest = json.loads((work / "match" / "manifest.json").read_text())
    assert manifest["inputs"]["camera_moves"] == [[30, *np.round(move.shift, 4).tolist()]]
    pairs, camera = (
        read_table(work / "match" / "pairs.parquet"),
        read_table(work / "detect" / "camera.parquet"),
    )
    rows = pairs["camera_row"]
    after = pairs["frame"] >= 30
    assert after.any() and (~after).any()
    shift = np.where(after[:, None], move.shift, 0.0)
    assert np.allclose(
        np.column_stack([pairs["u"], pairs["v"]]), np.column_stack([camera["u"], camera["v"]])[rows] - shift
    )
