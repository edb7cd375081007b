"""Attention refinement: identity at start, self-supervised learning, checkpoint round trip, clear errors."""

from pathlib import Path

import numpy as np
import pytest
import torch

from calibrefine_cli.errors import DegenerateError
from calibrefine_cli.geometry.homography import project
from calibrefine_cli.refine.attention import (
    AttentionData,
    AttentionModelConfig,
    AttentionRefiner,
    AttentionSettings,
    lidar_normalization,
    load_attention,
    predict_homographies,
    save_attention,
    train_attention,
)
from calibrefine_cli.refine.attention_stage import pair_errors, update_frames

H_TRUE = np.array([[631.4, -516.0, 1270.5], [109.4, 23.2, 4576.7], [0.52, 0.11, 1.0]])
SMALL = AttentionModelConfig(image_size=32, patch=8, width=32, depth=1, heads=2, tokens=16)


def synthetic(frames: int, rng: np.random.Generator, H_data: np.ndarray, points: int = 8) -> AttentionData:
    """Frames whose image points are exactly H_data-projected LiDAR points (all matched)."""
    xy = rng.uniform([8, -20], [45, 20], (frames, points, 2))
    uv = np.stack([project(H_data, f) for f in xy])
    queries = np.zeros((frames, points, 4), np.float32)
    queries[..., 0] = uv[..., 0] / 1920 * 2 - 1
    queries[..., 1] = uv[..., 1] / 1080 * 2 - 1
    queries[..., 2:] = 0.02
    images = rng.integers(0, 255, (frames, 3, SMALL.image_size, SMALL.image_size), dtype=np.uint8)
    return AttentionData(
        np.arange(frames),
        images,
        queries,
        np.ones((frames, points), bool),
        xy,
        np.full((frames, points), 0.8),
        np.ones((frames, points), bool),
        np.tile(np.arange(points), (frames, 1)),
        uv,
        np.ones((frames, points), bool),
        (1920, 1080),
        lidar_normalization(xy.reshape(-1, 2)),
    )


def test_untrained_model_returns_identity_correction() -> None:
    data = synthetic(4, np.random.default_rng(0), H_TRUE)
    predicted = predict_homographies(AttentionRefiner(SMALL), data, H_TRUE)
    np.testing.assert_allclose(
        predicted, np.repeat((H_TRUE / H_TRUE[2, 2])[None], 4, axis=0), rtol=1e-9, atol=1e-9
    )


def test_training_reduces_the_reprojection_error_of_a_distorted_mapping() -> None:
    rng = np.random.default_rng(1)
    # the data follow a slightly different homography than the H we start from (a residual distortion)
    H_data = H_TRUE @ np.array([[1.01, 0.004, 0.12], [-0.003, 0.99, 0.08], [0.0, 0.0, 1.0]])
    data = synthetic(48, rng, H_data)
    rows = np.arange(len(data))
    before = pair_errors(data, rows, np.repeat(H_TRUE[None], len(rows), axis=0))[0].mean()
    settings = AttentionSettings(epochs=25, batch_size=8, learning_rate=2e-3, min_pairs=10)
    model, history = train_attention(data, H_TRUE, SMALL, settings, rows, gate_px=40.0)
    after = pair_errors(data, rows, predict_homographies(model, data, H_TRUE))[0].mean()
    assert before > 8.0
    assert after < 0.5 * before, (before, after)
    assert history[-1]["loss"] < history[0]["loss"]


def test_cross_attention_lands_on_the_nearest_projected_point() -> None:
    data = synthetic(2, np.random.default_rng(5), H_TRUE)
    model = AttentionRefiner(SMALL)
    queries = torch.as_tensor(data.queries)
    keys = queries[..., :2].flip(1).contiguous()  # the same points, in another order
    # untrained: only the locality bias (SMALL.locality) makes each query attend to its own point
    _, weights = model.cross(
        model.query(queries),
        model.key(keys),
        model.value(torch.zeros((*keys.shape[:2], 3))),
        attn_mask=model.locality_bias(queries, keys, torch.ones(keys.shape[:2], dtype=torch.bool)),
    )
    nearest = torch.arange(keys.shape[1]).flip(0)
    assert (weights.argmax(dim=-1) == nearest).float().mean() > 0.9


