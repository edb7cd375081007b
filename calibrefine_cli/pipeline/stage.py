"""The cached-stage skeleton every stage runner uses (DVC-style caching over a work directory).

A stage is current when its manifest matches its parameters and its inputs' fingerprints (the bag's content
fingerprint, or the upstream stages' run ids) and its outputs are intact; a current stage is skipped. A rerun
changes the stage's run id, so every downstream stage reruns too.

    stage = CachedStage(work, "coarse", params, upstream(work, "match"), force)
    if stage.is_current():
        return stage.skipped()
    stage.begin()
    ...  # read artifacts, call the algorithm, write artifacts into stage.dir
    return stage.finish(["calibration.json"], metrics)
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from calibrefine_cli.errors import ArtifactError
from calibrefine_cli.io.artifacts import StageRun, begin_stage, load_manifest, stage_is_current, stage_run_id
from calibrefine_cli.io.workdir import WorkDir

ProgressFactory = Callable[[str], Callable[[int, int], None] | None]


def no_progress(_: str) -> None:
    """A ProgressFactory that draws nothing."""
    return None


@dataclass(frozen=True)
class StageResult:
    stage: str
    skipped: bool
    manifest: dict[str, Any]


def finished(stage_dir: Path, stage: str, skipped: bool) -> StageResult:
    """The result of a stage whose manifest is written; a clear error when it is not."""
    manifest = load_manifest(stage_dir)
    if manifest is None:
        raise ArtifactError(f"{stage_dir}: stage {stage} wrote no manifest")
    return StageResult(stage, skipped, manifest)


def upstream(work: Path, *stages: str) -> dict[str, str]:
    """Fingerprints (run ids) of finished upstream stages; a clear error if one is missing."""
    return {stage: stage_run_id(WorkDir(work).stage(stage)) for stage in stages}


class CachedStage:
    """One run of one stage in a work directory: skip when current, else begin, write, finish (module doc)."""

    def __init__(
        self, work: Path, name: str, params: dict[str, Any], inputs: dict[str, str], force: bool = False
    ) -> None:
        self.name = name
        self.dir = WorkDir(work).stage(name)
        self.params = params
        self.inputs = inputs
        self.force = force
        self._run: StageRun | None = None

    def is_current(self) -> bool:
        return not self.force and stage_is_current(self.dir, self.params, self.inputs)

    def skipped(self) -> StageResult:
        return finished(self.dir, self.name, True)

    def begin(self) -> Path:
        """Invalidate the old manifest (so a failed run leaves no stage that looks finished); the stage dir."""
        self._run = begin_stage(self.dir, self.name, self.params, self.inputs)
        return self.dir

    def finish(
        self, outputs: list[str], counts: dict[str, Any], extra: dict[str, Any] | None = None
    ) -> StageResult:
        """Write the manifest over `outputs` (names in the stage dir) with the stage's counts."""
        if self._run is None:
            raise RuntimeError(f"stage {self.name}: finish() before begin()")
        self._run.finish(outputs, counts, extra)
        return finished(self.dir, self.name, False)
