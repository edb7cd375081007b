"""Iterative refinement (paper Algorithm 1) with a fair acceptance rule and a decalibration monitor.

The accumulated set A starts with the coarse calibration's pairs (as in the paper). Per frame: project
the LiDAR centers with H_best, greedy-match them to the camera centers within a gate, block-sample,
accumulate. Every N frames: recalibrate from the accumulated pairs (RANSAC).

Acceptance (fair): the paper's public code scores old and new on pairs matched with the old matrix,
which favours the old. Here each matrix is scored on the accumulated frames' detections with its
own greedy matches, as a truncated mean over all camera detections: min(distance, cap), an
unmatched detection counting cap. The denominator is the same for both, so neither gains by
matching fewer pairs. H_new replaces H_best only if its score is lower.

Monitor (`refine/monitor.py`): a windowed change test on the residuals of new matches against the baseline
residual field under the same H, in units of the spread the same statistic has on the run's own stable
frames, over the whole image and in its regions; `monitor_persist` frames with matches in a row over
`monitor_threshold` flag a decalibration. The projection is then shifted by the measured offset and pairs are
re-acquired from the flag on. Once a window of frames (and `monitor_refit_pairs` pairs) has passed, the flag is
verified: the matrix before the flag, the shifted one and a refit from the new pairs compete by the fair score
on the frames since the flag. If the old matrix wins, the flag was a false alarm: it is marked dismissed and the
old state restored. Re-convergence is the first frame whose window residual is back under
`monitor_min_shift_px` with the new H. The result lists its segments: the frames each H holds for.
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from calibrefine_cli.config import RefineConfig
from calibrefine_cli.detect.motion import CameraMove, MotionSettings
from calibrefine_cli.errors import DegenerateError
from calibrefine_cli.geometry.homography import (
    aed,
    fit_homography,
    project,
    project_in_front,
    reprojection_errors,
    translated,
)
from calibrefine_cli.geometry.sampling import block_sample, match_points
from calibrefine_cli.io.detections import DetectionSet
from calibrefine_cli.refine.monitor import ChangeMonitor, Entry, MonitorSettings, entries_from


def frame_matches(
    H: np.ndarray, xy: np.ndarray, uv: np.ndarray, gate: float
) -> tuple[np.ndarray, np.ndarray]:
    """Greedy matches of one frame under H: (K,) lidar indices and (K,) camera indices."""
    if len(xy) == 0 or len(uv) == 0:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    pairs = match_points(project_in_front(H, xy), uv, gate)
    if not pairs:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    array = np.array(pairs, np.int64)
    return array[:, 0], array[:, 1]


def fair_score(H: np.ndarray, det: DetectionSet, frames: list[int], gate: float, cap: float) -> float:
    """Truncated mean (cap px) over every camera detection of `frames` of its matched distance under H."""
    return FrameScores(H).add(det, frames, gate, cap).fair()


@dataclass
class FrameScores:
    """One H's fair-score terms and the distances of its own greedy matches, frame by frame over the frames
    scored so far (in the order given), so that a run of frames can be continued rather than scored again."""

    H: np.ndarray  # (3, 3)
    frames: list[int] = field(default_factory=list)
    # per scored frame with camera detections: the sum over them of min(matched distance, cap), px
    distance_sums: list[float] = field(default_factory=list)
    detections: int = 0  # camera detections of the scored frames
    errors: list[np.ndarray] = field(default_factory=list)  # per frame with matches: (K,) distances, px

    def __post_init__(self) -> None:
        self.H = np.array(self.H, copy=True)  # the matrix scored, whatever later becomes of the caller's

    def add(self, det: DetectionSet, frames: Iterable[int], gate: float, cap: float) -> FrameScores:
        """Score `frames` too (greedy matches within `gate` px); returns self."""
        for frame in frames:
            self.frames.append(frame)
            camera_rows, lidar_rows = det.camera_rows[frame], det.lidar_rows[frame]
            self.detections += len(camera_rows)
            if len(camera_rows) == 0:
                continue
            uv = det.camera_uv[camera_rows]
            xy = det.lidar_xy[lidar_rows]
            lidar_index, camera_index = frame_matches(self.H, xy, uv, gate)
            distances = np.full(len(camera_rows), cap)
            if len(lidar_index):
                errors = reprojection_errors(self.H, xy[lidar_index], uv[camera_index])
                self.errors.append(errors)
                distances[camera_index] = np.minimum(errors, cap)
            self.distance_sums.append(float(distances.sum()))
        return self

    def fair(self) -> float:
        """The fair score (`fair_score`) of the frames scored, px."""
        total = 0.0
        for distance_sum in self.distance_sums:  # in frame order, as the frames were scored
            total += distance_sum
        return total / self.detections if self.detections else float("inf")

    def own_aed(self) -> float:
        """AED of H's own greedy matches in the frames scored, px (NaN without any)."""
        return aed(np.concatenate(self.errors)) if self.errors else float("nan")


