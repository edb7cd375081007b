"""Assemble the effective configuration: defaults, then a config file (`calib --config FILE`), then
the command-line options; every value is checked against its valid range (`config.LIMITS`) once."""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any

from calibrefine_cli.config import Config, config_problems, read_config_file, value_problem, with_updates
from calibrefine_cli.errors import InputError

CONFIG_FILE: list[Path] = []  # set by `calib --config FILE` (the root callback)

# the command-line option that sets a parameter, for messages about a value given on the command line
OPTION_FLAGS = {
    "extract.image_topic": "--image-topic",
    "extract.cloud_topic": "--cloud-topic",
    "extract.max_dt_s": "--max-dt",
    "extract.time_offset_s": "--time-offset",
    "extract.max_frames": "--max-frames",
    "camera.detector": "--camera-detector",
    "camera.weights": "--weights",
    "camera.detections_file": "--camera-detections",
    "camera.min_box_px": "--min-box",
    "lidar.detections_file": "--lidar-detections",
    "lidar.eps_m": "--eps",
    "lidar.min_points": "--min-points",
    "lidar.ground_margin_m": "--ground-margin",
    "lidar.max_range_m": "--max-range",
    "match.model": "--model",
    "match.labels": "--labels",
    "match.threshold": "--threshold",
    "match.epochs": "--epochs",
    "match.device": "--device",
    "coarse.ransac_threshold_px": "--threshold",
    "coarse.block_px": "--block",
    "refine.interval_frames": "--interval",
    "refine.gate_px": "--gate",
    "attention.enabled": "--attention",
    "attention.device": "--device",
    "attention.epochs": "--attention-epochs",
    "attention.every_k_frames": "--attention-every",
    "attention.tokens": "--tokens",
}


def check_option(key: str, value: Any, flag: str | None = None) -> None:
    """An InputError naming the option when `value` is outside `key`'s valid range (`config.LIMITS`)."""
    problem = value_problem(key, value)
    if problem:
        raise InputError(
            f"{flag or OPTION_FLAGS.get(key, key)} {_shown(value)}: {problem.split(', not ')[0]}"
        )


def check_bounds(*bounds: tuple[str, float | None, float, float]) -> None:
    """An InputError for the first (flag, value, low, high) whose given value is outside [low, high]
    (NaN is outside): the gate and count options that have no configuration key."""
    for flag, value, low, high in bounds:
        if value is not None and not low <= value <= high:
            raise InputError(f"{flag} {value:g}: give a number from {low:g} to {high:g}")


def _shown(value: Any) -> str:
    return f"{value:g}" if isinstance(value, float) else str(value)


def build_config(work: Path | None = None, **sections: dict[str, Any]) -> Config:
    """The config file's values (or the defaults), updated by the non-None options given per
    section (e.g. extract={...}); an invalid option or file value is an InputError naming it and its range."""
    config = read_config_file(CONFIG_FILE[0]) if CONFIG_FILE else Config()
    given = set()
    for name, values in sections.items():
        for key, value in values.items():
            if value is not None:
                check_option(f"{name}.{key}", value)
                given.add(f"{name}.{key}")
    updates = {}
    for name, values in sections.items():
        updates[name] = with_updates(getattr(config, name), **values)
    merged = dataclasses.replace(config, **updates)
    problems = config_problems(merged)
    if problems:
        key, problem = problems[0]
        if key in given:
            source = OPTION_FLAGS.get(key, key)
        elif CONFIG_FILE:
            source = f"{CONFIG_FILE[0]}: '{key}'"
        else:
            source = f"'{key}'"
        raise InputError(f"{source} {problem}")
    return merged


def gate_bounds(
    max_aed: float | None, max_rmse: float | None, min_confidence: float | None
) -> tuple[tuple[str, float | None, float, float], ...]:
    """The `check_bounds` rows of the shared CI gates (`cli.common.MaxAedOption` and the others)."""
    import math

    return (
        ("--max-aed", max_aed, 0.0, math.inf),
        ("--max-rmse", max_rmse, 0.0, math.inf),
        ("--min-confidence", min_confidence, 0.0, 1.0),
    )


# the configuration sections each command's options set (for options whose flag names several parameters)
COMMAND_SECTIONS = {
    "extract": ("extract",),
    "detect": ("camera", "lidar"),
    "match": ("match",),
    "coarse": ("coarse",),
}


def show_config_defaults(command: Any, name: str = "") -> Any:
    """The click command of the CLI with each option's configuration key and default appended to its --help
    text, in every subcommand (the options default to None, so that a config file's values hold unless the
    option is given). Returns `command`."""
    defaults = {
        f"{section}.{key}": value
        for section, values in dataclasses.asdict(Config()).items()
        for key, value in values.items()
    }
    keys_of: dict[str, list[str]] = {}
    for key, flag in OPTION_FLAGS.items():
        keys_of.setdefault(flag, []).append(key)
    for child_name, child in getattr(command, "commands", {}).items():
        show_config_defaults(child, child_name)
    sections = COMMAND_SECTIONS.get(name)
    for parameter in command.params:
        help_text = getattr(parameter, "help", None)
        if help_text is None or "(config " in help_text:
            continue
        keys = [k for flag in parameter.opts for k in keys_of.get(flag, [])]
        keys = [k for k in keys if sections is None or k.split(".")[0] in sections] or keys
        if keys:
            parameter.help = f"{help_text} (config {keys[0]}, default {defaults[keys[0]]})"
    return command
