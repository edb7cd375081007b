"""Configuration sections reach the models and training loops they configure."""

from __future__ import annotations

from dataclasses import fields

from calibrefine_cli.config import AttentionConfig, MatchConfig, narrowed
from calibrefine_cli.match.train import TrainSettings, settings_of
from calibrefine_cli.refine.attention import AttentionModelConfig, AttentionSettings


def _names(cls: type) -> set[str]:
    return {f.name for f in fields(cls)}


def test_configured_values_reach_the_settings_and_the_rest_keep_their_defaults() -> None:
    settings = narrowed(AttentionSettings, AttentionConfig(epochs=7, seed=3, learning_rate=1e-3))
    assert (settings.epochs, settings.seed, settings.learning_rate) == (7, 3, 1e-3)
    assert settings.ema_decay == AttentionSettings().ema_decay
    model = narrowed(AttentionModelConfig, AttentionConfig(width=32, locality=0.1))
    assert (model.width, model.locality, model.correction_scale) == (32, 0.1, 0.05)
    train = settings_of(MatchConfig(epochs=2, batch_frames=4, seed=7))
    assert (train.epochs, train.batch_frames, train.seed) == (2, 4, 7)


def test_every_setting_but_the_fixed_ones_is_configurable_with_the_same_default() -> None:
    # a field renamed on one side only would silently stop following the configuration
    assert _names(AttentionModelConfig) - _names(AttentionConfig) == {"correction_scale"}
    assert _names(AttentionSettings) - _names(AttentionConfig) == {
        "weight_decay",
        "warmup_ratio",
        "ema_decay",
        "min_pairs",
    }
    assert _names(TrainSettings) - _names(MatchConfig) == {"validation_every"}
    assert narrowed(AttentionModelConfig, AttentionConfig()) == AttentionModelConfig()
    assert narrowed(AttentionSettings, AttentionConfig()) == AttentionSettings()
    assert settings_of(MatchConfig()) == TrainSettings()
