"""The stage runners: each reads its inputs from the work directory, calls the algorithm (pure functions of
`io/`, `detect/`, `match/`, `refine/`), writes its artifacts and manifest (`CachedStage`), and is skipped when
up to date. Where the bag has simulator truth, the runner scores the finished result against it
(`truth/`) and stores that beside the result; on a real bag that returns None.
"""

from __future__ import annotations

import threading
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from calibrefine_cli.config import Config, scaled_pixels, to_dict
from calibrefine_cli.errors import ArtifactError, InputError, ModelError
from calibrefine_cli.io.artifacts import file_fingerprint, holds_work_lock, load_manifest
from calibrefine_cli.io.workdir import WorkDir
from calibrefine_cli.pipeline.stage import CachedStage, ProgressFactory, StageResult, no_progress, upstream

if TYPE_CHECKING:
    from calibrefine_cli.detect.motion import CameraMove
    from calibrefine_cli.io.detections import DetectionSet


@holds_work_lock
def run_extract(
    bag: Path, work: Path, config: Config, force: bool = False, progress: ProgressFactory = no_progress
) -> StageResult:
    from calibrefine_cli.io.bag import check_bag_path
    from calibrefine_cli.io.extract import extract_bag

    check_bag_path(bag)
    inputs = {"bag": file_fingerprint(bag)}
    stage = CachedStage(work, "extract", to_dict(config.extract), inputs, force)
    if stage.is_current():
        return stage.skipped()
    previous = load_manifest(stage.dir)
    if previous is not None and not force and previous.get("inputs", {}).get("bag") != inputs["bag"]:
        raise ArtifactError(
            f"{work}: holds the extract of another bag ({previous.get('bag_path')}); "
            "pass --force to replace it or choose another --work"
        )
    stage_dir = stage.begin()
    counts = extract_bag(bag, stage_dir, config.extract, progress("extract"))
    outputs = ["frames.parquet", "images.bin", "clouds.bin"]
    if WorkDir(work).camera_info.exists():
        outputs.append("camera_info.json")
    return stage.finish(outputs, counts, {"bag_path": str(bag.resolve())})


@holds_work_lock
def run_detect(
    work: Path,
    config: Config,
    force: bool = False,
    progress: ProgressFactory = no_progress,
    preload: list[threading.Thread] | None = None,
) -> StageResult:
    """preload: when given and the stage runs, the later stages' imports start on a thread beside it
    (appended to the list, for the caller to join)."""
    params = {"camera": to_dict(config.camera), "lidar": to_dict(config.lidar)}
    inputs = upstream(work, "extract")
    for key in ("camera", "lidar"):
        file_option = params[key]["detections_file"]
        if file_option:
            inputs[f"{key}_detections"] = file_fingerprint(Path(file_option))
    stage = CachedStage(work, "detect", params, inputs, force)
    if stage.is_current():
        return stage.skipped()
    from calibrefine_cli.detect.run import detect_frames
    from calibrefine_cli.io.arrays import NpyRowWriter
    from calibrefine_cli.io.artifacts import write_json, write_table
    from calibrefine_cli.io.extract import FrameStore
    from calibrefine_cli.pipeline.preload import preload_in_background

    if preload is not None:
        preload.extend(filter(None, [preload_in_background()]))
    stage.begin()
    paths = WorkDir(work)
    for legacy in ("crops.npz", "points.npz"):  # the layout of calibrefine 0.1
        (paths.detect / legacy).unlink(missing_ok=True)
    crop_shape = (config.camera.crop_px, config.camera.crop_px, 3)
    with (
        NpyRowWriter(paths.crops, crop_shape, np.uint8) as crops,
        NpyRowWriter(paths.points, (config.lidar.sample_points, 4), np.float32) as samples,
    ):
        found = detect_frames(
            FrameStore(paths.extract), config.camera, config.lidar, progress("detect"), crops, samples
        )
        write_table(paths.camera_table, found.camera)
        write_table(paths.lidar_table, found.lidar)
        write_table(paths.camera_motion, found.motion)
        crops.commit()
        samples.commit()
    a, b, c = found.ground
    write_json(
        WorkDir(work).ground, {"equation": "z = a*x + b*y + c (LiDAR frame, m)", "a": a, "b": b, "c": c}
    )
    return stage.finish(
        [
            "camera.parquet",
            "lidar.parquet",
            "camera_motion.parquet",
            "crops.npy",
            "points.npy",
            "ground.json",
        ],
        found.counts,
    )


