from pathlib import Path

import numpy as np
import pytest
import torch

from calibrefine_cli.config import MatchConfig
from calibrefine_cli.errors import AmbiguousError, ModelError
from calibrefine_cli.geometry.homography import project, reprojection_errors
from calibrefine_cli.io.detections import DetectionSet
from calibrefine_cli.match.bootstrap import (
    Alternative,
    BootstrapResult,
    SupportScorer,
    ascended,
    bootstrap,
    gated_matches,
)
from calibrefine_cli.match.model import CFDConfig, CommonFeatureDiscriminator
from calibrefine_cli.match.run import prior_mask, select_pairs
from calibrefine_cli.match.train import (
    TrainingData,
    TrainSettings,
    batch_gradient,
    consecutive_runs,
    crop_groups,
    epochs_to_run,
    load_model,
    score_frames,
    steps_to_run,
    train_cfd,
    tune_threshold,
)
from tests.detections import detection_set

H_TRUE = np.array([[631.4, -516.0, 1270.5], [109.4, 23.2, 4576.7], [0.52, 0.11, 1.0]])


def moving_scene(frames: int, seed: int, objects: int = 12, camera_only: int = 2) -> DetectionSet:
    """Objects moving along straight lanes; half of the LiDAR objects lie outside the camera view."""
    rng = np.random.default_rng(seed)
    start = rng.uniform([-40, -40], [60, 40], (objects, 2))
    velocity = (
        rng.choice([-1, 1], (objects, 1))
        * rng.uniform(0.5, 1.2, (objects, 1))
        * rng.permutation(np.eye(2)[rng.integers(0, 2, objects)])
    )
    uv_all: list[np.ndarray] = []
    xy_all: list[np.ndarray] = []
    for frame in range(frames):
        xy = start + velocity * frame
        uv = project(H_TRUE, xy)
        depth = xy @ H_TRUE[2, :2] + H_TRUE[2, 2]
        inside = (depth > 0) & (uv[:, 0] > 0) & (uv[:, 0] < 1920) & (uv[:, 1] > 0) & (uv[:, 1] < 1080)
        seen = uv[inside] + rng.normal(0, 3.0, (inside.sum(), 2))
        uv_all.append(np.vstack([seen, rng.uniform([0, 0], [1920, 1080], (camera_only, 2))]))
        xy_all.append(xy + rng.normal(0, 0.1, xy.shape))
    return detection_set(uv_all, xy_all)


def test_label_free_bootstrap_recovers_the_true_homography() -> None:
    det = moving_scene(60, seed=0)
    result = bootstrap(det, gate_px=40.0, hypotheses=3000)
    grid = np.stack(np.meshgrid(np.linspace(8, 45, 10), np.linspace(-20, 20, 10)), -1).reshape(-1, 2)
    uv = project(H_TRUE, grid)
    inside = (uv[:, 0] > 0) & (uv[:, 0] < 1920) & (uv[:, 1] > 0) & (uv[:, 1] < 1080)
    assert reprojection_errors(result.H, grid[inside], uv[inside]).mean() < 5.0  # px, noise sigma 3 px


