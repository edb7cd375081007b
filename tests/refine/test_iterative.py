import numpy as np

from calibrefine_cli.config import RefineConfig
from calibrefine_cli.detect.motion import CameraMove
from calibrefine_cli.geometry.homography import project, reprojection_errors
from calibrefine_cli.io.detections import DetectionSet
from calibrefine_cli.refine.iterative import (
    FrameScores,
    fair_score,
    frame_matches,
    iterative_refinement,
    scores_through,
)
from calibrefine_cli.refine.monitor import ChangeMonitor, Entry, MonitorSettings
from tests.detections import detection_set

H_TRUE = np.array([[631.4, -516.0, 1270.5], [109.4, 23.2, 4576.7], [0.52, 0.11, 1.0]])


def synthetic(
    frames: int, rng: np.random.Generator, bump_frame: int | None = None, bump_px: float = 0.0
) -> DetectionSet:
    uv_all: list[np.ndarray] = []
    xy_all: list[np.ndarray] = []
    for frame in range(frames):
        xy = rng.uniform([6, -25], [50, 25], (14, 2))
        uv = project(H_TRUE, xy)
        inside = (uv[:, 0] > 0) & (uv[:, 0] < 1920) & (uv[:, 1] > 0) & (uv[:, 1] < 1080)
        uv = uv[inside] + rng.normal(0, 2.0, (inside.sum(), 2))
        if bump_frame is not None and frame >= bump_frame:
            uv = uv + np.array([bump_px, 0.0])
        extra = rng.uniform([0, 0], [1920, 1080], (2, 2))  # camera-only objects
        uv = np.vstack([uv, extra])
        xy_all.append(xy)
        uv_all.append(uv)
    return detection_set(uv_all, xy_all)


def frame_of(flag: dict[str, int | bool | None], key: str) -> int:
    """A frame of a decalibration flag (-1: not yet)."""
    value = flag[key]
    assert isinstance(value, int), flag
    return value


def truth_aed(H: np.ndarray) -> float:
    grid = np.stack(np.meshgrid(np.linspace(8, 45, 12), np.linspace(-20, 20, 12)), -1).reshape(-1, 2)
    uv = project(H_TRUE, grid)
    inside = (uv[:, 0] > 0) & (uv[:, 0] < 1920) & (uv[:, 1] > 0) & (uv[:, 1] < 1080)
    return float(reprojection_errors(H, grid[inside], uv[inside]).mean())


def test_algorithm_1_improves_a_perturbed_coarse_matrix() -> None:
    det = synthetic(300, np.random.default_rng(0))
    perturbed = H_TRUE @ np.array([[1.01, 0.004, 0.15], [-0.003, 0.99, 0.1], [0.0, 0.0, 1.0]])
    before = truth_aed(perturbed)
    result = iterative_refinement(det, perturbed, RefineConfig(interval_frames=50))
    after = truth_aed(result.H)
    assert before > 8.0 and after < 0.3 * before and after < 1.5
    assert any(row["updated"] for row in result.evolution)
    assert not result.flags


def test_a_capture_shorter_than_the_interval_is_refined_by_the_final_passes() -> None:
    """60 frames, interval 100: the online pass never recalibrates; the final passes (re-match every frame, refit,
    kept while the fair score falls) bring a perturbed matrix to the truth."""
    det = synthetic(60, np.random.default_rng(3))
    perturbed = H_TRUE @ np.array([[1.01, 0.004, 0.15], [-0.003, 0.99, 0.1], [0.0, 0.0, 1.0]])
    online = iterative_refinement(det, perturbed, RefineConfig(interval_frames=100, final_passes=0))
    assert not online.evolution and np.allclose(online.H, perturbed)
    result = iterative_refinement(det, perturbed, RefineConfig(interval_frames=100))
    before, after = truth_aed(perturbed), truth_aed(result.H)
    assert before > 8.0 and after < 1.5
    kept = [row for row in result.evolution if row["updated"]]
    assert kept and all(row["score_new_px"] < row["score_best_px"] for row in kept)
    assert len(result.pairs) > 100 and np.isclose(result.final_errors.mean(), truth_aed(result.H), atol=3.0)


