"""`calib refine BAG`: every stage the final calibration needs, each skipped when up to date."""

from __future__ import annotations

import threading
from collections.abc import Callable
from pathlib import Path
from typing import Any

from calibrefine_cli.config import Config
from calibrefine_cli.io.artifacts import holds_work_lock
from calibrefine_cli.io.workdir import WorkDir, default_work_dir
from calibrefine_cli.pipeline.pool import run_pool
from calibrefine_cli.pipeline.stage import ProgressFactory, StageResult, no_progress
from calibrefine_cli.pipeline.stages import (
    run_attention,
    run_coarse,
    run_detect,
    run_extract,
    run_match,
    run_refine,
)


def refine_targets(inputs: list[Path], work: Path | None) -> tuple[Path | None, list[Path] | None, Path]:
    """(bag, captures, work dir) of `calib refine [BAG ...] [--work DIR]`: one bag (work default
    `<bag>.calib`), several captures of one site (need --work), or none (refine --work)."""
    from calibrefine_cli.errors import InputError

    if not inputs and work is None:
        raise InputError("give a bag (calib refine BAG) or a work directory (calib refine --work DIR)")
    if len(inputs) > 1 and work is None:
        raise InputError(
            f"{len(inputs)} captures calibrate jointly into one work directory: add --work DIR (e.g. --work site.calib)"
        )
    bag = inputs[0] if len(inputs) == 1 else None
    captures = inputs if len(inputs) > 1 else None
    if work is None:
        assert bag is not None
        work = default_work_dir(bag)
    return bag, captures, work


@holds_work_lock
def run_pipeline(
    bag: Path | None,
    work: Path,
    config: Config,
    force: bool = False,
    progress: ProgressFactory = no_progress,
    on_stage: Callable[[StageResult], None] | None = None,
    captures: list[Path] | None = None,
) -> dict[str, Any]:
    """Every stage the final calibration needs, each skipped when up to date; returns the summary.

    captures: several captures of one site for one joint H, each a bag (extracted and detected into its own
    default work dir, `default_work_dir`) or a work dir with a finished detect stage; their detections are
    pooled into `work` (`run_pool`) before matching."""

    results: list[StageResult] = []

    def record(result: StageResult) -> None:
        results.append(result)
        if on_stage:
            on_stage(result)

    preloads: list[threading.Thread] = []
    try:
        if captures:
            capture_works = []
            for capture in captures:
                if (WorkDir(capture).manifest("detect")).is_file():
                    capture_works.append(capture)  # a finished work dir (e.g. detected with box files)
                    continue
                capture_work = default_work_dir(capture)
                record(run_extract(capture, capture_work, config, force, progress))
                record(run_detect(capture_work, config, False, progress, preloads))
                capture_works.append(capture_work)
            for result in run_pool(work, capture_works, force):
                record(result)
        elif bag is not None:
            record(run_extract(bag, work, config, force, progress))
            record(run_detect(work, config, False, progress, preloads))
        if captures or bag is not None:
            record(run_match(work, config, False, progress))
            record(run_coarse(work, config, False, progress))
        record(run_refine(work, config, force if bag is None and not captures else False, progress))
    finally:
        for thread in preloads:  # never leave the interpreter with an import half done
            thread.join(timeout=10.0)
    if config.attention.enabled:
        record(run_attention(work, config, False, progress))
    from calibrefine_cli.refine.files import DIRECTION, Calibration
    from calibrefine_cli.report.collect import stage_choice

    chosen, scores = stage_choice(work)
    paths = WorkDir(work)
    final = Calibration.load(paths.calibration(chosen))
    refine = Calibration.load(paths.calibration("refine"))
    last = Calibration.load(paths.calibration("attention")) if config.attention.enabled else refine
    stages = {"coarse": Calibration.load(paths.calibration("coarse")).metrics, "iterative": refine.metrics}
    if config.attention.enabled:
        stages["attention"] = last.metrics
    return {
        "H": final.H.tolist(),
        "H_direction": DIRECTION,
        "stage": final.stage,
        "aed_px": final.metrics["aed_px"],
        "rmse_px": final.metrics["rmse_px"],
        "pairs": scores[chosen].matched_boxes,
        "coverage": scores[chosen].coverage,
        "stage_scores": {name: score.to_dict() for name, score in scores.items()},
        "evidence": refine.metrics.get("evidence"),
        "stages": stages,
        "truth": last.extra.get(
            "truth"
        ),  # every stage's truth-pair errors: the last stage's document holds them all
        "calibration_file": str(paths.calibration(chosen).resolve()),
        "calibration_yaml": str(paths.calibration(chosen).with_suffix(".yaml").resolve()),
        "work": str(work.resolve()),
        "skipped": [r.stage for r in results if r.skipped],
        "seconds": {r.stage: r.manifest.get("seconds") for r in results},
    }