def test_the_ascent_before_a_refusal_climbs_a_hypothesis_to_the_homography_its_matches_support() -> None:
    # a hypothesis 20 px off (and tilted) still matches most boxes within the 40 px gate; refits to its own
    # one-to-one matches climb it to the true H and raise its support, and it becomes the search's choice over a
    # rival that cannot climb
    det = moving_scene(60, seed=0)
    support_of = SupportScorer(det, 40.0, 0.2)
    off = np.array([[1.01, 0.0, 20.0], [0.0, 1.0, -8.0], [0.0, 0.0, 1.0]]) @ H_TRUE
    rival = np.array([[1.0, 0.0, 300.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]) @ H_TRUE
    candidates = [Alternative(rival, support_of(rival)), Alternative(off, support_of(off))]
    result = BootstrapResult(rival, [], 0, 0, 0, 0, 0.0, candidates, candidates)
    climbed = ascended(result, det, 40.0, 0.2)
    grid = np.stack(np.meshgrid(np.linspace(8, 45, 10), np.linspace(-20, 20, 10)), -1).reshape(-1, 2)
    uv = project(H_TRUE, grid)
    inside = (uv[:, 0] > 0) & (uv[:, 0] < 1920) & (uv[:, 1] > 0) & (uv[:, 1] < 1080)
    assert reprojection_errors(off, grid[inside], uv[inside]).mean() > 15.0
    assert reprojection_errors(climbed.H, grid[inside], uv[inside]).mean() < 3.0
    assert climbed.support > support_of(off).score and np.array_equal(climbed.alternatives[0].H, climbed.H)
    # the rival is still weighed against it
    assert len(climbed.alternatives) == 2 and len(climbed.refined) == 2


def test_bootstrap_with_too_few_objects_is_a_clear_error() -> None:
    det = moving_scene(3, seed=1, objects=1, camera_only=0)
    with pytest.raises(AmbiguousError, match=r"no plausible homography.*record more frames"):
        bootstrap(det)


def test_size_relative_gates_admit_large_boxes_far_from_their_ground_center() -> None:
    """A 300 px tall box 70 px above its projected ground center is gated in at 0.3 box heights (90 px);
    a 40 px box equally far off is not (its gate stays 40 px), and a fixed 40 px gate admits neither."""
    xy = np.array([[20.0, -5.0], [30.0, 8.0]])
    ground = project(H_TRUE, xy)
    uv = ground - [[0.0, 70.0], [0.0, 70.0]]
    heights = np.array([300.0, 40.0])
    boxes = np.column_stack([uv[:, 0] - 20, uv[:, 1] - heights / 2, uv[:, 0] + 20, uv[:, 1] + heights / 2])
    det = DetectionSet(
        1, [np.arange(2)], [np.arange(2)], uv, boxes, xy, np.column_stack([xy, np.zeros(2)]), (1920, 1080)
    )
    assert gated_matches(H_TRUE, det, 40.0) == []
    assert gated_matches(H_TRUE, det, 40.0, box_fraction=0.3) == [(0, 0, 0)]
    gates = np.maximum(40.0, 0.3 * heights)
    np.testing.assert_array_equal(prior_mask(H_TRUE, uv, xy, gates), [[1.0, 0.0], [0.0, 0.0]])


def tiny_data(seed: int) -> TrainingData:
    det = moving_scene(24, seed=seed, objects=8)
    rng = np.random.default_rng(seed)
    crops = rng.integers(0, 255, (len(det.camera_uv), 24, 24, 3), dtype=np.uint8)
    points = rng.normal(0, 0.5, (len(det.lidar_xy), 32, 4)).astype(np.float32)
    positives = set()
    for frame in range(det.frames):
        projected = project(H_TRUE, det.lidar_xy[det.lidar_rows[frame]])
        uv = det.camera_uv[det.camera_rows[frame]]
        for i, c in enumerate(det.camera_rows[frame]):
            distance = np.linalg.norm(projected - uv[i], axis=1)
            if distance.min() < 15:
                positives.add((int(c), int(det.lidar_rows[frame][distance.argmin()])))
    return TrainingData(det, crops, points, positives, np.full(len(crops), -1), np.full(len(points), -1))


def test_tiny_cfd_trains_and_its_checkpoint_round_trips(tmp_path: Path) -> None:
    torch.set_num_threads(2)
    data = tiny_data(0)
    model, report = train_cfd(
        data, TrainSettings(epochs=6, batch_frames=6, learning_rate=3e-3), tmp_path / "cfd.pt"
    )
    losses = [row["loss"] for row in report["history"]]
    assert losses[-1] < losses[0]
    loaded, _ = load_model(tmp_path / "cfd.pt")
    frames = list(range(data.detections.frames))
    a = score_frames(model, data, frames, torch.device("cpu"))
    b = score_frames(loaded, data, frames, torch.device("cpu"))
    for frame in a:
        np.testing.assert_allclose(a[frame][0], b[frame][0], atol=1e-6)


def test_pairs_of_many_frames_scored_at_once_score_as_each_frame_alone(tmp_path: Path) -> None:
    """`score_frames` runs the pair head on the pairs of many frames at once: each frame's (C, L) probabilities are
    those of its own pairs laid out camera by LiDAR (`all_pair_logits` on the frame alone), with a filter too."""
    from calibrefine_cli.match.run import plausible_pairs
    from calibrefine_cli.match.train import all_pair_logits

    torch.set_num_threads(2)
    data = tiny_data(1)
    model, _ = train_cfd(data, TrainSettings(epochs=2, batch_frames=6), tmp_path / "cfd.pt")
    model.eval()
    det = data.detections
    frames = list(range(det.frames))
    inside = plausible_pairs(det, MatchConfig(prior_gate_px=60.0, prior_gate_box_fraction=0.0), H_TRUE, None)
    assert inside is not None
    # every frame alone, a few frames per pass (by the pair budget, then by the frame count), all of them in one
    for most_frames, most_pairs in ((32, 1), (32, 300), (5, 4096), (32, 4096)):
        every = score_frames(model, data, frames, torch.device("cpu"), None, most_frames, most_pairs)
        filtered = score_frames(model, data, frames, torch.device("cpu"), inside, most_frames, most_pairs)
        for frame in frames:
            rows_c, rows_l = det.camera_rows[frame], det.lidar_rows[frame]
            with torch.no_grad():
                z_c, c_c = model.encode_images(
                    torch.from_numpy(data.crops[rows_c][..., ::-1].copy()).permute(0, 3, 1, 2).float() / 255.0
                )
                z_l, c_l = model.encode_points(torch.from_numpy(data.points[rows_l]))
                alone = torch.sigmoid(
                    all_pair_logits(
                        model, det, rows_c, rows_l, (z_c, c_c, z_l, c_l), det.image_size, torch.device("cpu")
                    )
                ).numpy()
            np.testing.assert_allclose(every[frame][0], alone, atol=1e-5)
            mask = inside(frame, rows_c, rows_l)
            np.testing.assert_allclose(filtered[frame][0], np.where(mask, alone, 0.0), atol=1e-5)


def test_pairs_geometry_rules_out_score_zero_and_the_rest_score_as_without_the_filter(tmp_path: Path) -> None:
    """The match stage scores only the pairs near the prior homography (`plausible_pairs`): the others get
    probability 0 without the network, the kept pairs score as they do when every pair is scored, and a
    detection with no plausible partner is never encoded."""
    from calibrefine_cli.match.run import plausible_pairs
    from calibrefine_cli.match.train import encoding_cache

    torch.set_num_threads(2)
    data = tiny_data(0)
    model, _ = train_cfd(data, TrainSettings(epochs=2, batch_frames=6), tmp_path / "cfd.pt")
    det = data.detections
    frames = list(range(det.frames))
    config = MatchConfig(prior_gate_px=60.0, prior_gate_box_fraction=0.0)
    inside = plausible_pairs(det, config, H_TRUE, None)
    assert inside is not None
    everything = score_frames(model, data, frames, torch.device("cpu"))
    filtered = score_frames(model, data, frames, torch.device("cpu"), inside)
    ruled_out = kept = 0
    for frame, (probabilities, rows_c, rows_l) in everything.items():
        mask = inside(frame, rows_c, rows_l)
        np.testing.assert_allclose(filtered[frame][0][mask], probabilities[mask], atol=1e-5)
        assert np.all(filtered[frame][0][~mask] == 0.0)
        ruled_out, kept = ruled_out + int((~mask).sum()), kept + int(mask.sum())
    assert ruled_out > kept > 0  # most pairs of a frame lie far apart under the true H
    masks = {f: inside(f, det.camera_rows[f], det.lidar_rows[f]) for f in frames}
    cache = encoding_cache(model, data, frames, torch.device("cpu"), plausible=masks)
    no_partner = np.concatenate([det.lidar_rows[f][~masks[f].any(axis=0)] for f in frames])
    assert len(no_partner) > 0 and not np.isin(no_partner, cache.lidar.rows).any()
    # without a prior, a model's reference homography bounds the pairs; with neither, every pair is scored
    model.set_reference(H_TRUE)
    reach = plausible_pairs(det, MatchConfig(), None, H_TRUE)
    assert reach is not None and reach(0, det.camera_rows[0], det.lidar_rows[0]).any()
    assert plausible_pairs(det, MatchConfig(), None, None) is None


def test_a_batch_is_cut_into_runs_of_frames_within_the_crop_budget() -> None:
    camera_rows = [np.arange(count) for count in (20, 20, 20, 60, 5, 5)]
    groups = crop_groups(np.array([0, 1, 2, 3, 4, 5]), camera_rows, 48)
    assert [group.tolist() for group in groups] == [[0, 1], [2], [3], [4, 5]]  # 3 has 60 crops: alone
    assert [group.tolist() for group in crop_groups(np.array([5, 2]), camera_rows, 48)] == [[5, 2]]
    assert crop_groups(np.array([], np.int64), camera_rows, 48) == []
    # the scoring passes also cap the number of frames per run
    assert consecutive_runs([3, 3, 3, 3, 3], 100, 2) == [(0, 2), (2, 4), (4, 5)]
    assert consecutive_runs([3, 3, 9, 1], 8, 3) == [(0, 2), (2, 3), (3, 4)]


def test_a_batch_computed_in_passes_has_the_gradient_of_the_whole_batch() -> None:
    """With BatchNorm on its running statistics (eval mode) each frame's loss stands alone, so the passes'
    weighted gradients add up to the one-pass gradient: the crop budget bounds memory, not the step."""
    torch.manual_seed(0)
    data = tiny_data(0)
    model = CommonFeatureDiscriminator(CFDConfig(crop_px=24, sample_points=32)).eval()
    frames = np.arange(8)
    assert sum(len(data.detections.camera_rows[f]) for f in frames) > 8
    pos_weight = torch.tensor(3.0)

    def gradient(most_crops: int) -> tuple[float, list[torch.Tensor]]:
        model.zero_grad()
        loss = batch_gradient(model, data, frames, torch.device("cpu"), pos_weight, most_crops)
        return loss, [p.grad.clone() for p in model.parameters() if p.grad is not None]

    whole_loss, whole = gradient(10_000)
    split_loss, split = gradient(8)  # passes of two frames (four boxes each)
    assert len(crop_groups(frames, data.detections.camera_rows, 8)) == 4
    assert split_loss == pytest.approx(whole_loss, rel=1e-5)
    assert len(split) == len(whole) > 0
    for a, b in zip(split, whole, strict=True):
        torch.testing.assert_close(a, b, rtol=1e-4, atol=1e-6)


def test_a_pass_whose_pairs_are_all_ignored_adds_nothing_to_the_gradient() -> None:
    """A group of frames whose every pair is ignored (uncertain pseudo-labels) has no loss to differentiate:
    it is skipped, and the batch's gradient is the other frames' alone."""
    import dataclasses

    torch.manual_seed(0)
    data = tiny_data(0)
    det = data.detections
    ignored = {(int(c), int(r)) for f in (0, 1) for c in det.camera_rows[f] for r in det.lidar_rows[f]}
    data = dataclasses.replace(data, ignored=ignored)
    model = CommonFeatureDiscriminator(CFDConfig(crop_px=24, sample_points=32)).eval()
    device, pos_weight = torch.device("cpu"), torch.tensor(3.0)
    assert batch_gradient(model, data, np.array([0, 1]), device, pos_weight, 4) == 0.0
    assert all(p.grad is None for p in model.parameters())
    loss = batch_gradient(model, data, np.array([0, 1, 2, 3]), device, pos_weight, 4)
    only_rest = [p.grad.clone() for p in model.parameters() if p.grad is not None]
    model.zero_grad()
    rest = batch_gradient(model, data, np.array([2, 3]), device, pos_weight, 4)
    assert loss == pytest.approx(rest / 2, rel=1e-5)  # the ignored frames add nothing but count as frames
    for a, b in zip(only_rest, [p.grad for p in model.parameters() if p.grad is not None], strict=True):
        torch.testing.assert_close(a, b / 2, rtol=1e-4, atol=1e-7)


def test_long_bags_train_whole_epochs_within_the_step_cap_and_short_ones_every_epoch() -> None:
    settings = TrainSettings(epochs=12, max_steps=200, batch_frames=8)
    assert epochs_to_run(settings, 18) == 12  # a 20-frame capture: 3 batches an epoch, 36 steps
    assert epochs_to_run(settings, 270) == 6  # a 300-sweep bag: 34 batches an epoch, 204 steps
    assert epochs_to_run(settings, 2700) == 1  # 3,000 sweeps: one pass, never none
    assert epochs_to_run(TrainSettings(epochs=3, max_steps=200), 18) == 3  # epochs stays the most


def test_one_epoch_longer_than_the_step_cap_stops_at_it() -> None:
    settings = TrainSettings(epochs=12, max_steps=100, batch_frames=8)
    assert steps_to_run(settings, 270) == 102  # a 300-sweep bag: 3 whole epochs of 34 batches
    assert steps_to_run(settings, 2700) == 100  # 3,000 sweeps: 100 of one epoch's 338 batches
    assert steps_to_run(settings, 18) == 36  # a 20-frame capture: 12 epochs of 3 batches


def test_a_long_epoch_trains_max_steps_batches(tmp_path: Path) -> None:
    data = tiny_data(0)
    settings = TrainSettings(epochs=1, max_steps=2, batch_frames=2)
    _, report = train_cfd(data, settings, tmp_path / "cfd.pt")
    assert report["steps"] == 2 and len(report["history"]) == 1
    assert np.isfinite(report["history"][0]["loss"])


def test_training_history_has_the_capped_epoch_count(tmp_path: Path) -> None:
    data = tiny_data(0)
    settings = TrainSettings(epochs=6, max_steps=4, batch_frames=6)
    training_frames = data.detections.frames - len(range(5, data.detections.frames, 10))
    _, report = train_cfd(data, settings, tmp_path / "cfd.pt")
    assert len(report["history"]) == epochs_to_run(settings, training_frames) < 6


def test_cfd_without_enough_positives_trains_without_a_reference(tmp_path: Path) -> None:
    data = tiny_data(2)  # 8 positive pairs, fewer once validation frames are set aside
    model, _ = train_cfd(data, TrainSettings(epochs=1, batch_frames=12), tmp_path / "cfd.pt")
    assert float(model.has_reference) == 0.0


def test_checkpoint_that_does_not_fit_its_config_is_a_model_error(tmp_path: Path) -> None:
    data = tiny_data(1)
    train_cfd(data, TrainSettings(epochs=1, batch_frames=12), tmp_path / "cfd.pt")
    state = torch.load(tmp_path / "cfd.pt", weights_only=False)
    state["config"]["width"] = 16
    torch.save(state, tmp_path / "bad.pt")
    with pytest.raises(ModelError, match="do not fit"):
        load_model(tmp_path / "bad.pt")
    (tmp_path / "junk.pt").write_bytes(b"not a checkpoint")
    with pytest.raises(ModelError):
        load_model(tmp_path / "junk.pt")


def test_trained_cfd_holds_the_reference_homography_of_its_positives(tmp_path: Path) -> None:
    data = tiny_data(4)  # 155 positive pairs
    model, _ = train_cfd(data, TrainSettings(epochs=1, batch_frames=12), tmp_path / "cfd.pt")
    assert float(model.has_reference) == 1.0
    loaded, _ = load_model(tmp_path / "cfd.pt")
    reference = loaded.reference_homography.numpy()
    xy = data.detections.lidar_xy
    visible = np.isin(np.arange(len(xy)), [lidar_row for _, lidar_row in data.positives])
    # the positives carry 3 px camera noise and 0.1 m LiDAR noise: the fit maps them within a few pixels
    errors = reprojection_errors(reference, xy[visible], project(H_TRUE, xy[visible]))
    assert np.median(errors) < 8.0, np.median(errors)


def test_residual_position_features_read_the_distance_to_the_reference() -> None:
    from calibrefine_cli.match.model import POSITION_FEATURES, position_features

    xy = torch.tensor([[10.0, 2.0], [10.0, 2.0], [-30.0, 0.0]])
    on_reference = torch.from_numpy(project(H_TRUE, xy.numpy().astype(float))).float()
    uv = on_reference + torch.tensor([[0.0, 0.0], [400.0, 0.0], [0.0, 0.0]])
    boxes = torch.cat([uv - 30, uv + 30], dim=1)
    features = position_features(
        uv, xy, (1920, 1080), 60.0, torch.from_numpy(H_TRUE), torch.tensor(1.0, dtype=torch.float64), boxes
    )
    assert features.shape == (3, POSITION_FEATURES)
    closeness, flag, in_heights = features[:, 32], features[:, 33], features[:, 40]
    assert closeness[0] > 0.99 and closeness[1] < 1e-3  # on the reference vs 400 px off
    assert torch.all(flag == 1.0) and in_heights[1] == 1.0  # 400 px (clipped to 384) > 5 box heights of 60 px
    without = position_features(uv, xy, (1920, 1080), 60.0)
    assert torch.all(without[:, 30:34] == 0)  # no reference: the residual features are off


def test_quick_scorer_equals_a_brute_force_nearest_distance_score() -> None:
    from calibrefine_cli.match.bootstrap import _QuickScorer

    rng = np.random.default_rng(4)
    frames, slots = 5, 6
    camera = rng.uniform(0, 1920, (frames, slots, 2))
    lidar = rng.uniform(-40, 40, (frames, slots, 2))
    camera[rng.random((frames, slots)) < 0.3] = np.nan  # padding
    lidar[rng.random((frames, slots)) < 0.3] = np.nan
    lidar[2] = np.nan  # a frame with no LiDAR point
    H = np.stack([H_TRUE, H_TRUE * (1 + rng.normal(0, 0.05, (3, 3)))])
    gate, block, cap = 300.0, 400.0, 3.0
    scores = _QuickScorer(camera, lidar, gate, block, cap)(H)
    for matrix, score in zip(H, scores, strict=True):
        per_block: dict[tuple[int, int], float] = {}
        for frame in range(frames):
            points = lidar[frame][np.isfinite(lidar[frame, :, 0])]
            if len(points) == 0:
                continue
            ground = np.column_stack([points, np.ones(len(points))]) @ matrix.T
            in_front = ground[:, 2] > 0
            pixels = ground[in_front, :2] / ground[in_front, 2:]
            for uv in camera[frame][np.isfinite(camera[frame, :, 0])]:
                nearest = np.min(np.linalg.norm(pixels - uv, axis=1)) if len(pixels) else np.inf
                key = (int(uv[0] // block), int(uv[1] // block))
                per_block[key] = per_block.get(key, 0.0) + max(0.0, 1.0 - nearest / gate)
        expected = sum(min(value, cap) for value in per_block.values())
        assert score == pytest.approx(expected, rel=1e-4, abs=1e-4)


def test_select_pairs_is_one_to_one_greedy_by_score_above_the_threshold() -> None:
    # frame 0: camera 10 scores 0.9 with LiDAR 20 and 0.8 with 21; camera 11 scores 0.7 with 20 and 0.04 with 21
    candidates = {
        "frame": np.array([0, 0, 0, 0, 3]),
        "camera_row": np.array([10, 10, 11, 11, 12]),
        "lidar_row": np.array([20, 21, 20, 21, 22]),
        "score": np.array([0.9, 0.8, 0.7, 0.04, 0.5]),
    }
    low = select_pairs(candidates, 0.01)
    assert list(zip(low["frame"], low["camera_row"], low["lidar_row"], strict=True)) == [
        (0, 10, 20),
        (0, 11, 21),
        (3, 12, 22),
    ]
    assert np.allclose(low["score"], [0.9, 0.04, 0.5])
    # above 0.05 camera 11 stays unmatched: its better LiDAR object went to camera 10
    high = select_pairs(candidates, 0.05)
    assert list(zip(high["camera_row"], high["lidar_row"], strict=True)) == [(10, 20), (12, 22)]
    empty = select_pairs({k: v[:0] for k, v in candidates.items()}, 0.5)
    assert len(empty["frame"]) == 0


def test_select_pairs_geometric_order_settles_near_ties_but_not_clear_scores() -> None:
    # frame 0: cameras 10 and 11 both want LiDAR 20 (0.95 vs 0.93); camera 11 sits 10 px from its projection,
    # camera 10 190 px (5 units of 38 px). Frame 1: 0.999 vs 0.6, the likelier pair 190 px off, the other on it.
    candidates = {
        "frame": np.array([0, 0, 1, 1]),
        "camera_row": np.array([10, 11, 12, 13]),
        "lidar_row": np.array([20, 20, 21, 21]),
        "score": np.array([0.95, 0.93, 0.999, 0.6]),
        "residual_px": np.array([190.0, 10.0, 190.0, 0.0]),
    }
    by_score = select_pairs(candidates, 0.5)
    assert list(zip(by_score["camera_row"], by_score["lidar_row"], strict=True)) == [(10, 20), (12, 21)]
    geometric = select_pairs(candidates, 0.5, geometry_weight=1.0, geometry_unit_px=38.0)
    # logit 0.95 - 5 < logit 0.93 - 0.26; logit 0.999 - 5 = 1.9 > logit 0.6 = 0.4
    assert list(zip(geometric["camera_row"], geometric["lidar_row"], strict=True)) == [(11, 20), (12, 21)]
    assert np.allclose(geometric["score"], [0.93, 0.999])
    # no projection (NaN residual) counts as the farthest: the projected pair wins the near tie
    unprojected = {**candidates, "residual_px": np.array([np.nan, 150.0, 0.0, 0.0])}
    chosen = select_pairs(unprojected, 0.5, geometry_weight=1.0, geometry_unit_px=38.0)
    assert list(chosen["camera_row"]) == [11, 12]
    # the threshold still gates on the score alone
    assert len(select_pairs(candidates, 0.9999, geometry_weight=1.0)["frame"]) == 0


def test_tuned_threshold_is_scored_in_the_selection_order_it_is_used_in() -> None:
    # cameras 10 and 11 want LiDAR 20 (0.9 vs 0.8); 11 is the true partner, and 10 lies 3 logits farther off
    scores = {0: (np.array([[0.9], [0.8]]), np.array([10, 11]), np.array([20]))}
    positives = {(11, 20)}
    _, f1_by_score = tune_threshold(scores, positives)
    assert f1_by_score == 0.0  # by score camera 10 takes the cluster at every threshold up to 0.9
    threshold, f1 = tune_threshold(scores, positives, penalties={0: np.array([[3.0], [0.0]])})
    assert f1 == 1.0 and threshold <= 0.8


def test_rows_encode_once_per_fixed_batch_on_demand_and_are_dropped_when_no_later_frame_needs_them() -> None:
    """The scoring pass's encodings: the values of encoding every row up front in batches of 64, each batch
    encoded once, and no more than a few batches held at a time (memory flat in the bag's length)."""
    from calibrefine_cli.match.train import _EncodedRows

    rows = np.arange(0, 2000, 2)  # 1,000 sorted rows, as a bag's plausible rows are
    weights = torch.randn(3, 5, dtype=torch.float64)
    calls: list[int] = []

    def encode(batch: np.ndarray) -> tuple[torch.Tensor, torch.Tensor]:
        calls.append(len(batch))
        features = torch.from_numpy(batch.astype(np.float64))[:, None] * torch.ones(1, 3, dtype=torch.float64)
        return features @ weights, features.sum(1, keepdim=True)

    upfront = [encode(rows[start : start + 64]) for start in range(0, len(rows), 64)]
    expected = [torch.cat(parts) for parts in zip(*upfront, strict=True)]
    calls.clear()
    encoded, held = _EncodedRows(rows, encode, 64), 0
    for first in range(0, len(rows), 10):  # frames of 10 rows each, in order, with one row shared back
        wanted = rows[max(0, first - 1) : first + 10][::-1]
        z, c = encoded.take(wanted)
        positions = np.searchsorted(rows, wanted)
        torch.testing.assert_close(z, expected[0][positions], rtol=0, atol=0)
        torch.testing.assert_close(c, expected[1][positions], rtol=0, atol=0)
        encoded.release_below(int(rows[min(first + 9, len(rows) - 1)]))
        held = max(held, len(encoded.batches))
    assert calls == [64] * 15 + [40]  # every batch once, the same batches as up front
    assert held <= 2
    assert [t.shape for t in encoded.take(np.zeros(0, np.int64))] == [(0, 5), (0, 1)]


def test_track_pair_hypotheses_are_the_pairs_of_the_full_triangle_without_building_it() -> None:
    """The bootstrap's track-pair hypotheses: the same pairs (and the same random draw) as filtering
    np.triu_indices(N, 1) for pairs that share no track, for candidates from a handful to hundreds."""
    from calibrefine_cli.match.bootstrap import distinct_track_pairs

    for seed in range(20):
        generator = np.random.default_rng(seed)
        count = int(generator.integers(2, 300))
        ids = np.column_stack(
            [generator.integers(0, count // 3 + 1, count), generator.integers(0, count // 4 + 1, count)]
        )
        lidar_ids, camera_ids = np.unique(ids, axis=0).T  # each (LiDAR track, camera track) once
        most = int(generator.integers(1, 4000))
        first, second = np.triu_indices(len(lidar_ids), k=1)
        distinct = (lidar_ids[first] != lidar_ids[second]) & (camera_ids[first] != camera_ids[second])
        first, second = first[distinct], second[distinct]
        if len(first) > most:
            chosen = np.sort(np.random.default_rng(seed).choice(len(first), most, replace=False))
            first, second = first[chosen], second[chosen]
        found = distinct_track_pairs(lidar_ids, camera_ids, most, np.random.default_rng(seed))
        np.testing.assert_array_equal(found[0], first)
        np.testing.assert_array_equal(found[1], second)