def test_bump_is_flagged_and_recovered() -> None:
    det = synthetic(400, np.random.default_rng(1), bump_frame=150, bump_px=12.0)
    result = iterative_refinement(det, H_TRUE, RefineConfig(interval_frames=100))
    assert len(result.flags) == 1
    flagged, reconverged = (frame_of(result.flags[0], key) for key in ("flagged_frame", "reconverged_frame"))
    assert 150 <= flagged <= 200
    assert 0 <= reconverged <= 350
    bumped = np.array([[1, 0, 12.0], [0, 1, 0], [0, 0, 1]]) @ H_TRUE
    grid = np.stack(np.meshgrid(np.linspace(8, 45, 10), np.linspace(-20, 20, 10)), -1).reshape(-1, 2)
    uv = project(bumped, grid)
    inside = (uv[:, 0] > 0) & (uv[:, 0] < 1920) & (uv[:, 1] > 0) & (uv[:, 1] < 1080)
    assert reprojection_errors(result.H, grid[inside], uv[inside]).mean() < 2.5


def tracked_traffic(
    frames: int, rng: np.random.Generator, bump_frame: int | None = None, bump_px: float = 0.0
) -> DetectionSet:
    """Objects that cross the scene over 50-130 frames, each with its own lasting box-center bias (a tall truck's
    center sits higher than a car's): residuals that are correlated from frame to frame, as on a real site."""
    objects: list[
        tuple[int, int, np.ndarray, np.ndarray, np.ndarray]
    ] = []  # start, end, start xy, velocity, bias
    for start in range(-130, frames, 6):
        life = int(rng.integers(50, 130))
        begin = rng.uniform([8, -25], [45, 25])
        velocity = rng.normal(0, 0.25, 2)
        bias = np.array([rng.normal(0, 2.0), -abs(rng.normal(0, 5.0))])
        objects.append((start, start + life, begin, velocity, bias))
    uv_all: list[np.ndarray] = []
    xy_all: list[np.ndarray] = []
    for frame in range(frames):
        present = [o for o in objects if o[0] <= frame < o[1]]
        xy = np.array([o[2] + (frame - o[0]) * o[3] for o in present]).reshape(-1, 2)
        uv = project(H_TRUE, xy) + np.array([o[4] for o in present]).reshape(-1, 2)
        uv = uv + rng.normal(0, 2.0, uv.shape)
        if bump_frame is not None and frame >= bump_frame:
            uv = uv + np.array([bump_px, 0.0])
        inside = (uv[:, 0] > 0) & (uv[:, 0] < 1920) & (uv[:, 1] > 0) & (uv[:, 1] < 1080)
        uv_all.append(uv[inside])
        xy_all.append(xy)
    return detection_set(uv_all, xy_all)


def test_the_monitor_stays_silent_on_a_stable_camera_whose_traffic_biases_the_residuals() -> None:
    for seed in (3, 4):
        det = tracked_traffic(700, np.random.default_rng(seed))
        result = iterative_refinement(det, H_TRUE, RefineConfig())
        assert result.flags == [], result.flags
        assert len(result.segments) == 1 and result.segments[0].last_frame == 699
        assert any(m["statistic"] > 0 for m in result.monitor)  # it was testing, not blind


def test_a_bump_in_biased_traffic_is_flagged_and_splits_the_recording_into_segments() -> None:
    det = tracked_traffic(600, np.random.default_rng(5), bump_frame=300, bump_px=12.0)
    result = iterative_refinement(det, H_TRUE, RefineConfig())
    kept = [f for f in result.flags if not f.get("dismissed")]
    flagged = frame_of(kept[0], "flagged_frame") if kept else -1
    assert len(kept) == 1 and 300 <= flagged <= 350, result.flags
    first, last = result.segments
    assert first.first_frame == 0 and last.first_frame == first.last_frame + 1 == flagged + 1
    assert last.last_frame == 599
    # the second segment's H is the first's moved by the bump
    grid = np.stack(np.meshgrid(np.linspace(10, 40, 8), np.linspace(-15, 15, 8)), -1).reshape(-1, 2)
    moved = (project(last.H, grid) - project(first.H, grid)).mean(axis=0)
    assert abs(moved[0] - 12.0) < 4.0 and abs(moved[1]) < 4.0, moved


