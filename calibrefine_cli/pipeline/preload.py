"""Imports of the later stages (torch, scipy.optimize), started on a thread while detection runs."""

from __future__ import annotations

import importlib
import os
import threading

# modules the stages after detection import (torch: the matcher; scipy.optimize: the homography refinement)
LATER_STAGE_MODULES = ("torch", "scipy.optimize")


def _import_quietly(modules: tuple[str, ...]) -> None:
    for module in modules:
        try:
            importlib.import_module(module)
        except Exception:
            return


def preload_in_background(modules: tuple[str, ...] = LATER_STAGE_MODULES) -> threading.Thread | None:
    """Import `modules` on a daemon thread, so their ~1.5 s import overlaps detection instead of following it.

    A stage that imports one of them meanwhile waits for the same import (the import lock), so the
    result is the same as importing in order. CALIBREFINE_NO_PRELOAD=1 turns it off."""
    if os.environ.get("CALIBREFINE_NO_PRELOAD") == "1":
        return None
    thread = threading.Thread(
        target=_import_quietly, args=(modules,), name="calibrefine-preload", daemon=True
    )
    thread.start()
    return thread