def _match_inputs(work: Path, config: Config) -> tuple[dict[str, Any], list[CameraMove]]:
    """The match stage's inputs: the detect run, the camera moves its detections are registered by (a camera
    that moved during the recording has its boxes matched in the first frame's view), and the checkpoint or
    label table it reads."""
    from calibrefine_cli.match.checkpoint_paths import resolve_model
    from calibrefine_cli.pipeline.inputs import image_width, recorded_camera_moves

    params = to_dict(config.match)
    inputs: dict[str, Any] = upstream(work, "detect")
    moves = recorded_camera_moves(work, scaled_pixels(config.refine, image_width(work)))
    if moves:
        inputs["camera_moves"] = [[int(move.frame), *np.round(move.shift, 4).tolist()] for move in moves]
    if params["model"]:
        model_path = resolve_model(params["model"])
        if not model_path.is_file():
            raise ModelError(
                f"{model_path}: no such CFD checkpoint; train one with `calib match train` or omit --model"
            )
        inputs["model"] = file_fingerprint(model_path)
    if params["labels"] and params["labels"] != "truth":
        if not Path(params["labels"]).is_file():
            raise InputError(
                f"{params['labels']}: no such label table; give a CSV/Parquet of frame, camera_det, lidar_det"
            )
        inputs["labels"] = file_fingerprint(Path(params["labels"]))
    return inputs, moves


@holds_work_lock
def run_match(
    work: Path, config: Config, force: bool = False, progress: ProgressFactory = no_progress
) -> StageResult:
    """The match stage: a given checkpoint (`match.model`), a label table (`match.labels`; "truth": the
    simulator's), or the label-free search's pseudo-labels train the CFD, which then matches every frame."""
    inputs, moves = _match_inputs(work, config)
    stage = CachedStage(work, "match", to_dict(config.match), inputs, force)
    if stage.is_current():
        return stage.skipped()
    from calibrefine_cli.detect.motion import in_first_view
    from calibrefine_cli.io.artifacts import write_json, write_npz, write_table
    from calibrefine_cli.io.detections import load_detections
    from calibrefine_cli.match.run import alternatives_arrays, match_detections, pseudo_labels, read_labels
    from calibrefine_cli.match.train import load_model, settings_of, train_cfd  # imports torch
    from calibrefine_cli.pipeline.inputs import automatic_detectors, lidar_up, training_data

    match = config.match
    stage_dir = stage.begin()
    label_free = ("bootstrap.json", "pseudo_labels.parquet", "hypotheses.npz")
    if match.model or match.labels:
        for name in label_free:  # a label-free run's leftovers would describe another run
            (stage_dir / name).unlink(missing_ok=True)
    det = in_first_view(load_detections(work), moves)
    empty = [
        sensor
        for sensor, rows in (("camera", det.camera_rows), ("LiDAR", det.lidar_rows))
        if sum(len(r) for r in rows) == 0
    ]
    if empty:
        from calibrefine_cli.match.evidence import AUTOMATIC_DETECTORS_ADVICE

        raise InputError(
            f"{work}: no objects detected in one of the sensors ({' and '.join(empty)}: none in "
            f"{det.frames} frames); nothing to match"
            + (AUTOMATIC_DETECTORS_ADVICE if automatic_detectors(work) else " (check the detections files)")
        )
    data = training_data(work, det)
    counts: dict[str, Any] = {"camera_moves": len(moves)} if moves else {}
    prior_H = None
    validation_frames = None
    if match.model is not None:
        model, _ = load_model(Path(match.model), match.device)
        counts["source"] = f"model {match.model}"
    else:
        if match.labels == "truth":
            from calibrefine_cli.truth.labels import truth_labels

            truth_labels(work, data)
            counts["source"] = "labels truth (the simulator's)"
        elif match.labels is not None:
            data.positives = read_labels(Path(match.labels), det)
            counts["source"] = f"labels {match.labels}"
        else:
            labels = pseudo_labels(det, match, lidar_up(work), automatic_detectors(work))
            write_npz(WorkDir(work).hypotheses, alternatives_arrays(labels.result))
            labels.apply(data, det)
            prior_H = labels.result.H
            write_table(stage_dir / "pseudo_labels.parquet", labels.table())
            write_json(stage_dir / "bootstrap.json", labels.document())
            counts["source"] = "label-free bootstrap"
            counts["pseudo_positive_pairs"] = len(data.positives)
            counts["ignored_pairs"] = len(data.ignored)
        model, training = train_cfd(data, settings_of(match), WorkDir(work).model, progress("match"))
        counts["training"] = {
            "validation": training["validation"],
            "seconds": training["seconds"],
            "epochs": len(training["history"]),
            "steps": training["steps"],
        }
        if prior_H is None:
            validation_frames = training["validation_frame_list"]
    matches = match_detections(model, data, match, prior_H, validation_frames)
    write_table(stage_dir / "candidates.parquet", matches.candidates)
    write_table(WorkDir(work).matched_pairs, matches.pairs)
    counts.update(matches.counts)
    outputs = ["pairs.parquet", "candidates.parquet"] + [
        name for name in ("model.pt", *label_free) if (stage_dir / name).exists()
    ]
    return stage.finish(outputs, counts)