def scores_through(
    cached: FrameScores | None,
    H: np.ndarray,
    det: DetectionSet,
    first: int,
    last: int,
    gate: float,
    cap: float,
) -> FrameScores:
    """H's `FrameScores` over frames first..last: `cached` continued where it holds the same H over frames
    first..k (k <= last), else scored from `first`. The result is the same either way."""
    scored = len(cached.frames) if cached is not None else 0
    if (
        cached is None
        or not np.array_equal(cached.H, H)
        or cached.frames != list(range(first, first + scored))
        or first + scored > last + 1
    ):
        cached, scored = FrameScores(H), 0
    return cached.add(det, range(first + scored, last + 1), gate, cap)


@dataclass(frozen=True)
class Segment:
    """The frames one H holds for: a new segment starts at each verified decalibration flag."""

    first_frame: int
    last_frame: int
    H: np.ndarray  # (3, 3)


@dataclass
class RefineResult:
    H: np.ndarray
    evolution: list[dict[str, float | int | bool]] = field(default_factory=list)
    monitor: list[dict[str, float | int | bool]] = field(default_factory=list)
    flags: list[dict[str, Any]] = field(default_factory=list)
    pairs: list[tuple[int, int, int]] = field(
        default_factory=list
    )  # accumulated (frame, camera row, lidar row)
    final_errors: np.ndarray = field(default_factory=lambda: np.zeros(0))
    segments: list[Segment] = field(default_factory=list)


