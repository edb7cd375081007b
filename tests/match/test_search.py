"""The track-free label-free search: known answers from single frames, refusal of ambiguous sets."""

from __future__ import annotations

import numpy as np
import pytest

from calibrefine_cli.errors import AmbiguousError
from calibrefine_cli.geometry.homography import oriented, project, projective_depth
from calibrefine_cli.io.detections import DetectionSet
from calibrefine_cli.match.bootstrap import SupportScorer, bootstrap
from calibrefine_cli.match.evidence import combine, refuse_unless_confident
from calibrefine_cli.match.run import bootstrap_evidence
from calibrefine_cli.match.search import (
    CameraLimits,
    Support,
    camera_of,
    camera_problem,
    frame_hypotheses,
    height_consistency,
    plausible_cameras,
)
from tests.detections import detection_set

WIDTH, HEIGHT = 1920, 1080


def camera_homography(
    focal: float, center: tuple[float, float, float], yaw_deg: float, pitch_deg: float
) -> np.ndarray:
    """Ground (x, y, 0) -> pixels of a pinhole camera at `center` (m), heading yaw, tilted down by pitch."""
    yaw, pitch = np.radians(yaw_deg), np.radians(pitch_deg)
    forward = np.array([np.cos(yaw) * np.cos(pitch), np.sin(yaw) * np.cos(pitch), -np.sin(pitch)])
    right = np.array([np.sin(yaw), -np.cos(yaw), 0.0])
    rotation = np.stack([right, np.cross(forward, right), forward])
    K = np.array([[focal, 0, WIDTH / 2], [0, focal, HEIGHT / 2], [0, 0, 1.0]])
    plane = np.array([[1.0, 0, -center[0]], [0, 1.0, -center[1]], [0, 0, -center[2]]])
    H = K @ rotation @ plane
    return H / H[2, 2]


H_TRUE = camera_homography(1150.0, (-20.0, -15.0, 6.0), 40.0, 15.0)


OBJECT_HEIGHT_M = 1.5


def sparse_scene(
    H: np.ndarray,
    frames: int,
    seed: int,
    objects: int = 12,
    false_boxes: int = 1,
    lidar_frames: list[np.ndarray] | None = None,
) -> DetectionSet:
    """Objects (1.5 m tall) at new random places in every frame (no tracks); LiDAR sees all of them, in the
    camera's view or not, the camera those in view (3 px noise, box heights as the camera sees them) plus
    `false_boxes` boxes of nothing. lidar_frames: per frame, a 3x3 ground transform applied to the LiDAR's
    positions (the LiDAR reporting in another frame), so that H @ inverse(transform) explains that frame."""
    rng = np.random.default_rng(seed)
    uv_all: list[np.ndarray] = []
    boxes_all: list[np.ndarray] = []
    xy_all: list[np.ndarray] = []
    for frame in range(frames):
        frame_H = H
        camera = camera_of(frame_H[None], (WIDTH, HEIGHT))
        xy = rng.uniform([-25, -20], [45, 45], (objects, 2))
        depth = projective_depth(frame_H, xy)
        uv = project(frame_H, xy)
        inside = (
            (depth > 0)
            & (uv[:, 0] > 20)
            & (uv[:, 0] < WIDTH - 20)
            & (uv[:, 1] > 20)
            & (uv[:, 1] < HEIGHT - 20)
        )
        seen = uv[inside] + rng.normal(0, 3.0, (int(inside.sum()), 2))
        box_height = camera.focal_px[0] * camera.scale[0] * OBJECT_HEIGHT_M / depth[inside]
        seen = np.vstack([seen, rng.uniform([0, 300], [WIDTH, HEIGHT], (false_boxes, 2))])
        box_height = np.concatenate([box_height, rng.uniform(20, 120, false_boxes)])
        uv_all.append(seen)
        boxes_all.append(
            np.column_stack(
                [
                    seen[:, 0] - box_height,
                    seen[:, 1] - box_height / 2,
                    seen[:, 0] + box_height,
                    seen[:, 1] + box_height / 2,
                ]
            )
        )
        if lidar_frames is not None:
            xy = (np.column_stack([xy, np.ones(len(xy))]) @ lidar_frames[frame].T)[:, :2]
        xy_all.append(xy + rng.normal(0, 0.1, xy.shape))
    heights = [np.full(len(xy), OBJECT_HEIGHT_M) for xy in xy_all]
    return detection_set(uv_all, xy_all, (WIDTH, HEIGHT), boxes_all, heights)


