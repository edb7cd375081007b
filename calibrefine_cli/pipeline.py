"""Stage orchestration with DVC-style caching over a work directory.

Each `run_*` function checks the stage's manifest against its parameters and its inputs'
fingerprints (the bag's content fingerprint, or the upstream stage's run id), skips an up-to-date
stage, and otherwise reruns it; a rerun changes its run id, so every downstream stage reruns too.
"""

from __future__ import annotations

import importlib
import os
import threading
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from calibrefine_cli.config import Config, to_dict
from calibrefine_cli.errors import ArtifactError, InputError, ModelError
from calibrefine_cli.io.artifacts import (
    begin_stage,
    file_fingerprint,
    holds_work_lock,
    load_manifest,
    stage_is_current,
    stage_run_id,
)

ProgressFactory = Callable[[str], Callable[[int, int], None] | None]


def _no_progress(_: str) -> None:
    return None


@dataclass(frozen=True)
class StageResult:
    stage: str
    skipped: bool
    manifest: dict[str, Any]


def _finished(stage_dir: Path, stage: str, skipped: bool) -> StageResult:
    manifest = load_manifest(stage_dir)
    if manifest is None:
        raise ArtifactError(f"{stage_dir}: stage {stage} wrote no manifest")
    return StageResult(stage, skipped, manifest)


@holds_work_lock
def run_extract(
    bag: Path, work: Path, config: Config, force: bool = False, progress: ProgressFactory = _no_progress
) -> StageResult:
    from calibrefine_cli.io.bag import check_bag_path
    from calibrefine_cli.io.extract import extract_bag

    check_bag_path(bag)
    stage_dir = work / "extract"
    params = to_dict(config.extract)
    inputs = {"bag": file_fingerprint(bag)}
    if not force and stage_is_current(stage_dir, params, inputs):
        return _finished(stage_dir, "extract", True)
    previous = load_manifest(stage_dir)
    if previous is not None and not force and previous.get("inputs", {}).get("bag") != inputs["bag"]:
        raise ArtifactError(
            f"{work}: holds the extract of another bag ({previous.get('bag_path')}); "
            "pass --force to replace it or choose another --work"
        )
    run = begin_stage(stage_dir, "extract", params, inputs)
    counts = extract_bag(bag, stage_dir, config.extract, progress("extract"))
    outputs = ["frames.parquet", "images.bin", "clouds.bin"]
    if (stage_dir / "camera_info.json").exists():
        outputs.append("camera_info.json")
    run.finish(outputs, counts, {"bag_path": str(bag.resolve())})
    return _finished(stage_dir, "extract", False)


def upstream(work: Path, *stages: str) -> dict[str, str]:
    """Fingerprints (run ids) of finished upstream stages; a clear error if one is missing."""
    return {stage: stage_run_id(work / stage) for stage in stages}


def default_work_dir(bag: Path) -> Path:
    """`<bag>.calib` beside the bag (its .bag / .mcap / .db3 suffix dropped)."""
    stem = bag.name[: -len(bag.suffix)] if bag.suffix in (".bag", ".mcap", ".db3") else bag.name
    return bag.parent / f"{stem}.calib"


def bag_path_of(work: Path) -> Path | None:
    manifest = load_manifest(work / "extract")
    if manifest is None or "bag_path" not in manifest:
        return None
    return Path(manifest["bag_path"])


@holds_work_lock
def run_detect(
    work: Path,
    config: Config,
    force: bool = False,
    progress: ProgressFactory = _no_progress,
    preload: list[threading.Thread] | None = None,
) -> StageResult:
    """preload: when given and the stage runs, the later stages' imports start on a thread beside it
    (appended to the list, for the caller to join)."""
    stage_dir = work / "detect"
    params = {"camera": to_dict(config.camera), "lidar": to_dict(config.lidar)}
    inputs = upstream(work, "extract")
    for key in ("camera", "lidar"):
        file_option = params[key]["detections_file"]
        if file_option:
            inputs[f"{key}_detections"] = file_fingerprint(Path(file_option))
    if not force and stage_is_current(stage_dir, params, inputs):
        return _finished(stage_dir, "detect", True)
    from calibrefine_cli.detect.run import detect_frames
    from calibrefine_cli.io.extract import FrameStore

    if preload is not None:
        preload.extend(filter(None, [preload_in_background()]))
    run = begin_stage(stage_dir, "detect", params, inputs)
    counts = detect_frames(
        FrameStore(work / "extract"), stage_dir, config.camera, config.lidar, progress("detect")
    )
    run.finish(["camera.parquet", "lidar.parquet", "crops.npz", "points.npz", "ground.json"], counts)
    return _finished(stage_dir, "detect", False)


