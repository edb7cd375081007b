"""Camera motion from the images themselves: a bumped camera moves its whole static view.

Every frame is registered to the first by phase correlation (OpenCV's `phaseCorrelate`, Hanning-windowed) of
grey thumbnails `THUMBNAIL_WIDTH` pixels wide. The static scene (road markings, kerbs, buildings, poles)
dominates the correlation peak, so moving traffic barely moves it: on 71 stable simulated work dirs (1920 to
640 px wide, 4 to 40 objects) the step statistic below stayed under 1.6 px (at 1920 px width), while a 0.5 deg
pan moves a 1080p image by 10.7-11.9 px and a 0.25 deg pan by 4.4-5.0 px.

`camera_moves` finds the steps in that series: a frame c where the median shift of the `frames` frames from c
on differs from that of the `frames` before it by at least `min_shift_px` and by `threshold` spreads of the
same statistic over the whole run (its median absolute deviation / 0.6745: most frames are not a step, so the
run's own frames calibrate it), and whose new level holds for `persist` frames and lies `min_shift_px` from the
view before (a bus crossing the view for a second is not a move, nor the step back after it). Only translation is measured: to first order a camera that pans or tilts by a fraction
of a degree shifts its image; the refinement refits the rest (`refine/iterative.py`).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from calibrefine_cli.io.detections import DetectionSet

THUMBNAIL_WIDTH = 480  # pixels: at 240 the step statistic of a crowded stable scene reached 11 px, at 480 1.6


@dataclass(frozen=True)
class CameraMove:
    frame: int  # the first frame of the new view
    shift: (
        np.ndarray
    )  # (2,) image shift (u, v) from the view before (the last move's) to the one from `frame` on, px


@dataclass(frozen=True)
class MotionSettings:
    frames: int  # frames on each side of a step whose median shifts are compared
    threshold: float  # spreads of the step statistic over the run
    min_shift_px: float  # the smallest step that is a move, pixels (at the image's own width)
    persist: int  # frames the new level must hold


class ImageMotion:
    """Registers frames to a reference frame: `shift(image)` is the image's translation from it."""

    def __init__(self, reference: np.ndarray, full_width: int) -> None:
        """reference: (H, W, 3) uint8 BGR (or (H, W) grey) at any scale; full_width: the image's full width, pixels
        (shifts are stated at full resolution)."""
        import cv2

        self.reference = self._thumbnail(reference)
        self.scale = full_width / THUMBNAIL_WIDTH
        self.window = cv2.createHanningWindow(self.reference.shape[::-1], cv2.CV_32F)

    def _thumbnail(self, image: np.ndarray) -> np.ndarray:
        import cv2

        grey = cv2.cvtColor(image, cv2.COLOR_BGR2GRAY) if image.ndim == 3 else image
        height = max(1, round(grey.shape[0] * THUMBNAIL_WIDTH / grey.shape[1]))
        if grey.shape[1] != THUMBNAIL_WIDTH:
            grey = cv2.resize(grey, (THUMBNAIL_WIDTH, height), interpolation=cv2.INTER_AREA)
        return np.asarray(grey, np.float32)

    def shift(self, image: np.ndarray) -> tuple[float, float, float]:
        """(du, dv, response): the translation of `image` (same kind as the reference) from the reference, full-
        resolution pixels, and the correlation peak's response (0-1: how much of the view agrees)."""
        import cv2

        thumbnail = self._thumbnail(image)
        if thumbnail.shape != self.reference.shape:
            raise ValueError(f"image of shape {image.shape} does not match the reference")
        (du, dv), response = cv2.phaseCorrelate(self.reference, thumbnail, self.window)
        return du * self.scale, dv * self.scale, float(response)


def step_statistic(shifts: np.ndarray, frames: int) -> np.ndarray:
    """(F, 2) pixels: at each frame c, the median of shifts (F, 2) over [c, c + frames) minus that over
    [c - frames, c); zero where either side is short."""
    count = len(shifts)
    steps = np.zeros((count, 2))
    for c in range(frames, count - frames + 1):
        steps[c] = np.median(shifts[c : c + frames], axis=0) - np.median(shifts[c - frames : c], axis=0)
    return steps


def camera_moves(shifts: np.ndarray, settings: MotionSettings) -> list[CameraMove]:
    """The camera's moves (module doc) in a series of image shifts (F, 2) from `ImageMotion`, pixels."""
    frames = settings.frames
    count = len(shifts)
    if count < 2 * frames + 1:
        return []
    steps = step_statistic(shifts, frames)
    inner = steps[frames : count - frames + 1]
    spread = np.maximum(np.median(np.abs(inner - np.median(inner, axis=0)), axis=0) / 0.6745, 1e-3)
    size = np.hypot(steps[:, 0], steps[:, 1])
    strength = np.hypot(steps[:, 0] / spread[0], steps[:, 1] / spread[1])
    candidate = (size >= settings.min_shift_px) & (strength >= settings.threshold)
    moves: list[CameraMove] = []
    view = np.median(shifts[:frames], axis=0)  # where the camera looks (the last move's level)
    c = 0
    while c < count:
        if not candidate[c]:
            c += 1
            continue
        end = c
        while end + 1 < count and candidate[end + 1]:
            end += 1
        # the step itself: where the means of the two sides differ most (the medians plateau around it)
        best = max(
            range(c, end + 1),
            key=lambda k: float(
                np.hypot(*(shifts[k : k + frames].mean(axis=0) - shifts[k - frames : k].mean(axis=0)))
            ),
        )
        before = np.median(shifts[best - frames : best], axis=0)
        after = shifts[best : best + settings.persist]
        # held: the view is still where the step took it at the end of `persist` frames; and a move from where the
        # camera looked before (a step back from a passing excursion is none)
        level = np.median(after[-frames:], axis=0) if len(after) >= settings.persist else None
        moved = np.median(after, axis=0) - view
        if (
            level is not None
            and np.hypot(*(level - before - steps[best])) <= 0.5 * float(size[best])
            and np.hypot(*moved) >= settings.min_shift_px
        ):
            moves.append(CameraMove(best, moved))
            view = np.median(after, axis=0)
        c = end + 1
    return moves


def view_shifts(moves: list[CameraMove], frames: int) -> np.ndarray:
    """(frames, 2) px: each frame's image shift from the first frame's view, the sum of every move up to it."""
    shifts = np.zeros((frames, 2))
    for move in moves:
        if 0 <= move.frame < frames:
            shifts[move.frame :] += np.asarray(move.shift, float)
    return shifts


def in_first_view(det: DetectionSet, moves: list[CameraMove]) -> DetectionSet:
    """The detections with each camera box center (Nc, 2) px moved back into the first frame's view (less
    `view_shifts` of its frame), so that one homography explains the whole recording; the boxes stay as
    recorded (their heights and the image border's cuts are the image's own). The same set when there is no
    move."""
    if not moves or len(det.camera_uv) == 0:
        return det
    shifts = view_shifts(moves, det.frames)
    uv = det.camera_uv.copy()
    for frame, rows in enumerate(det.camera_rows):
        if len(rows):
            uv[rows] -= shifts[frame]
    return dataclasses.replace(det, camera_uv=uv)