def _truth_errors(work: Path, matrices: dict[str, Any], framewise: dict[str, Any] | None = None) -> Any:
    """The truth-pair errors of finished matrices (truth/evaluate.py); None on a real bag."""
    from calibrefine_cli.truth.evaluate import truth_errors

    return truth_errors(work, matrices, framewise)


@holds_work_lock
def run_coarse(
    work: Path, config: Config, force: bool = False, progress: ProgressFactory = no_progress
) -> StageResult:
    from calibrefine_cli.io.artifacts import read_table, write_table
    from calibrefine_cli.io.detections import load_detections
    from calibrefine_cli.refine.coarse import coarse_calibration
    from calibrefine_cli.refine.files import Calibration

    stage = CachedStage(work, "coarse", to_dict(config.coarse), upstream(work, "match"), force)
    if stage.is_current():
        return stage.skipped()
    stage_dir = stage.begin()
    pairs = read_table(WorkDir(work).matched_pairs)
    det = load_detections(work)
    xy = np.column_stack([pairs["x"], pairs["y"]]).astype(float) if len(pairs["frame"]) else np.zeros((0, 2))
    uv = np.column_stack([pairs["u"], pairs["v"]]).astype(float) if len(pairs["frame"]) else np.zeros((0, 2))
    # a center the image border cuts across an axis is biased along it: that coordinate gets no weight in the fit
    weights = det.center_weights(config.coarse.border_margin_px)[np.asarray(pairs["camera_row"], np.int64)]
    result = coarse_calibration(
        xy,
        uv,
        det.image_size,
        scaled_pixels(config.coarse, det.image_size[0]),
        np.asarray(pairs["score"], float) if len(pairs["frame"]) else None,
        weights,
    )
    metrics = result.metrics()
    write_table(
        WorkDir(work).coarse_residuals,
        {
            "frame": pairs["frame"].astype(np.int64),
            "error_px": result.errors,
            "inlier": result.inliers,
            "sampled": np.isin(np.arange(len(xy)), result.sampled),
        },
    )
    truth = _truth_errors(work, {"coarse": result.H})
    Calibration(result.H, "coarse", det.image_size, metrics, {"truth": truth} if truth else {}).save(
        stage_dir
    )
    return stage.finish(["calibration.json", "calibration.yaml", "residuals.parquet"], metrics)