@holds_work_lock
def run_match(
    work: Path, config: Config, force: bool = False, progress: ProgressFactory = _no_progress
) -> StageResult:
    from calibrefine_cli.match.checkpoint_paths import resolve_model

    stage_dir = work / "match"
    params = to_dict(config.match)
    inputs = upstream(work, "detect")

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
    if not force and stage_is_current(stage_dir, params, inputs):
        return _finished(stage_dir, "match", True)
    from calibrefine_cli.match.run import match_stage  # imports torch: only when the stage runs

    run = begin_stage(stage_dir, "match", params, inputs)
    label_free = ("bootstrap.json", "pseudo_labels.parquet", "hypotheses.npz")
    if params["model"] or params["labels"]:
        for name in label_free:  # a label-free run's leftovers would describe another run
            (stage_dir / name).unlink(missing_ok=True)
    counts = match_stage(work, stage_dir, config.match, progress("match"))
    outputs = ["pairs.parquet", "candidates.parquet"] + [
        name for name in ("model.pt", *label_free) if (stage_dir / name).exists()
    ]
    run.finish(outputs, counts)
    return _finished(stage_dir, "match", False)


@holds_work_lock
def run_coarse(
    work: Path, config: Config, force: bool = False, progress: ProgressFactory = _no_progress
) -> StageResult:
    import numpy as np

    from calibrefine_cli.io.artifacts import read_table, write_table
    from calibrefine_cli.match.frames import load_detections
    from calibrefine_cli.refine.coarse import coarse_calibration
    from calibrefine_cli.refine.files import calibration_document, write_calibration

    stage_dir = work / "coarse"
    params = to_dict(config.coarse)
    inputs = upstream(work, "match")
    if not force and stage_is_current(stage_dir, params, inputs):
        return _finished(stage_dir, "coarse", True)
    run = begin_stage(stage_dir, "coarse", params, inputs)
    pairs = read_table(work / "match" / "pairs.parquet")
    det = load_detections(work)
    xy = np.column_stack([pairs["x"], pairs["y"]]).astype(float) if len(pairs["frame"]) else np.zeros((0, 2))
    uv = np.column_stack([pairs["u"], pairs["v"]]).astype(float) if len(pairs["frame"]) else np.zeros((0, 2))
    from calibrefine_cli.config import scaled_pixels

    result = coarse_calibration(
        xy,
        uv,
        det.image_size,
        scaled_pixels(config.coarse, det.image_size[0]),
        np.asarray(pairs["score"], float) if len(pairs["frame"]) else None,
    )
    metrics = result.metrics()
    write_table(
        stage_dir / "residuals.parquet",
        {
            "frame": pairs["frame"].astype(np.int64),
            "error_px": result.errors,
            "inlier": result.inliers,
            "sampled": np.isin(np.arange(len(xy)), result.sampled),
        },
    )
    from calibrefine_cli.evaluation import truth_errors

    truth = truth_errors(work, {"coarse": result.H})
    write_calibration(
        stage_dir,
        calibration_document(
            result.H, "coarse", det.image_size, metrics, {"truth": truth} if truth else None
        ),
    )
    run.finish(["calibration.json", "calibration.yaml", "residuals.parquet"], metrics)
    return _finished(stage_dir, "coarse", False)