def test_a_camera_move_the_images_show_is_flagged_at_its_frame() -> None:
    # a 5 px pan at frame 150: under the residual monitor's smallest shift (7.5 px), so it alone never flags it
    det = synthetic(400, np.random.default_rng(1), bump_frame=150, bump_px=5.0)
    bumped = np.array([[1, 0, 5.0], [0, 1, 0], [0, 0, 1]]) @ H_TRUE
    alone = iterative_refinement(det, H_TRUE, RefineConfig(interval_frames=100))
    assert alone.flags == []
    moves = [CameraMove(150, np.array([4.6, 0.3]))]  # as the registration measures it (within a pixel)
    result = iterative_refinement(det, H_TRUE, RefineConfig(interval_frames=100), camera_moves=moves)
    assert len(result.flags) == 1 and not result.flags[0].get("dismissed")
    assert result.flags[0]["flagged_frame"] == 150 and result.flags[0]["source"] == "image"
    assert [(s.first_frame, s.last_frame) for s in result.segments] == [(0, 149), (150, 399)]
    grid = np.stack(np.meshgrid(np.linspace(8, 45, 10), np.linspace(-20, 20, 10)), -1).reshape(-1, 2)
    uv = project(bumped, grid)
    inside = (uv[:, 0] > 0) & (uv[:, 0] < 1920) & (uv[:, 1] > 0) & (uv[:, 1] < 1080)
    assert reprojection_errors(result.H, grid[inside], uv[inside]).mean() < 1.5
    assert reprojection_errors(alone.H, grid[inside], uv[inside]).mean() > 2.0


def test_an_image_move_the_matches_do_not_bear_out_is_dismissed() -> None:
    # the image moved but the matches did not (the camera and the LiDAR on one pole, moved together): the matrix
    # before the flag still explains the later frames best
    det = synthetic(400, np.random.default_rng(2))
    moves = [CameraMove(150, np.array([9.0, 0.0]))]
    result = iterative_refinement(det, H_TRUE, RefineConfig(interval_frames=100), camera_moves=moves)
    assert len(result.flags) == 1 and result.flags[0]["dismissed"]
    assert len(result.segments) == 1 and truth_aed(result.H) < 1.5


def test_the_coarse_pairs_after_a_camera_move_do_not_pull_the_first_views_matrix() -> None:
    # the coarse fit saw the boxes in the first view (`detect.motion.in_first_view`); the refinement sees them as
    # recorded, so the initial set A keeps the pairs before the move only: the first segment's refits, from a coarse
    # matrix 7 px off, reach the first view's matrix instead of a compromise with a camera moved 20 px
    det = synthetic(400, np.random.default_rng(3), bump_frame=150, bump_px=20.0)
    bumped = np.array([[1, 0, 20.0], [0, 1, 0], [0, 0, 1]]) @ H_TRUE
    coarse_pairs = []
    for frame in range(det.frames):
        camera_rows, lidar_rows = det.camera_rows[frame], det.lidar_rows[frame]
        H = H_TRUE if frame < 150 else bumped
        lidar_index, camera_index = frame_matches(
            H, det.lidar_xy[lidar_rows], det.camera_uv[camera_rows], 30.0
        )
        coarse_pairs += [
            (frame, int(camera_rows[c]), int(lidar_rows[k]))
            for k, c in zip(lidar_index, camera_index, strict=True)
        ]
    moves = [CameraMove(150, np.array([19.6, 0.4]))]
    coarse = np.array([[1, 0, 6.0], [0, 1, -4.0], [0, 0, 1]]) @ H_TRUE
    result = iterative_refinement(
        det, coarse, RefineConfig(interval_frames=50), initial_pairs=coarse_pairs, camera_moves=moves
    )
    assert [(s.first_frame, s.last_frame) for s in result.segments] == [(0, 149), (150, 399)]
    assert truth_aed(result.segments[0].H) < 1.5


def test_a_second_move_while_the_first_awaits_verification_moves_the_projection_along() -> None:
    # 8 px at frame 150, then 6 px more at 160, before the first flag is verified: one flag that records the later
    # move, and the final H follows both (14 px in all)
    det = synthetic(400, np.random.default_rng(5), bump_frame=150, bump_px=8.0)
    for frame in range(160, det.frames):
        rows = det.camera_rows[frame]
        det.camera_uv[rows] += np.array([6.0, 0.0])
    moves = [CameraMove(150, np.array([8.2, 0.1])), CameraMove(160, np.array([5.8, -0.2]))]
    result = iterative_refinement(det, H_TRUE, RefineConfig(interval_frames=100), camera_moves=moves)
    assert len(result.flags) == 1 and not result.flags[0].get("dismissed")
    assert [move["frame"] for move in result.flags[0]["later_moves"]] == [160]
    moved = np.array([[1, 0, 14.0], [0, 1, 0], [0, 0, 1]]) @ H_TRUE
    grid = np.stack(np.meshgrid(np.linspace(8, 45, 10), np.linspace(-20, 20, 10)), -1).reshape(-1, 2)
    uv = project(moved, grid)
    inside = (uv[:, 0] > 0) & (uv[:, 0] < 1920) & (uv[:, 1] > 0) & (uv[:, 1] < 1080)
    assert reprojection_errors(result.H, grid[inside], uv[inside]).mean() < 1.5


