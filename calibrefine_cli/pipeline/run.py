"""`calib refine BAG`: every stage the final calibration needs, each skipped when up to date."""

from __future__ import annotations

import contextlib
import dataclasses
import sys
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


def _calibrate_with_site_model(
    work: Path, config: Config, progress: ProgressFactory, record: Callable[[StageResult], None]
) -> dict[str, Any] | None:
    """Match, coarse and refine; with a site model (`match.model`) that does not fit this bag, label-free instead.

    The model does not fit when the calibration it leads to is refused or has a confidence under
    LOW_CONFIDENCE (a camera that moved, another site): the bag is then matched label-free, as if no model were
    given, and the reason is kept in `site_model_fallback.json`, so a rerun with the same model and detections
    goes label-free at once. Returns None without a model, else {"model", "used", "reason"}."""
    from calibrefine_cli.errors import AmbiguousError, DegenerateError
    from calibrefine_cli.io.artifacts import file_fingerprint, read_json, stage_run_id, write_json
    from calibrefine_cli.match.checkpoint_paths import resolve_model
    from calibrefine_cli.match.evidence import LOW_CONFIDENCE
    from calibrefine_cli.refine.files import Calibration

    def stages(settings: Config) -> None:
        record(run_match(work, settings, False, progress))
        record(run_coarse(work, settings, False, progress))
        record(run_refine(work, settings, False, progress))

    model = config.match.model
    if model is None or not resolve_model(model).is_file():
        stages(config)  # without a model; a missing model file is the match stage's error to name
        return None
    paths = WorkDir(work)
    key = {
        "model": str(model),
        "model_fingerprint": file_fingerprint(resolve_model(model)),
        "detect": stage_run_id(paths.detect),
    }
    reason = None
    if paths.site_model_fallback.is_file():
        earlier = read_json(paths.site_model_fallback)
        if all(earlier.get(k) == v for k, v in key.items()):
            reason = str(earlier.get("reason"))
    if reason is None:
        try:
            stages(config)
        except (AmbiguousError, DegenerateError) as error:
            reason = f"the calibration it gives is refused: {str(error).splitlines()[0]}"
        else:
            evidence = Calibration.load(paths.calibration("refine")).metrics.get("evidence") or {}
            confidence = evidence.get("confidence")
            if confidence is not None and confidence < LOW_CONFIDENCE:
                reason = f"the calibration it gives has confidence {confidence:.2f} < {LOW_CONFIDENCE}"
        if reason is None:
            paths.site_model_fallback.unlink(missing_ok=True)
            return {"model": str(model), "used": True, "reason": None}
        write_json(paths.site_model_fallback, {**key, "reason": reason})
    stages(dataclasses.replace(config, match=dataclasses.replace(config.match, model=None)))
    return {"model": str(model), "used": False, "reason": reason}


def release_unused_memory() -> None:
    """Return memory freed by a finished stage to the operating system: Python's cycles collected, Arrow's
    pool and the C allocator's free lists trimmed (glibc `malloc_trim`; elsewhere nothing). Without it one
    process running every stage keeps each stage's high-water mark, and a long bag's peak grows with it."""
    import ctypes
    import gc

    gc.collect()
    if "pyarrow" in sys.modules:
        sys.modules["pyarrow"].default_memory_pool().release_unused()
    with contextlib.suppress(OSError, AttributeError):  # not glibc: nothing to trim
        ctypes.CDLL("libc.so.6").malloc_trim(0)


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
        release_unused_memory()  # a stage's freed buffers go back to the system before the next one starts
        if on_stage:
            on_stage(result)

    preloads: list[threading.Thread] = []
    fallback = None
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
            fallback = _calibrate_with_site_model(work, config, progress, record)
        else:
            record(run_refine(work, config, force, progress))
    finally:
        for thread in preloads:  # never leave the interpreter with an import half done
            thread.join(timeout=10.0)
    if config.attention.enabled:
        record(run_attention(work, config, False, progress))
    return _summary(work, config, results, fallback)


def _summary(
    work: Path, config: Config, results: list[StageResult], site_model: dict[str, Any] | None
) -> dict[str, Any]:
    """The summary of a pipeline run (`calib refine --json`): the chosen stage's H and metrics, every stage's."""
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
        # the pairs the AED is measured on: the coarse fit's inliers, the refine and attention stages' own pairs
        "aed_pairs": final.metrics.get("inliers", final.metrics.get("pairs")),
        "pairs": scores[chosen].matched_boxes,
        "coverage": scores[chosen].coverage,
        "stage_scores": {name: score.to_dict() for name, score in scores.items()},
        "evidence": refine.metrics.get("evidence"),
        "clock_offset": refine.metrics.get("clock_offset"),
        "stages": stages,
        "truth": last.extra.get(
            "truth"
        ),  # every stage's truth-pair errors: the last stage's document holds them all
        "calibration_file": str(paths.calibration(chosen).resolve()),
        "calibration_yaml": str(paths.calibration(chosen).with_suffix(".yaml").resolve()),
        "work": str(work.resolve()),
        "site_model": site_model,
        "skipped": [r.stage for r in results if r.skipped],
        "seconds": {r.stage: r.manifest.get("seconds") for r in results},
    }