@holds_work_lock
def run_refine(
    work: Path, config: Config, force: bool = False, progress: ProgressFactory = _no_progress
) -> StageResult:
    import numpy as np

    from calibrefine_cli.evaluation import truth_errors
    from calibrefine_cli.geometry.homography import aed, rmse
    from calibrefine_cli.io.artifacts import read_table, write_table
    from calibrefine_cli.match.evidence import refuse_unless_confident
    from calibrefine_cli.match.frames import load_detections
    from calibrefine_cli.match.run import automatic_detectors
    from calibrefine_cli.refine.files import calibration_document, read_calibration, write_calibration
    from calibrefine_cli.refine.iterative import iterative_refinement

    stage_dir = work / "refine"
    params = to_dict(config.refine)
    inputs = upstream(work, "coarse")
    if not force and stage_is_current(stage_dir, params, inputs):
        return _finished(stage_dir, "refine", True)
    run = begin_stage(stage_dir, "refine", params, inputs)
    H0, coarse = read_calibration(work / "coarse" / "calibration.json")
    det = load_detections(work)
    from calibrefine_cli.config import scaled_pixels

    # the paper's initial accumulated set A: the pairs the coarse fit used (block-sampled CFD matches)
    matched = read_table(work / "match" / "pairs.parquet")
    used = read_table(work / "coarse" / "residuals.parquet")["sampled"].astype(bool)
    initial = [
        (int(f), int(c), int(lidar_row))
        for f, c, lidar_row, keep in zip(
            matched["frame"], matched["camera_row"], matched["lidar_row"], used, strict=True
        )
        if keep
    ]
    result = iterative_refinement(
        det, H0, scaled_pixels(config.refine, det.image_size[0]), progress("refine"), initial
    )
    # each segment (the frames one H holds for, split at verified decalibration flags) with its own evidence;
    # the result's evidence is the last segment's: the final H is judged on the frames it holds for
    segments = []
    for segment in result.segments:
        first, last, H = segment.first_frame, segment.last_frame, segment.H
        own = [p for p in result.pairs if first <= p[0] <= last] if segment is result.segments[-1] else []
        part = det.within(first, last)
        segment_evidence = final_evidence(work, part, H, own or _segment_pairs(part, H, config), config)
        errors = _segment_errors(part, H, config)
        segments.append(
            {
                "first_frame": first,
                "last_frame": last,
                "H": (H / abs(H[2, 2])).tolist(),
                "aed_px": aed(errors) if len(errors) else None,
                "matches": len(errors),
                "confidence": segment_evidence.confidence,
            }
        )
    evidence = segment_evidence
    refuse_unless_confident(evidence, config.match.min_confidence, automatic_detectors(work))
    metrics = {
        "aed_px": aed(result.final_errors),
        "rmse_px": rmse(result.final_errors),
        "evidence": evidence.to_dict(),
        "pairs": len(result.pairs),
        "recalibrations": len(result.evolution),
        "updates": sum(bool(r["updated"]) for r in result.evolution),
        "decalibration_flags": [f for f in result.flags if not f.get("dismissed")],
        "dismissed_flags": [f for f in result.flags if f.get("dismissed")],
        "segments": segments,
    }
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
    truth = truth_errors(work, {"coarse": H0, "iterative": result.H})
    document = calibration_document(
        result.H, "iterative", det.image_size, metrics, {"coarse_metrics": coarse["metrics"], "truth": truth}
    )
    write_calibration(stage_dir, document)
    run.finish(
        ["calibration.json", "calibration.yaml", "evolution.parquet", "monitor.parquet", "pairs.parquet"],
        {
            k: v
            for k, v in metrics.items()
            if k not in ("decalibration_flags", "dismissed_flags", "evidence", "segments")
        },
    )
    return _finished(stage_dir, "refine", False)


def _segment_pairs(det: Any, H: Any, config: Config) -> list[tuple[int, int, int]]:
    """(frame, camera row, lidar row) of H's greedy matches in every frame of `det` (refine gate)."""
    from calibrefine_cli.config import scaled_pixels
    from calibrefine_cli.refine.iterative import frame_matches

    gate = scaled_pixels(config.refine, det.image_size[0]).gate_px
    pairs: list[tuple[int, int, int]] = []
    for frame in range(det.frames):
        camera_rows, lidar_rows = det.camera_rows[frame], det.lidar_rows[frame]
        lidar_index, camera_index = frame_matches(
            H, det.lidar_xy[lidar_rows], det.camera_uv[camera_rows], gate
        )
        pairs.extend(
            (frame, int(camera_rows[c]), int(lidar_rows[lidar]))
            for lidar, c in zip(lidar_index, camera_index, strict=True)
        )
    return pairs