def test_scores_continued_from_a_cache_equal_scores_from_scratch() -> None:
    """The recalibrations continue H_best's scores rather than score every frame again: the continued scores must
    be exactly those from scratch, and a cache of another matrix or another first frame must not be used."""
    det = synthetic(120, np.random.default_rng(5))
    other = H_TRUE @ np.array([[1.01, 0.0, 0.2], [0.0, 0.99, 0.1], [0.0, 0.0, 1.0]])
    gate, cap = 60.0, 40.0
    fresh = FrameScores(other).add(det, range(10, 120), gate, cap)
    cached = FrameScores(other).add(det, range(10, 60), gate, cap)
    continued = scores_through(cached, other, det, 10, 119, gate, cap)
    assert continued.frames == list(range(10, 120))
    assert continued.fair() == fresh.fair() == fair_score(other, det, list(range(10, 120)), gate, cap)
    assert continued.own_aed() == fresh.own_aed()
    assert 1.0 < fresh.own_aed() < fresh.fair() < cap  # a matrix off the truth, with unmatched detections
    truth = scores_through(
        FrameScores(other).add(det, range(10, 60), gate, cap), H_TRUE, det, 10, 119, gate, cap
    )
    assert truth.fair() == FrameScores(H_TRUE).add(det, range(10, 120), gate, cap).fair() < fresh.fair()
    later = scores_through(
        FrameScores(other).add(det, range(0, 60), gate, cap), other, det, 10, 119, gate, cap
    )
    assert later.frames == list(range(10, 120)) and later.fair() == fresh.fair()


def test_the_monitor_catching_up_on_a_log_gives_the_verdict_of_testing_it_frame_by_frame() -> None:
    """After a reset the monitor first tests the frames of the log it has not seen, in order: its verdict on the
    last frame must be the one it reaches testing every frame as it comes (here, a 15 px shift from frame 150)."""
    rng = np.random.default_rng(2)
    log = []
    for frame in range(220):
        points = rng.uniform([0, 0], [1920, 1080], (8, 2))
        residuals = rng.normal(0, 2.0, (8, 2)) + (np.array([15.0, 0.0]) if frame >= 150 else 0.0)
        log.append(Entry(frame, points, residuals))
    settings = MonitorSettings(
        window=20, baseline_frames=200, threshold=5.0, min_shift_px=4.0, regions=2, persist=1
    )
    as_they_come = ChangeMonitor(settings, (1920, 1080))
    verdicts = [as_they_come.test(log[: frame + 1], frame) for frame in range(len(log))]
    assert not any(v.statistic > settings.threshold for v in verdicts[:150])
    assert verdicts[165].statistic > settings.threshold
    for last in (100, 165, 219):
        catching_up = ChangeMonitor(settings, (1920, 1080))
        verdict = catching_up.test(log[: last + 1], last)
        assert verdict.statistic == verdicts[last].statistic and verdict.tested == verdicts[last].tested
        assert np.array_equal(verdict.shift, verdicts[last].shift)
    as_they_come.reset()
    assert as_they_come.test(log, 219).statistic == verdicts[219].statistic


def test_a_shift_that_only_one_part_of_the_image_has_matches_for_is_not_a_flag() -> None:
    """A sparse scene: every match lies in one quarter of the image, so a window is two or three vehicles and no
    second part can show that the whole image moved. The same 15 px shift that flags when the matches cover the
    image must not exceed the threshold there (a stable 3,000-sweep bag got a false flag that way)."""
    rng = np.random.default_rng(4)
    settings = MonitorSettings(
        window=20, baseline_frames=200, threshold=5.0, min_shift_px=4.0, regions=2, persist=1
    )

    def largest_statistic(high: tuple[float, float]) -> float:
        monitor = ChangeMonitor(settings, (1920, 1080))
        log = []
        statistics = []
        for frame in range(220):
            points = rng.uniform([0, 0], high, (8, 2))
            residuals = rng.normal(0, 2.0, (8, 2)) + (np.array([15.0, 0.0]) if frame >= 150 else 0.0)
            log.append(Entry(frame, points, residuals))
            statistics.append(monitor.test(log, frame).statistic)
        return max(statistics)

    assert largest_statistic((1920, 1080)) > 2 * settings.threshold
    assert largest_statistic((900, 500)) <= settings.threshold