def in_view_error(H: np.ndarray, truth: np.ndarray) -> float:
    """Median distance (px) between H and the truth over ground points the true camera sees."""
    grid = np.stack(np.meshgrid(np.linspace(-25, 45, 30), np.linspace(-20, 45, 30)), axis=-1).reshape(-1, 2)
    uv = project(truth, grid)
    seen = (
        (projective_depth(truth, grid) > 0)
        & (uv[:, 0] > 0)
        & (uv[:, 0] < WIDTH)
        & (uv[:, 1] > 0)
        & (uv[:, 1] < HEIGHT)
    )
    return float(np.median(np.linalg.norm(project(H, grid[seen]) - uv[seen], axis=1)))


def test_camera_of_recovers_focal_and_height() -> None:
    camera = camera_of(H_TRUE[None], (WIDTH, HEIGHT))
    assert camera.focal_px[0] == pytest.approx(1150.0, rel=1e-6)
    np.testing.assert_allclose(camera.center[0], [-20.0, -15.0, 6.0], atol=1e-6)
    assert abs(camera.axis_cosine[0]) < 1e-9 and camera.axis_ratio[0] == pytest.approx(1.0)
    assert plausible_cameras(H_TRUE[None], (WIDTH, HEIGHT), CameraLimits())[0]
    mirrored = H_TRUE @ np.diag([1.0, -1.0, 1.0])  # the ground seen from below: no camera above it makes this
    assert not plausible_cameras(mirrored[None], (WIDTH, HEIGHT), CameraLimits())[0]


def test_box_heights_that_no_camera_would_see_weaken_the_support() -> None:
    det = sparse_scene(H_TRUE, 6, seed=4, false_boxes=0)
    right = SupportScorer(det, 40.0, 0.5)(H_TRUE)
    det.camera_boxes[:, 1] -= 3 * (det.camera_boxes[:, 3] - det.camera_boxes[:, 1])  # boxes 7x too tall
    wrong = SupportScorer(det, 40.0, 0.5)(H_TRUE)
    # the same centers: only the heights differ, and matches whose heights no camera would see count for nothing
    assert right.matches > 50 and wrong.matches < right.matches / 2
    assert right.score > 0.8 * right.matches and wrong.score < 0
    np.testing.assert_allclose(height_consistency(np.array([1.0, 2.0, 0.5, 4.0, 8.0])), [1, 1, 1, 0, 0])


def test_random_assignments_rarely_look_like_a_camera() -> None:
    det = sparse_scene(H_TRUE, 1, seed=3, objects=14, false_boxes=0)
    camera_uv, lidar_xy = [det.camera_uv[det.camera_rows[0]]], [det.lidar_xy[det.lidar_rows[0]]]
    H = frame_hypotheses(camera_uv, lidar_xy, (WIDTH, HEIGHT), 200_000, np.random.default_rng(0))
    # of 200,000 random assignments of 4 boxes, well under 1 % give a homography a camera could make
    assert 0 < len(H) < 2000


@pytest.mark.parametrize("frames", [16, 8])
def test_single_frames_without_tracks_give_the_true_homography(frames: int) -> None:
    det = sparse_scene(H_TRUE, frames, seed=11)
    result = bootstrap(det, frame_samples=400_000, seed=0)
    assert in_view_error(result.H, H_TRUE) < 8.0
    evidence = bootstrap_evidence(result, det)
    assert evidence.confidence >= 0.5
    refuse_unless_confident(evidence, 0.25)


def test_two_equally_supported_homographies_are_refused() -> None:
    # odd frames: the LiDAR reports in a frame turned by 90 degrees and shifted 40 m; H_TRUE explains the even
    # frames, H_TRUE @ inverse(turn) the odd ones, each as well as the other
    angle = np.pi / 2
    turn = np.array([[np.cos(angle), -np.sin(angle), 40.0], [np.sin(angle), np.cos(angle), 0.0], [0, 0, 1.0]])
    frames = [np.eye(3) if frame % 2 == 0 else turn for frame in range(16)]
    det = sparse_scene(H_TRUE, 16, seed=5, lidar_frames=frames)
    result = bootstrap(det, frame_samples=400_000, seed=0)
    found = [
        in_view_error(a.H, H) for a in result.alternatives for H in (H_TRUE, H_TRUE @ np.linalg.inv(turn))
    ]
    assert min(found) < 10.0  # the search finds at least one of the two
    evidence = bootstrap_evidence(result, det)
    with pytest.raises(AmbiguousError, match="two different homographies explain the detections"):
        refuse_unless_confident(evidence, 0.25)