def _segment_errors(det: Any, H: Any, config: Config) -> Any:
    """(K,) pixel errors of H on its greedy matches in the frames of `det`."""
    import numpy as np

    from calibrefine_cli.geometry.homography import reprojection_errors

    pairs = _segment_pairs(det, H, config)
    if not pairs:
        return np.zeros(0)
    return reprojection_errors(H, det.lidar_xy[[p[2] for p in pairs]], det.camera_uv[[p[1] for p in pairs]])


def final_evidence(work: Path, det: Any, H: Any, pairs: list[tuple[int, int, int]], config: Config) -> Any:
    """`match.evidence` of the final H: its support against the label-free search's distinct alternatives
    (match/hypotheses.npz, when the match stage wrote one), its one-to-one matches over all frames, and its
    spread under a bootstrap over the frames of its pairs."""
    import numpy as np

    from calibrefine_cli.config import scaled_pixels
    from calibrefine_cli.io.artifacts import read_npz
    from calibrefine_cli.match.bootstrap import SupportScorer, distinct_from
    from calibrefine_cli.match.evidence import combine, frame_bootstrap_spread
    from calibrefine_cli.match.run import lidar_up

    gate = scaled_pixels(config.match, det.image_size[0]).bootstrap_gate_px
    support_of = SupportScorer(det, gate, config.match.support_box_fraction, lidar_up(work))
    own = support_of(H)
    matched_xy = det.lidar_xy[[p[2] for p in own.pairs]] if own.pairs else det.lidar_xy
    path = work / "match" / "hypotheses.npz"
    others = list(read_npz(path)["H"]) if path.is_file() else []
    alternatives = [support_of(o) for o in others if distinct_from(o, [H], matched_xy, gate)]
    xy = det.lidar_xy[[p[2] for p in pairs]] if pairs else np.zeros((0, 2))
    uv = det.camera_uv[[p[1] for p in pairs]] if pairs else np.zeros((0, 2))
    pair_frames = np.array([p[0] for p in pairs], np.int64)
    spread = frame_bootstrap_spread(H, xy, uv, pair_frames, gate, seed=config.match.seed)
    return combine(
        own,
        alternatives,
        spread,
        det.image_size[0],
        len(det.paired_frames()),
        sum(len(r) for r in det.camera_rows),
    )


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


@holds_work_lock
def run_pool(work: Path, captures: list[Path], force: bool = False) -> list[StageResult]:
    """Pool the detections of several captures of one site (finished work dirs) into `work`, as one
    extract + detect: frames renumbered one capture after another, each frame remembering its capture
    (`capture` column; the blobs stay in the captures' extract dirs, `extract/captures.json`). The match,
    coarse and refine stages then fit one H to all of them."""
    import numpy as np

    from calibrefine_cli.io.artifacts import (
        read_json,
        read_npz,
        read_table,
        write_json,
        write_npz,
        write_table,
    )
    from calibrefine_cli.io.extract import CAPTURES_FILE

    sources = [capture.resolve() for capture in captures]
    if work.resolve() in sources:
        raise InputError(
            f"{work}: the joint work directory must not be one of the captures; choose another --work"
        )
    inputs = {}
    for index, source in enumerate(sources):
        inputs[f"capture{index}_extract"] = stage_run_id(source / "extract")
        inputs[f"capture{index}_detect"] = stage_run_id(source / "detect")
    params = {"captures": [str(source) for source in sources]}
    extract_dir, detect_dir = work / "extract", work / "detect"
    if (
        not force
        and stage_is_current(extract_dir, params, inputs)
        and stage_is_current(detect_dir, params, inputs)
    ):
        return [_finished(extract_dir, "extract", True), _finished(detect_dir, "detect", True)]
    frames = [read_table(source / "extract" / "frames.parquet") for source in sources]
    sizes = {(int(f["image_width"][0]), int(f["image_height"][0])) for f in frames if len(f["frame"])}
    if len(sizes) > 1:
        raise InputError(
            f"the captures have different image sizes ({', '.join(f'{w}x{h}' for w, h in sorted(sizes))}); "
            "a joint calibration needs one camera at one resolution"
        )
    offsets = np.concatenate([[0], np.cumsum([len(f["frame"]) for f in frames])]).astype(np.int64)
    extract_run = begin_stage(extract_dir, "extract", params, inputs)
    pooled = {k: np.concatenate([f[k] for f in frames]) for k in frames[0]}
    pooled["frame"] = np.arange(offsets[-1], dtype=np.int64)
    pooled["capture"] = np.repeat(np.arange(len(frames)), np.diff(offsets)).astype(np.int64)
    write_table(extract_dir / "frames.parquet", pooled)
    write_json(extract_dir / CAPTURES_FILE, {"extract_dirs": [str(s / "extract") for s in sources]})
    extract_run.finish(
        ["frames.parquet", CAPTURES_FILE], {"frames": int(offsets[-1]), "captures": len(sources)}
    )
    detect_run = begin_stage(detect_dir, "detect", params, inputs)
    for name in ("camera.parquet", "lidar.parquet"):
        tables = [read_table(source / "detect" / name) for source in sources]
        table = {k: np.concatenate([t[k] for t in tables]) for k in tables[0]}
        table["frame"] = np.concatenate(
            [t["frame"] + offset for t, offset in zip(tables, offsets, strict=False)]
        )
        write_table(detect_dir / name, table)
    for name, key in (("crops.npz", "crops"), ("points.npz", "points")):
        write_npz(
            detect_dir / name, {key: np.concatenate([read_npz(s / "detect" / name)[key] for s in sources])}
        )
    grounds = [read_json(source / "detect" / "ground.json") for source in sources]
    ground = {k: float(np.mean([g[k] for g in grounds])) for k in ("a", "b", "c")}
    write_json(detect_dir / "ground.json", {"equation": grounds[0]["equation"], **ground})
    detect_run.finish(
        ["camera.parquet", "lidar.parquet", "crops.npz", "points.npz", "ground.json"],
        {"frames": int(offsets[-1]), "captures": len(sources)},
    )
    return [_finished(extract_dir, "extract", False), _finished(detect_dir, "detect", False)]