@holds_work_lock
def run_refine(
    work: Path, config: Config, force: bool = False, progress: ProgressFactory = no_progress
) -> StageResult:
    """Iterative refinement (Algorithm 1) from the coarse H, judged by its evidence: refused (exit 4) below
    `match.min_confidence`."""
    from calibrefine_cli.io.artifacts import read_npz
    from calibrefine_cli.io.detections import load_detections
    from calibrefine_cli.match.evidence import refuse_unless_confident
    from calibrefine_cli.pipeline.inputs import (
        automatic_detectors,
        coarse_pairs,
        lidar_up,
        recorded_camera_moves,
    )
    from calibrefine_cli.refine.evidence import refine_metrics
    from calibrefine_cli.refine.files import Calibration
    from calibrefine_cli.refine.iterative import iterative_refinement

    stage = CachedStage(work, "refine", to_dict(config.refine), upstream(work, "coarse"), force)
    if stage.is_current():
        return stage.skipped()
    stage_dir = stage.begin()
    coarse = Calibration.load(WorkDir(work).calibration("coarse"))
    det = load_detections(work)
    refine_config = scaled_pixels(config.refine, det.image_size[0])
    moves = recorded_camera_moves(work, refine_config)
    result = iterative_refinement(det, coarse.H, refine_config, progress("refine"), coarse_pairs(work), moves)
    hypotheses = WorkDir(work).hypotheses
    rivals = list(read_npz(hypotheses)["H"]) if hypotheses.is_file() else []
    metrics, evidence = refine_metrics(det, result, config, lidar_up(work), rivals, moves)
    refuse_unless_confident(evidence, config.match.min_confidence, automatic_detectors(work))
    metrics["clock_offset"] = _clock_offset(work, det, result.H, result.pairs, config)
    _write_refine_tables(stage_dir, result)
    truth = _truth_errors(work, {"coarse": coarse.H, "iterative": result.H})
    extra = {"coarse_metrics": coarse.metrics, "truth": truth}
    Calibration(result.H, "iterative", det.image_size, metrics, extra).save(stage_dir)
    return stage.finish(
        ["calibration.json", "calibration.yaml", "evolution.parquet", "monitor.parquet", "pairs.parquet"],
        {
            k: v
            for k, v in metrics.items()
            if k not in ("decalibration_flags", "dismissed_flags", "evidence", "segments")
        },
    )


def _clock_offset(
    work: Path, det: DetectionSet, H: np.ndarray, pairs: list[tuple[int, int, int]], config: Config
) -> dict[str, Any] | None:
    """The image-stamp offset measured on the final matches (refine/clock.py), with the total --time-offset it
    implies and whether it is large and certain enough to warn of; None without enough moving matches, and for a
    joint work dir (each capture has its own clock and --time-offset: calibrate one alone to measure it)."""
    from calibrefine_cli.io.artifacts import read_table
    from calibrefine_cli.refine.clock import clock_metrics, clock_offset_of

    frames = read_table(WorkDir(work).frames)
    stamps = np.asarray(frames["cloud_stamp_ns"], np.int64)
    capture = np.asarray(frames.get("capture", np.zeros(len(stamps), np.int64)))
    if len(np.unique(capture)) > 1:
        return None
    scale = scaled_pixels(config.refine, det.image_size[0]).gate_px / 4  # the soft-L1 scale, as the refits'
    gap = np.asarray(frames["dt_s"], float)
    estimate = clock_offset_of(det, H, pairs, (stamps - stamps.min()) / 1e9, capture, gap, scale)
    if estimate is None:
        return None
    return clock_metrics(estimate, config.extract.time_offset_s, config.refine.clock_warning_s)