def test_too_few_detections_are_refused_not_answered() -> None:
    det = sparse_scene(H_TRUE, 2, seed=2, objects=5, false_boxes=0)
    with pytest.raises(AmbiguousError, match="do not determine H"):
        refuse_unless_confident(bootstrap_evidence(bootstrap(det, frame_samples=100_000), det), 0.25)


def support(score: float, coverage: float, explained: float = 0.9, matches: int = 80) -> Support:
    return Support(score, matches, explained, 0, [], coverage)


def test_confidence_is_the_weakest_term_at_its_documented_limits() -> None:
    limits = combine(support(30.0, 20.0, 0.1, 10), [support(24.0, 17.0)], 0.0375 * WIDTH, WIDTH, 8, 40)
    assert limits.support_advantage == pytest.approx(0.15) and limits.coverage_advantage == pytest.approx(
        0.15
    )
    for term in ("margin", "explained_fraction", "matches", "spread"):
        assert limits.terms[term] == pytest.approx(0.25)
    # boxes nobody explains shift every support alike: the advantage, not the sign, decides
    offset = combine(support(-60.0, 50.0, 0.6), [support(-120.0, 49.0)], 2.0, WIDTH, 30, 200)
    assert offset.support_advantage == pytest.approx(0.3) and offset.confidence > 0.6
    # static clutter: supports alike, but the alternative's matches pile up in few blocks
    clutter = combine(support(10.0, 150.0), [support(9.0, 90.0)], 2.0, WIDTH, 30, 300)
    assert clutter.coverage_advantage == pytest.approx(0.4) and clutter.confidence > 0.8
    ambiguous = combine(support(10.0, 100.0), [support(9.0, 98.0)], 2.0, WIDTH, 30, 300)
    assert ambiguous.confidence < 0.05 and ambiguous.weakest() == "margin"


def test_each_alternative_must_be_close_in_both_measures_to_be_a_rival() -> None:
    # a crowded bag (seed 1203): the runner-up is close in support but covers 23 % fewer blocks, another is close in
    # coverage but far behind in support; neither explains the detections almost as well as H
    own = support(-670.0, 410.0)
    close_in_support, close_in_coverage = support(-840.0, 315.0), support(-1395.0, 392.0)
    apart = combine(own, [close_in_support, close_in_coverage], 2.0, WIDTH, 200, 3554)
    assert apart.terms["margin"] > 0.25  # each alternative is clearly behind on one measure
    # the closest alternative (its better measure the weakest: support, 0.20 per box) is the one reported
    assert apart.support_advantage == pytest.approx(725 / 3554) and apart.coverage_advantage == pytest.approx(
        18 / 410
    )
    rival = combine(own, [close_in_support, close_in_coverage, support(-700.0, 400.0)], 2.0, WIDTH, 200, 3554)
    assert rival.terms["margin"] < 0.1  # one alternative close in both is a rival


def per_frame(scores: np.ndarray, coverage: float) -> Support:
    """A support made of per-frame scores (frames 0..F-1)."""
    frame_scores = np.column_stack([np.arange(len(scores)), scores]).astype(float)
    return Support(float(scores.sum()), 80, 0.25, 0, [], coverage, frame_scores)


