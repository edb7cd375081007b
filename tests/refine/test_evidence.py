"""The final H's evidence: the label-free search's H stays its rival wherever either of them matches; the spread
resamples objects, not frames."""

import numpy as np

from calibrefine_cli.config import Config
from calibrefine_cli.geometry.homography import project
from calibrefine_cli.io.detections import DetectionSet
from calibrefine_cli.match.bootstrap import gated_matches
from calibrefine_cli.match.evidence import bootstrap_spread
from calibrefine_cli.refine.evidence import final_evidence
from tests.detections import detection_set
from tests.match.test_search import H_TRUE, sparse_scene


def test_an_h_that_agrees_with_the_search_only_on_its_own_few_matches_is_judged_against_it() -> None:
    # a wrong H that equals the true one at a ground point in view (20, 20) and drifts off away from it, the way a
    # coarse fit of one car's matches does: on its own matches the two agree, on the search's many they do not
    det = sparse_scene(H_TRUE, 60, seed=7)
    x0, y0, slope = 20.0, 20.0, 0.03
    drift = np.array([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [slope, 0.0, 1.0 - slope * x0]])
    wrong = H_TRUE @ drift
    assert np.allclose(project(wrong, np.array([[x0, y0]])), project(H_TRUE, np.array([[x0, y0]])))
    gate = 40.0
    pairs = gated_matches(wrong, det, gate)
    evidence = final_evidence(det, wrong, pairs, Config(), 1.0, [H_TRUE])
    assert evidence.support_advantage is not None and evidence.support_advantage < 0
    assert evidence.confidence == 0.0  # refused: the search's H explains the detections far better
    right = final_evidence(det, H_TRUE, gated_matches(H_TRUE, det, gate), Config(), 1.0, [H_TRUE])
    assert right.confidence > 0.5  # the search's own H is no rival of itself


def moving_objects(count: int, frames: int, seed: int, H: np.ndarray = H_TRUE) -> DetectionSet:
    """`count` objects driving straight across the view (10 m/s, 10 Hz) for `frames` frames, seen by both sensors
    (3 px, 0.1 m noise) as H (3, 3) relates them, as a short capture shows them."""
    rng = np.random.default_rng(seed)
    start = rng.uniform([0, 0], [25, 35], (count, 2))
    heading = rng.uniform(0, 2 * np.pi, count)
    velocity = 1.0 * np.column_stack([np.cos(heading), np.sin(heading)])  # m per frame
    uv_all, xy_all, boxes_all = [], [], []
    for frame in range(frames):
        xy = start + frame * velocity
        uv = project(H, xy) + rng.normal(0, 3.0, (count, 2))
        uv_all.append(uv)
        xy_all.append(xy + rng.normal(0, 0.1, xy.shape))
        boxes_all.append(np.column_stack([uv - 40.0, uv + 40.0]))
    heights = [np.full(count, 1.5) for _ in range(frames)]
    return detection_set(uv_all, xy_all, (1920, 1080), boxes_all, heights)


def test_an_h_resting_on_two_objects_is_refused_however_many_frames_show_them() -> None:
    # 40 frames of two objects: a frame bootstrap refits on every frame's two objects and barely moves; resampling
    # the objects shows that H rests on two tracks
    two = moving_objects(2, 40, seed=3)
    pairs = gated_matches(H_TRUE, two, 40.0)
    rows = np.array([p[2] for p in pairs])
    xy, uv = two.lidar_xy[rows], two.camera_uv[np.array([p[1] for p in pairs])]
    frames = np.array([p[0] for p in pairs])
    assert bootstrap_spread(H_TRUE, xy, uv, frames, 40.0) < 0.01 * 1920
    evidence = final_evidence(two, H_TRUE, pairs, Config(), 1.0, [])
    assert evidence.terms["spread"] < 0.25 and evidence.confidence < 0.25
    # the refusal says why in words: not "H moves by inf px"
    assert evidence.spread_px == float("inf") and "too few distinct objects" in evidence.reason()
    many = moving_objects(12, 40, seed=3)
    assert final_evidence(many, H_TRUE, gated_matches(H_TRUE, many, 40.0), Config(), 1.0, []).confidence > 0.8


def test_the_earlier_segments_lead_counts_where_their_h_covers_the_image_at_least_as_well() -> None:
    # a rival 60 px off the true H; before the flag (180 frames, six blocks) and after it (120 frames, four)
    rival = np.array([[1.0, 0.0, 60.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]) @ H_TRUE
    before, after = sparse_scene(H_TRUE, 180, seed=11), sparse_scene(H_TRUE, 120, seed=12)
    pairs = gated_matches(H_TRUE, after, 40.0)
    alone = final_evidence(after, H_TRUE, pairs, Config(), 1.0, [rival])
    assert alone.lead_blocks == (4, 4)
    pooled = final_evidence(after, H_TRUE, pairs, Config(), 1.0, [rival], [(before, H_TRUE, np.zeros(2))])
    assert pooled.lead_blocks == (10, 10)
    # frames the rival explains: the earlier H covers less of the image there, so its blocks do not count
    explained_by_rival = sparse_scene(rival, 180, seed=11)
    other = final_evidence(
        after, H_TRUE, pairs, Config(), 1.0, [rival], [(explained_by_rival, H_TRUE, np.zeros(2))]
    )
    assert other.lead_blocks == (4, 4)


def test_an_h_that_fits_every_match_but_no_camera_makes_is_refused() -> None:
    # detections that agree with a homography stretching the ground's x axis twice as much as its y axis: the
    # sensors agree on every match and no rival is found, but no focal length makes the two axes perpendicular
    # and of one length, as wrong matches that a homography fits anyway do on a short capture
    stretched = H_TRUE @ np.diag([2.0, 1.0, 1.0])
    det = moving_objects(12, 40, seed=3, H=stretched)
    evidence = final_evidence(det, stretched, gated_matches(stretched, det, 40.0), Config(), 1.0, [])
    assert evidence.terms["margin"] == 1.0 and evidence.terms["matches"] == 1.0
    assert evidence.terms["camera"] == 0.0 and evidence.confidence == 0.0
    assert "no camera looking at the ground makes the best homography" in evidence.reason()
    assert evidence.to_dict()["camera_problem"] == evidence.camera_problem is not None
    right = moving_objects(12, 40, seed=3)
    fair = final_evidence(right, H_TRUE, gated_matches(H_TRUE, right, 40.0), Config(), 1.0, [])
    assert fair.terms["camera"] == 1.0 and fair.camera_problem is None and fair.confidence > 0.9