@dataclass
class _Run:
    """The state of one pass of Algorithm 1 with its monitor (`iterative_refinement`)."""

    det: DetectionSet
    config: RefineConfig
    H_best: np.ndarray
    accumulated: list[tuple[int, int, int]]
    monitor: ChangeMonitor
    result: RefineResult
    residual_log: list[Entry] = field(default_factory=list)  # per frame: camera points, residuals under H
    start_frame: int = 0  # first frame of the current accumulation (moves on a decalibration flag)
    adopted_frame: int = 0  # frame from which the H in force has been used
    recovering_since: int | None = None
    prior: tuple[np.ndarray, list[tuple[int, int, int]], int, int] | None = None  # state before the last flag
    persisted: int = 0
    segment_start: int = 0  # first frame of the H in force (moves on at a verified flag)
    camera_moves: dict[int, np.ndarray] = field(default_factory=dict)  # first frame -> image shift (2,) px
    # H_best's scores of the frames since start_frame, as the last recalibration left them
    best_scores: FrameScores | None = None

    def rebaseline(self, first: int, frame: int) -> None:
        """The monitor's baseline: frames first..frame re-matched under the H in force."""
        self.adopted_frame = first
        self.residual_log = _residual_entries(
            self.H_best, self.det, range(first, frame + 1), self.config.gate_px
        )
        self.monitor.reset()

    def flag(self, frame: int, offset: np.ndarray, source: str = "residuals") -> None:
        """A decalibration flag after `frame`: move the projection by the measured image shift (2,) px, then
        re-acquire pairs from the next frame on. source: "residuals" (the monitor, flagged at `frame`) or "image"
        (a camera move the images show from frame + 1 on, `detect/motion.py`)."""
        self.recovering_since = frame
        flagged = frame + 1 if source == "image" else frame
        self.result.flags.append(
            {
                "flagged_frame": flagged,
                "reconverged_frame": None,
                "source": source,
                "shift_px": [round(float(offset[0]), 2), round(float(offset[1]), 2)],
            }
        )
        self.prior = (self.H_best, self.accumulated, self.start_frame, self.adopted_frame)
        self.H_best = translated(self.H_best, offset)
        self.adopted_frame = frame + 1
        self.monitor.reset()
        self.accumulated = []
        self.start_frame = frame + 1

    def ready_to_verify(self, frame: int) -> bool:
        config = self.config
        return self.recovering_since is not None and (
            frame == self.det.frames - 1
            or (
                frame - self.start_frame >= config.monitor_window
                and (
                    len(self.accumulated) >= config.monitor_refit_pairs
                    or frame - self.start_frame >= 3 * config.monitor_window
                )
            )
        )

    def verify(self, frame: int) -> None:
        """Verify the last flag: the matrix before it, the shifted one and a refit compete on the frames since; the
        refit uses every other frame and all are scored on the others, so none is judged in-sample."""
        assert self.prior is not None
        prior_H, prior_accumulated, prior_start, prior_adopted = self.prior
        config, det, flag = self.config, self.det, self.result.flags[-1]
        self.recovering_since = None
        if frame - self.start_frame < config.monitor_window:
            # the recording ends too soon after the flag to verify it: keep the matrix before it
            flag.update({"verified_frame": frame, "dismissed": True, "unverified": True})
            self.H_best, self.start_frame = prior_H, prior_start
            self.accumulated = prior_accumulated + self.accumulated
            return
        candidates = {"before_flag": prior_H, "shifted": self.H_best}
        fit_pairs = [p for p in self.accumulated if (p[0] - self.start_frame) % 2 == 0]
        with contextlib.suppress(DegenerateError):
            candidates["refit"] = recalibrate(det, fit_pairs, config)
        frames_since = list(range(self.start_frame + 1, frame + 1, 2))
        scores = {
            name: fair_score(H, det, frames_since, config.gate_px, config.score_cap_px)
            for name, H in candidates.items()
        }
        winner = min(scores, key=lambda name: scores[name])
        flag["verified_frame"] = frame
        if winner == "before_flag":
            # a false alarm: the old matrix still explains the new frames best; restore its state
            flag["dismissed"] = True
            self.H_best, self.start_frame = prior_H, prior_start
            self.rebaseline(max(prior_adopted, frame + 1 - config.monitor_baseline_frames), frame)
            self.accumulated = prior_accumulated + self.accumulated
            return
        flag["dismissed"] = False
        flag["recalibrated_frame"] = frame
        if winner == "refit":  # final matrix from all the pairs since the flag
            with contextlib.suppress(DegenerateError):
                candidates["refit"] = recalibrate(det, self.accumulated, config)
        self.H_best = candidates[winner]
        self.result.segments.append(Segment(self.segment_start, self.start_frame - 1, prior_H))
        self.segment_start = self.start_frame
        # the monitor's baseline: the frames since the flag, re-matched under the new matrix
        self.rebaseline(self.start_frame, frame)

    def reconverged(self, frame: int) -> bool:
        """Whether the last verified flag re-converges at this frame: its window residual is back under
        `monitor_min_shift_px` with the new H."""
        flags, config = self.result.flags, self.config
        return (
            bool(flags)
            and not flags[-1].get("dismissed")
            and flags[-1]["reconverged_frame"] is None
            and self.recovering_since is None
            and frame - self.adopted_frame >= config.monitor_window // 2
            and _window_median_norm(self.residual_log, frame, config.monitor_window // 2)
            <= config.monitor_min_shift_px
        )

    def camera_moved(self, frame: int, shift: np.ndarray) -> None:
        """The images show the camera moved by `shift` (2,) px from `frame` on: a flag, or, while the last flag
        awaits its verification, the projection moved along (the camera moved again)."""
        if self.recovering_since is None:
            self.flag(frame - 1, shift, "image")
            return
        self.H_best = translated(self.H_best, shift)
        self.result.flags[-1].setdefault("later_moves", []).append(
            {"frame": frame, "shift_px": [round(float(shift[0]), 2), round(float(shift[1]), 2)]}
        )

    def step(self, frame: int) -> None:
        """One frame of Algorithm 1: match, block-sample, accumulate, test for a change, recalibrate every N."""
        det, config = self.det, self.config
        if frame in self.camera_moves:
            self.camera_moved(frame, self.camera_moves[frame])
        camera_rows, lidar_rows = det.camera_rows[frame], det.lidar_rows[frame]
        uv = det.camera_uv[camera_rows]
        xy = det.lidar_xy[lidar_rows]
        lidar_index, camera_index = frame_matches(self.H_best, xy, uv, config.gate_px)
        matched = len(lidar_index) > 0
        residuals = uv[camera_index] - project(self.H_best, xy[lidar_index]) if matched else np.zeros((0, 2))
        if matched:
            kept = block_sample(uv[camera_index], det.image_size, config.block_px, config.block_stride)
            self.accumulated.extend(
                (frame, int(camera_rows[camera_index[k]]), int(lidar_rows[lidar_index[k]])) for k in kept
            )
        self.residual_log.append(Entry(frame, uv[camera_index] if matched else np.zeros((0, 2)), residuals))
        verdict = self.monitor.test(entries_from(self.residual_log, self.adopted_frame), frame)
        exceeded = (
            self.recovering_since is None and verdict.tested and verdict.statistic > config.monitor_threshold
        )
        if not exceeded:
            self.persisted = 0
        elif matched:
            self.persisted += 1  # frames with new matches in a row that still show the shift
        flagged = exceeded and self.persisted >= config.monitor_persist
        if flagged:
            self.flag(frame, verdict.global_shift)
        elif self.ready_to_verify(frame):
            self.verify(frame)
        elif self.reconverged(frame):
            self.result.flags[-1]["reconverged_frame"] = frame
        self.result.monitor.append(
            {
                "frame": frame,
                "matches": len(lidar_index),
                "shift_px": float(np.hypot(*verdict.shift)),
                "statistic": verdict.statistic,
                "region": verdict.region,
                "flagged": flagged,
                "recovering": self.recovering_since is not None,
            }
        )
        if (frame + 1) % config.interval_frames == 0 and self.recovering_since is None:
            previous = self.H_best
            self.H_best, self.best_scores = _recalibration_step(
                det,
                self.H_best,
                self.accumulated,
                self.start_frame,
                frame,
                config,
                self.result,
                self.best_scores,
            )
            if self.H_best is not previous:
                # re-match the recent frames under the new matrix so the monitor keeps a baseline (no blind warm-up)
                self.rebaseline(
                    max(self.start_frame, frame + 1 - config.monitor_baseline_frames - config.monitor_window),
                    frame,
                )


def iterative_refinement(
    det: DetectionSet,
    H0: np.ndarray,
    config: RefineConfig,
    progress: object = None,
    initial_pairs: list[tuple[int, int, int]] | None = None,
    camera_moves: list[CameraMove] | None = None,
) -> RefineResult:
    """Algorithm 1 over the frames in order, from H0 = H_coarse (see module doc).

    initial_pairs: (frame, camera row, lidar row) of the coarse calibration, the paper's initial
    accumulated set A (dropped, like every accumulated pair, when a decalibration is flagged); camera_moves: the
    moves the images show (`detect.motion.camera_moves`), each a flag at its frame. H0 is then the first view's
    (the match and coarse stages see the detections `in_first_view`), so A keeps only the pairs before the first
    move."""
    moves = [move for move in camera_moves or [] if move.frame > 0]
    first_move = min((move.frame for move in moves), default=det.frames)
    H_best = H0.copy()
    result = RefineResult(H_best)
    run = _Run(
        det,
        config,
        H_best,
        [pair for pair in initial_pairs or [] if pair[0] < first_move],
        ChangeMonitor(monitor_settings(config), det.image_size),
        result,
        camera_moves={move.frame: move.shift for move in moves},
    )
    for frame in range(det.frames):
        run.step(frame)
        if callable(progress):
            progress(frame + 1, det.frames)
    if run.recovering_since is None:
        run.H_best, run.accumulated = final_passes(
            det, run.H_best, run.accumulated, run.segment_start, config, result, run.best_scores
        )
    result.H = run.H_best
    result.segments.append(Segment(run.segment_start, det.frames - 1, run.H_best))
    result.pairs = run.accumulated
    if run.accumulated:
        xy = det.lidar_xy[[p[2] for p in run.accumulated]]
        uv = det.camera_uv[[p[1] for p in run.accumulated]]
        result.final_errors = reprojection_errors(run.H_best, xy, uv)
    return result


def segment_matches(
    det: DetectionSet, H: np.ndarray, frames: list[int], config: RefineConfig
) -> list[tuple[int, int, int]]:
    """(frame, camera row, lidar row) of H's greedy matches in `frames`, block-sampled per frame as Algorithm 1
    accumulates them."""
    pairs: list[tuple[int, int, int]] = []
    for frame in frames:
        camera_rows, lidar_rows = det.camera_rows[frame], det.lidar_rows[frame]
        lidar_index, camera_index = frame_matches(
            H, det.lidar_xy[lidar_rows], det.camera_uv[camera_rows], config.gate_px
        )
        if len(lidar_index):
            kept = block_sample(
                det.camera_uv[camera_rows][camera_index], det.image_size, config.block_px, config.block_stride
            )
            pairs.extend(
                (frame, int(camera_rows[camera_index[k]]), int(lidar_rows[lidar_index[k]])) for k in kept
            )
    return pairs


def final_passes(
    det: DetectionSet,
    H: np.ndarray,
    accumulated: list[tuple[int, int, int]],
    first_frame: int,
    config: RefineConfig,
    result: RefineResult,
    cached: FrameScores | None = None,
) -> tuple[np.ndarray, list[tuple[int, int, int]]]:
    """(H, accumulated pairs) after up to `config.final_passes` offline passes over frames first_frame.. : each
    re-matches every frame under the H in force and recalibrates from those pairs; a pass is kept only while it
    lowers the fair score on those frames (the acceptance rule of every recalibration). On a recording shorter than
    `interval_frames` these are its only recalibrations. Each pass is a row of result.evolution. cached: H's
    scores of the frames from first_frame on so far, if the online pass has them (`scores_through`)."""
    frames = list(range(first_frame, det.frames))
    scores = scores_through(cached, H, det, first_frame, det.frames - 1, config.gate_px, config.score_cap_px)
    score = scores.fair()
    own_aed = scores.own_aed() if config.final_passes else float("nan")
    for _ in range(config.final_passes):
        pairs = segment_matches(det, H, frames, config)
        try:
            candidate = recalibrate(det, pairs, config)
        except DegenerateError:
            break
        candidate_scores = FrameScores(candidate).add(det, frames, config.gate_px, config.score_cap_px)
        candidate_score, candidate_aed = candidate_scores.fair(), candidate_scores.own_aed()
        updated = candidate_score < score
        result.evolution.append(
            {
                "interval_start": first_frame,
                "interval_end": det.frames - 1,
                "pairs": len(pairs),
                "aed_new_px": candidate_aed,
                "aed_best_px": own_aed,
                "score_new_px": candidate_score,
                "score_best_px": score,
                "updated": bool(updated),
            }
        )
        if not updated:
            break
        H, score, own_aed, accumulated = candidate, candidate_score, candidate_aed, pairs
    return H, accumulated


def monitor_settings(config: RefineConfig) -> MonitorSettings:
    return MonitorSettings(
        window=config.monitor_window,
        baseline_frames=config.monitor_baseline_frames,
        threshold=config.monitor_threshold,
        min_shift_px=config.monitor_min_shift_px,
        regions=config.monitor_regions,
        persist=config.monitor_persist,
    )


def motion_settings(config: RefineConfig) -> MotionSettings:
    """The camera-move test's settings (pixels as given: scale `config` to the image first)."""
    return MotionSettings(
        frames=config.image_motion_frames,
        threshold=config.image_motion_threshold,
        min_shift_px=config.image_motion_min_shift_px,
        persist=config.image_motion_persist,
    )


def _residual_entries(H: np.ndarray, det: DetectionSet, frames: range, gate: float) -> list[Entry]:
    """The monitor's log entries of `frames` under H: matched camera points (K, 2) and residuals (K, 2), px."""
    entries = []
    for frame in frames:
        uv = det.camera_uv[det.camera_rows[frame]]
        xy = det.lidar_xy[det.lidar_rows[frame]]
        lidar_index, camera_index = frame_matches(H, xy, uv, gate)
        if len(lidar_index):
            entries.append(Entry(frame, uv[camera_index], uv[camera_index] - project(H, xy[lidar_index])))
        else:
            entries.append(Entry(frame, np.zeros((0, 2)), np.zeros((0, 2))))
    return entries


def _window_median_norm(log: list[Entry], frame: int, window: int) -> float:
    recent = [e.residuals for e in entries_from(log, frame - window + 1)]
    stacked = np.vstack(recent) if recent else np.zeros((0, 2))
    return float(np.linalg.norm(np.median(stacked, axis=0))) if len(stacked) >= 5 else float("inf")


def recalibrate(det: DetectionSet, pairs: list[tuple[int, int, int]], config: RefineConfig) -> np.ndarray:
    """Recalibrate(A): H (3, 3) fitted (RANSAC + robust refinement) to the block-sampled accumulated pairs.

    The paper keeps a new pair only where it falls in an unoccupied or more central grid block, so the
    fit sees the block-based sample of the whole accumulated set: per `block_px` block the pair nearest
    its center. Busy lanes then do not outweigh the rest of the view; against fitting every accumulated
    pair this lowered the truth-pair AED on 5 of 7 simulated bags (by up to 6 %).

    Raises:
        DegenerateError: too few or badly spread pairs (see `fit_homography`).
    """
    if not pairs:
        raise DegenerateError("no accumulated pairs to recalibrate from")
    xy = det.lidar_xy[[p[2] for p in pairs]]
    uv = det.camera_uv[[p[1] for p in pairs]]
    # a center the image border cuts across an axis is biased along it: that coordinate gets no weight
    weights = det.center_weights(config.border_margin_px)[[p[1] for p in pairs]]
    kept = block_sample(uv, det.image_size, config.block_px, config.block_stride)
    if len(kept) < 8:
        kept = np.arange(len(pairs))
    return fit_homography(xy[kept], uv[kept], config.gate_px / 2, weights=weights[kept]).H


def _recalibration_step(
    det: DetectionSet,
    H_best: np.ndarray,
    accumulated: list[tuple[int, int, int]],
    start_frame: int,
    frame: int,
    config: RefineConfig,
    result: RefineResult,
    cached: FrameScores | None,
) -> tuple[np.ndarray, FrameScores | None]:
    """Recalibrate from the accumulated pairs and keep the new H only if its fair score on frames
    start_frame..frame is lower: (the H kept, its scores of those frames). cached: H_best's scores so far
    (`scores_through`); a row of result.evolution either way."""
    xy = det.lidar_xy[[p[2] for p in accumulated]] if accumulated else np.zeros((0, 2))
    uv = det.camera_uv[[p[1] for p in accumulated]] if accumulated else np.zeros((0, 2))
    row: dict[str, float | int | bool] = {
        "interval_start": start_frame,
        "interval_end": frame,
        "pairs": len(accumulated),
    }
    try:
        H_new = recalibrate(det, accumulated, config)
    except DegenerateError:
        row.update(
            {
                "aed_new_px": float("nan"),
                "aed_best_px": aed(reprojection_errors(H_best, xy, uv)) if len(xy) else float("nan"),
                "score_new_px": float("nan"),
                "score_best_px": float("nan"),
                "updated": False,
            }
        )
        result.evolution.append(row)
        return H_best, cached
    new = FrameScores(H_new).add(det, range(start_frame, frame + 1), config.gate_px, config.score_cap_px)
    best = scores_through(cached, H_best, det, start_frame, frame, config.gate_px, config.score_cap_px)
    score_new, score_best = new.fair(), best.fair()
    updated = score_new < score_best
    row.update(
        {
            "aed_new_px": new.own_aed(),
            "aed_best_px": best.own_aed(),
            "score_new_px": score_new,
            "score_best_px": score_best,
            "updated": bool(updated),
        }
    )
    result.evolution.append(row)
    return (H_new, new) if updated else (H_best, best)
