"""Shared CLI plumbing: stderr console, progress bars, JSON output and config assembly."""

from __future__ import annotations

import sys
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from typing import Any

from rich.console import Console
from rich.progress import (
    BarColumn,
    MofNCompleteColumn,
    Progress,
    TextColumn,
    TimeElapsedColumn,
    TimeRemainingColumn,
)

console = Console(stderr=True, highlight=False, emoji=False)


@contextmanager
def progress_bars(enabled: bool = True) -> Iterator[Callable[[str], Callable[[int, int], None] | None]]:
    """A factory of per-stage progress callbacks drawing rich bars on stderr."""
    if not enabled:
        yield lambda _name: None
        return
    bars = Progress(
        TextColumn("[bold]{task.description:<10}"),
        BarColumn(),
        MofNCompleteColumn(),
        TimeElapsedColumn(),
        TimeRemainingColumn(),
        console=console,
        transient=False,
    )
    with bars:

        def factory(name: str) -> Callable[[int, int], None]:
            task = bars.add_task(name, total=None)

            def update(done: int, total: int) -> None:
                bars.update(task, completed=done, total=total)

            return update

        yield factory


def emit_json(payload: Any) -> None:
    """Write one standard JSON object to stdout (NaN as null; the only thing stdout ever carries)."""
    from calibrefine_cli.io.artifacts import json_text

    sys.stdout.write(json_text(payload) + "\n")
    sys.stdout.flush()


def stage_line(result: Any) -> None:
    if result.skipped:
        console.print(f"[dim]{result.stage}: up to date, skipped (use --force to rerun)[/dim]")
    else:
        seconds = result.manifest.get("seconds", 0.0)
        console.print(f"{result.stage}: done in {seconds:.1f} s")
