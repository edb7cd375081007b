"""Where CFD checkpoints live (torch-free, so checking a cached stage does not import torch)."""

from __future__ import annotations

from pathlib import Path

DEFAULT_MODEL = Path(__file__).resolve().parent.parent / "models" / "cfd_sim_default.pt"


def resolve_model(name: str | Path) -> Path:
    """A checkpoint path; the name `default` is the checkpoint shipped in the package (see docs/models.md)."""
    return DEFAULT_MODEL if str(name) == "default" else Path(name)