@holds_work_lock
def run_attention(
    work: Path, config: Config, force: bool = False, progress: ProgressFactory = no_progress
) -> StageResult:
    """The attention refinement over a work directory whose refine stage is done (refine/attention_stage.py)."""
    import time

    from calibrefine_cli.io.artifacts import write_npz, write_table
    from calibrefine_cli.io.detections import load_detections
    from calibrefine_cli.io.extract import FrameStore
    from calibrefine_cli.refine.attention import save_attention
    from calibrefine_cli.refine.attention_stage import (
        attention_metrics,
        build_attention_data,
        refine_with_attention,
    )
    from calibrefine_cli.refine.files import Calibration

    stage = CachedStage(work, "attention", to_dict(config.attention), upstream(work, "refine"), force)
    if stage.is_current():
        return stage.skipped()
    stage_dir = stage.begin()
    refine = Calibration.load(WorkDir(work).calibration("refine"))
    H = refine.H
    det = load_detections(work)
    attention = scaled_pixels(config.attention, det.image_size[0])
    data = build_attention_data(FrameStore(WorkDir(work).extract), det, H, attention, attention.gate_px)
    flags = [int(f["flagged_frame"]) for f in refine.metrics.get("decalibration_flags", [])]
    started = time.perf_counter()
    outcome = refine_with_attention(data, H, attention, attention.gate_px, flags, progress("attention"))
    seconds = time.perf_counter() - started
    save_attention(
        stage_dir / "model.pt", outcome["model"], H, data.normalization, det.image_size, outcome["history"]
    )
    write_npz(
        stage_dir / "framewise.npz",
        {"frame": np.arange(len(data)), "H_pixel_from_lidar_ground": outcome["framewise"]},
    )
    history = outcome["history"] or [{"epoch": 0, "loss": float("nan"), "rms_px": float("nan")}]
    write_table(stage_dir / "history.parquet", {k: np.array([h[k] for h in history]) for k in history[0]})
    metrics = attention_metrics(data, outcome, seconds)
    truth = _truth_errors(
        work,
        {
            "coarse": Calibration.load(WorkDir(work).calibration("coarse")).H,
            "iterative": H,
            "attention": outcome["global_H"],
        },
        framewise={"attention_framewise": outcome["framewise"]},
    )
    extra = {
        "iterative_metrics": refine.metrics,
        "truth": truth,
        "framewise_file": "framewise.npz (per-frame H* = H x H_delta, same direction)",
    }
    Calibration(outcome["global_H"], "attention", det.image_size, metrics, extra).save(stage_dir)
    return stage.finish(
        ["calibration.json", "calibration.yaml", "model.pt", "framewise.npz", "history.parquet"],
        {k: v for k, v in metrics.items() if k not in ("heldout", "updates")},
    )


def _write_refine_tables(stage_dir: Path, result: Any) -> None:
    """evolution.parquet (one row per recalibration), monitor.parquet (per frame), pairs.parquet (accumulated)
    of a `refine.iterative.RefineResult`."""
    from calibrefine_cli.io.artifacts import write_table

    evolution = result.evolution or [
        {
            "interval_start": 0,
            "interval_end": 0,
            "pairs": 0,
            "aed_new_px": np.nan,
            "aed_best_px": np.nan,
            "score_new_px": np.nan,
            "score_best_px": np.nan,
            "updated": False,
        }
    ]
    write_table(
        stage_dir / "evolution.parquet", {k: np.array([r[k] for r in evolution]) for k in evolution[0]}
    )
    write_table(
        stage_dir / "monitor.parquet",
        {k: np.array([r[k] for r in result.monitor]) for k in result.monitor[0]},
    )
    write_table(
        stage_dir / "pairs.parquet",
        {
            "frame": np.array([p[0] for p in result.pairs], np.int64),
            "camera_row": np.array([p[1] for p in result.pairs], np.int64),
            "lidar_row": np.array([p[2] for p in result.pairs], np.int64),
            "error_px": result.final_errors,
        },
    )
