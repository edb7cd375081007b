"""Assemble the effective configuration from defaults and command-line options."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from calibrefine_cli.config import Config, with_updates


def build_config(work: Path | None = None, **sections: dict[str, Any]) -> Config:
    """Defaults, updated by the non-None options given per section (e.g. extract={...})."""
    config = Config()
    updates = {}
    for name, values in sections.items():
        updates[name] = with_updates(getattr(config, name), **values)
    import dataclasses

    return dataclasses.replace(config, **updates)