def test_a_lead_in_every_part_of_a_long_capture_singles_h_out() -> None:
    # a busy intersection (bump benchmark seed 911: 11,070 camera boxes over 300 frames): H ahead of the runner-up by
    # 0.11 per camera box and 14 % in coverage, too little for either advantage, but in each of the ten 3 s blocks
    rng = np.random.default_rng(3)
    own = per_frame(-9.7 + rng.normal(0, 2.0, 300), 428.0)
    runner_up = per_frame(own.frame_scores[:, 1] - 4.1 + rng.normal(0, 2.0, 300), 370.0)
    busy = combine(own, [runner_up], 2.0, WIDTH, 300, 11070)
    assert busy.support_advantage is not None and 0.09 < busy.support_advantage < 0.13
    assert busy.coverage_advantage == pytest.approx(58 / 428)
    assert busy.lead_blocks == (10, 10) and busy.terms["margin"] > 0.95
    # the same lead where H covers fewer image blocks than the alternative: static clutter may be what leads
    clutter = combine(own, [per_frame(runner_up.frame_scores[:, 1], 440.0)], 2.0, WIDTH, 300, 11070)
    assert clutter.terms["margin"] < 0.25
    # a lead over six blocks (18 s) is not enough for the test (p = 1/64 with every block led)
    six = combine(
        per_frame(own.frame_scores[:180, 1], 428.0),
        [per_frame(runner_up.frame_scores[:180, 1], 370.0)],
        2.0,
        WIDTH,
        180,
        6642,
    )
    assert six.lead_blocks == (6, 6) and six.terms["margin"] < 0.25
    # nor a lead in 9 of 10 blocks where the runner-up wins the other by more than H leads any (p = 0.04) ...
    mixed = runner_up.frame_scores[:, 1].copy()
    mixed[120:150] += 30.0  # the runner-up ahead in the fifth block, by about 780 against H's 120 a block
    nine = combine(own, [per_frame(mixed, 370.0)], 2.0, WIDTH, 300, 11070)
    assert nine.lead_blocks == (9, 10) and nine.terms["margin"] < 0.25
    # ... but one lost by a fraction of H's lead elsewhere is a near tie (bump benchmark seed 917: -7.6 against
    # 72-196 in the other nine blocks): signed ranks, p = 2/1024
    near_tie = runner_up.frame_scores[:, 1].copy()
    near_tie[120:150] = own.frame_scores[120:150, 1] + 0.3  # the runner-up ahead in the fifth block, by 9
    close = combine(own, [per_frame(near_tie, 370.0)], 2.0, WIDTH, 300, 11070)
    assert close.lead_blocks == (9, 10) and 0.8 < close.terms["margin"] < 0.9


def test_frame_scores_add_up_to_the_support() -> None:
    det = sparse_scene(H_TRUE, 12, seed=4)
    found = SupportScorer(det, 30.0, 0.0)(H_TRUE)
    assert len(found.frame_scores) == 12 and found.frame_scores[:, 1].sum() == pytest.approx(found.score)


def test_a_segment_after_a_bump_pools_the_earlier_segments_lead() -> None:
    # a 1.0 deg bump at sweep 150 of a busy 300-sweep site (bump benchmark seed 913): the post-bump segment's 128
    # frames are four blocks, all led, with advantages of 0.14 and 0.12 against the closest rival: refused alone
    rng = np.random.default_rng(5)
    own = per_frame(-9.7 + rng.normal(0, 2.0, 128), 428.0)
    rival = per_frame(own.frame_scores[:, 1] - 4.5 + rng.normal(0, 2.0, 128), 377.0)
    alone = combine(own, [rival], 2.0, WIDTH, 128, 4167)
    assert alone.lead_blocks == (4, 4) and alone.terms["margin"] < 0.25
    # the H before the flag led the same (constant) rival in all five blocks of its frames: 9 of 9 (p = 0.002)
    pooled = combine(own, [rival], 2.0, WIDTH, 128, 4167, [np.array([118.0, 119.0, 120.0, 121.0, 122.0])])
    assert pooled.lead_blocks == (9, 9) and pooled.terms["margin"] > 0.8
    # an earlier segment where the rival led once, by more than H leads any block, is no such evidence (p = 0.06)
    once = combine(own, [rival], 2.0, WIDTH, 128, 4167, [np.array([118.0, 119.0, 120.0, 121.0, -1000.0])])
    assert once.lead_blocks == (8, 9) and once.terms["margin"] < 0.25


def test_camera_problem_names_the_limit_a_homography_breaks() -> None:
    xy = np.array([[20.0, 20.0]])
    assert camera_problem(oriented(H_TRUE, xy), (1920, 1080)) is None
    stretched = camera_problem(oriented(H_TRUE @ np.diag([2.0, 1.0, 1.0]), xy), (1920, 1080))
    assert stretched is not None and "no focal length" in stretched
    # a lens of 12,000 px on a 1920 px image (a 9 deg field of view): narrower than the limits allow
    narrow = camera_homography(12000.0, (-20.0, -15.0, 6.0), 40.0, 15.0)
    found = camera_problem(oriented(narrow, xy), (1920, 1080))
    assert found is not None and "focal length would be 6.25 image widths" in found
    both = plausible_cameras(np.stack([H_TRUE, narrow]), (1920, 1080), CameraLimits())
    assert both.tolist() == [True, False]
