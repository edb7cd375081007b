"""Assemble the effective configuration: defaults, then a config file (`calib --config FILE`), then
the command-line options."""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any

from calibrefine_cli.config import REMOVED_KEYS, Config, with_updates
from calibrefine_cli.errors import InputError

CONFIG_FILE: list[Path] = []  # set by `calib --config FILE` (the root callback)


def read_config_file(path: Path) -> Config:
    """Defaults updated by a YAML file shaped like `calib config dump` (any subset of its keys).

    Unknown sections or keys and values of the wrong type are errors naming the file and the key."""
    import yaml

    try:
        document = yaml.safe_load(path.read_text())
    except OSError as error:
        raise InputError(f"{path}: cannot read the config file ({error.strerror})") from error
    except yaml.YAMLError as error:
        raise InputError(f"{path}: not valid YAML ({error}); start from `calib config dump`") from error
    config = Config()
    if document is None:
        return config
    if not isinstance(document, dict):
        raise InputError(f"{path}: expected sections such as 'lidar:' at the top; see `calib config dump`")
    sections = {}
    for name, values in document.items():
        if name not in {field.name for field in dataclasses.fields(Config)}:
            raise InputError(f"{path}: unknown section '{name}'; see `calib config dump` for the sections")
        section = getattr(config, name)
        if not isinstance(values, dict):
            raise InputError(f"{path}: section '{name}' must hold key: value lines")
        known = {field.name: field for field in dataclasses.fields(section)}
        for key, value in values.items():
            if f"{name}.{key}" in REMOVED_KEYS:
                raise InputError(f"{path}: '{name}.{key}' was removed: {REMOVED_KEYS[f'{name}.{key}']}")
            if key not in known:
                raise InputError(f"{path}: unknown key '{name}.{key}'; see `calib config dump`")
            default = getattr(section, key)
            if value is not None and default is not None and not _same_kind(default, value):
                raise InputError(f"{path}: '{name}.{key}' must be {type(default).__name__}, not {value!r}")
        sections[name] = dataclasses.replace(section, **values)
    return dataclasses.replace(config, **sections)


def _same_kind(default: Any, value: Any) -> bool:
    if isinstance(default, bool) or isinstance(value, bool):
        return isinstance(default, bool) and isinstance(value, bool)
    if isinstance(default, float):
        return isinstance(value, int | float)
    return isinstance(value, type(default))


def build_config(work: Path | None = None, **sections: dict[str, Any]) -> Config:
    """The config file's values (or the defaults), updated by the non-None options given per
    section (e.g. extract={...})."""
    config = read_config_file(CONFIG_FILE[0]) if CONFIG_FILE else Config()
    updates = {}
    for name, values in sections.items():
        updates[name] = with_updates(getattr(config, name), **values)
    return dataclasses.replace(config, **updates)