def test_training_reads_frame_shifts_it_never_saw() -> None:
    """Each frame's image points are shifted by their own few pixels: the correction of a frame the model never
    trained on can only come from the offsets between its image points and its projected LiDAR points."""
    rng = np.random.default_rng(6)

    def shifted_frames(frames: int) -> AttentionData:
        data = synthetic(frames, rng, H_TRUE)
        shifts = rng.normal(0.0, 8.0, (frames, 1, 2))  # pixels
        data.pair_uv += shifts
        data.queries[..., 0] += (shifts[..., 0] / 1920 * 2).astype(np.float32)
        data.queries[..., 1] += (shifts[..., 1] / 1080 * 2).astype(np.float32)
        return data

    training, unseen = shifted_frames(64), shifted_frames(16)
    unseen.normalization = training.normalization
    settings = AttentionSettings(epochs=30, batch_size=8, learning_rate=2e-3, min_pairs=10)
    model, _ = train_attention(training, H_TRUE, SMALL, settings, np.arange(64), gate_px=40.0)
    rows = np.arange(len(unseen))
    before = pair_errors(unseen, rows, np.repeat(H_TRUE[None], len(rows), axis=0))[0].mean()
    after = pair_errors(unseen, rows, predict_homographies(model, unseen, H_TRUE))[0].mean()
    assert before > 8.0
    assert after < 0.6 * before, (before, after)


def test_checkpoint_round_trip_gives_identical_homographies(tmp_path: Path) -> None:
    data = synthetic(6, np.random.default_rng(2), H_TRUE)
    settings = AttentionSettings(epochs=2, batch_size=3, min_pairs=10)
    model, history = train_attention(data, H_TRUE, SMALL, settings, np.arange(6), gate_px=40.0)
    save_attention(tmp_path / "model.pt", model, H_TRUE, data.normalization, data.image_size, history)
    loaded, state = load_attention(tmp_path / "model.pt")
    np.testing.assert_array_equal(
        predict_homographies(model, data, H_TRUE), predict_homographies(loaded, data, H_TRUE)
    )
    assert state["config"] == SMALL.to_dict()


def test_too_few_matched_points_is_a_clear_error() -> None:
    data = synthetic(3, np.random.default_rng(3), H_TRUE, points=2)
    with pytest.raises(DegenerateError, match="at least 20 matched points"):
        train_attention(data, H_TRUE, SMALL, AttentionSettings(epochs=1), np.arange(3))


def test_schedule_updates_every_k_frames_and_at_flags() -> None:
    assert update_frames(300, 0, [120]) == [(300, "end")]
    assert update_frames(300, 100, [150]) == [(100, "every-k"), (150, "flag"), (200, "every-k")]


def test_smoothed_corrections_keep_a_steady_offset_and_damp_frame_noise() -> None:
    from calibrefine_cli.refine.attention_stage import smoothed_corrections

    H = np.array([[900.0, -300.0, 960.0], [40.0, 20.0, 700.0], [0.01, 0.002, 1.0]])
    steady = np.array([[1.0, 0.0, 0.2], [0.0, 1.0, -0.1], [0.0, 0.0, 1.0]])  # a shift in LiDAR metres
    jitter = np.array(
        [np.diag([1.0, 1.0, 1.0]) + np.array([[0, 0, s], [0, 0, 0], [0, 0, 0]]) for s in (0.3, -0.3) * 20]
    )
    framewise = H[None] @ (steady[None] @ jitter)
    smoothed = smoothed_corrections(H, framewise, 5)
    delta = np.linalg.inv(H)[None] @ smoothed
    delta /= delta[:, 2:3, 2:3]
    # away from the ends the +-0.3 m alternation averages out and the steady shift remains (to 0.3 / 11)
    np.testing.assert_allclose(delta[5:-5, 0, 2], 0.2, atol=0.3 / 11 + 1e-9)
    np.testing.assert_allclose(delta[5:-5, 1, 2], -0.1, atol=1e-9)
    assert np.abs(np.linalg.inv(H)[None] @ framewise)[:, 0, 2].max() > 0.4
    np.testing.assert_array_equal(smoothed_corrections(H, framewise, 0), framewise)