@holds_work_lock
def run_pipeline(
    bag: Path | None,
    work: Path,
    config: Config,
    force: bool = False,
    progress: ProgressFactory = _no_progress,
    on_stage: Callable[[StageResult], None] | None = None,
    captures: list[Path] | None = None,
) -> dict[str, Any]:
    """Every stage the final calibration needs, each skipped when up to date; returns the summary.

    captures: several captures of one site for one joint H, each a bag (extracted and detected into its own
    default work dir, `default_work_dir`) or a work dir with a finished detect stage; their detections are
    pooled into `work` (`run_pool`) before matching."""
    from calibrefine_cli.io.artifacts import read_json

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
                if (capture / "detect" / "manifest.json").is_file():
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
        from calibrefine_cli.refine.attention_stage import run_attention

        record(run_attention(work, config, False, progress))
    from calibrefine_cli.report.collect import stage_choice

    chosen, scores = stage_choice(work)
    document = read_json(work / chosen / "calibration.json")
    coarse = read_json(work / "coarse" / "calibration.json")
    refine = read_json(work / "refine" / "calibration.json")
    stages = {"coarse": coarse["metrics"], "iterative": refine["metrics"]}
    if config.attention.enabled:
        stages["attention"] = read_json(work / "attention" / "calibration.json")["metrics"]
    return {
        "H": document["H_pixel_from_lidar_ground"],
        "H_direction": document["direction"],
        "stage": document["stage"],
        "aed_px": document["metrics"]["aed_px"],
        "rmse_px": document["metrics"]["rmse_px"],
        "pairs": scores[chosen].matched_boxes,
        "coverage": scores[chosen].coverage,
        "stage_scores": {name: score.to_dict() for name, score in scores.items()},
        "evidence": refine["metrics"].get("evidence"),
        "stages": stages,
        # every stage's truth-pair errors (the last stage's document holds them all)
        "truth": read_json(
            work / ("attention" if config.attention.enabled else "refine") / "calibration.json"
        ).get("truth"),
        "calibration_file": str((work / chosen / "calibration.json").resolve()),
        "calibration_yaml": str((work / chosen / "calibration.yaml").resolve()),
        "work": str(work.resolve()),
        "skipped": [r.stage for r in results if r.skipped],
        "seconds": {r.stage: r.manifest.get("seconds") for r in results},
    }
