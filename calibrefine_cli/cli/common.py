"""Shared CLI plumbing: stderr console, progress bars, JSON output and config assembly."""

from __future__ import annotations

import sys
import threading
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Any

import typer
from rich.console import Console
from rich.progress import (
    BarColumn,
    MofNCompleteColumn,
    Progress,
    TextColumn,
    TimeElapsedColumn,
    TimeRemainingColumn,
)

# the work directory: a command given a bag defaults to <bag>.calib beside it, one without a bag to ./work
WorkOption = Annotated[Path, typer.Option("--work", "-w", help="Work directory holding the stage artifacts.")]
BagWorkOption = Annotated[
    Path | None, typer.Option("--work", "-w", help="Work directory (default: <bag>.calib beside the bag).")
]
ForceOption = Annotated[
    bool, typer.Option("--force", help="Rerun the stage even if it is up to date; overwrite outputs.")
]
JsonOption = Annotated[bool, typer.Option("--json", help="Print a JSON object with the results to stdout.")]
QuietOption = Annotated[bool, typer.Option("--quiet", "-q", help="No progress bars or summary lines.")]
# the CI gates of `calib report` and `calib batch` (checked by `cli.options.gate_bounds`)
MaxAedOption = Annotated[
    float | None, typer.Option(help="CI gate: exit 1 when the final AED exceeds this, px.")
]
MaxRmseOption = Annotated[
    float | None, typer.Option(help="CI gate: exit 1 when the final RMSE exceeds this, px.")
]
MinConfidenceOption = Annotated[
    float | None,
    typer.Option(
        help="CI gate: exit 1 when the result's confidence (0..1, docs/short_captures.md) is lower."
    ),
]
JunitOption = Annotated[Path | None, typer.Option(help="Write a JUnit XML file of the gates.")]

# soft_wrap: a line is never broken at the console's width (80 columns when stderr is a file or a pipe)
console = Console(stderr=True, highlight=False, emoji=False, soft_wrap=True)
# warnings and errors: printed with -q too (`console.quiet` silences the summary lines only)
alerts = Console(stderr=True, highlight=False, emoji=False, soft_wrap=True)

PLAIN_PROGRESS_SECONDS = 5.0  # when stderr is not a terminal: one progress line per stage this often


@dataclass
class _StageState:
    name: str
    started: float
    last_printed: float
    done: int = 0
    total: int = 0
    complete: bool = False


class PlainProgress:
    """Progress for logs (stderr not a terminal): `stage: done/total, rate/s, elapsed s` lines, at most one
    per `every_s` seconds per stage plus one when it completes, and a heartbeat line for a running stage that
    reports nothing for `every_s` (e.g. the label-free search). Only what is printed depends on the clock."""

    def __init__(self, every_s: float = PLAIN_PROGRESS_SECONDS, clock: Callable[[], float] = time.monotonic):
        self.every_s = every_s
        self.clock = clock
        self._lock = threading.Lock()
        self._current: _StageState | None = None
        self._stop = threading.Event()
        self._beat: threading.Thread | None = None

    def __enter__(self) -> PlainProgress:
        self._beat = threading.Thread(target=self._heartbeat, name="plain-progress", daemon=True)
        self._beat.start()
        return self

    def __exit__(self, *_: object) -> None:
        self._stop.set()
        if self._beat is not None:
            self._beat.join()

    def _print(self, stage: _StageState, now: float) -> None:
        stage.last_printed = now
        elapsed = now - stage.started
        count = f"{stage.done}/{stage.total}" if stage.total else "working"
        rate = f", {stage.done / elapsed:.1f}/s" if stage.total and elapsed > 0 else ""
        console.print(f"{stage.name}: {count}{rate}, {elapsed:.0f} s", markup=False)

    def _heartbeat(self) -> None:
        while not self._stop.wait(min(1.0, self.every_s)):
            with self._lock:
                stage, now = self._current, self.clock()
                if stage is not None and not stage.complete and now - stage.last_printed >= self.every_s:
                    self._print(stage, now)

    def __call__(self, name: str) -> Callable[[int, int], None]:
        now = self.clock()
        stage = _StageState(name, now, now)
        with self._lock:
            self._current = stage

        def update(done: int, total: int) -> None:
            with self._lock:
                stage.done, stage.total, stage.complete = done, total, total > 0 and done >= total
                now = self.clock()
                if stage.complete or now - stage.last_printed >= self.every_s:
                    self._print(stage, now)

        return update


@contextmanager
def progress_bars(enabled: bool = True) -> Iterator[Callable[[str], Callable[[int, int], None] | None]]:
    """A factory of per-stage progress callbacks: rich bars on a terminal, plain periodic lines
    (`PlainProgress`) when stderr is a file or a pipe, nothing when disabled."""
    if not enabled:
        yield lambda _name: None
        return
    if not console.is_terminal:
        with PlainProgress() as plain:
            yield plain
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


def print_table(table: Any) -> None:
    """A rich Table on the stderr console: at the terminal's width, or, when stderr is a file or a pipe (a CI log),
    at the table's own width, so that no cell wraps at 80 columns."""
    if console.quiet:
        return
    if console.is_terminal:
        console.print(table)
        return
    # a table that does not expand renders at its own width when the console is wider
    Console(file=console.file, highlight=False, emoji=False, width=10_000).print(table)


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
