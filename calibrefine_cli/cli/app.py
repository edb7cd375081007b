"""`calib`: the command-line entry point (Typer). Heavy imports happen inside commands."""

from __future__ import annotations

import math
import sys
from pathlib import Path
from typing import Annotated

import typer

from calibrefine_cli import __version__
from calibrefine_cli.cli.common import (
    BagWorkOption,
    ForceOption,
    JsonOption,
    JunitOption,
    MaxAedOption,
    MaxRmseOption,
    MinConfidenceOption,
    QuietOption,
    WorkOption,
    alerts,
    console,
    emit_json,
    print_table,
    progress_bars,
    stage_line,
)
from calibrefine_cli.errors import CalibError, QualityGateError
from calibrefine_cli.io.workdir import WorkDir

app = typer.Typer(
    name="calib",
    help="Automatic targetless LiDAR-camera calibration from ROS logs (CalibRefine).",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)
config_app = typer.Typer(help="Inspect the configuration.", no_args_is_help=True)
app.add_typer(config_app, name="config")


def _version(value: bool) -> None:
    if value:
        print(f"calib {__version__}")
        raise typer.Exit()


@app.callback()
def root(
    version: Annotated[
        bool, typer.Option("--version", callback=_version, is_eager=True, help="Print the version.")
    ] = False,
    debug: Annotated[bool, typer.Option("--debug", help="Show tracebacks for errors.")] = False,
    config: Annotated[
        Path | None,
        typer.Option(
            "--config",
            help="YAML file of parameters, shaped like `calib config dump` (any subset); options override it.",
        ),
    ] = None,
) -> None:
    """calibrefine: calibrate a LiDAR to a camera from recorded logs, fully automatically."""
    from calibrefine_cli.cli.options import CONFIG_FILE

    CONFIG_FILE[:] = [config] if config is not None else []
    console.quiet = False  # each command sets it from its own -q


@config_app.command("dump")
def config_dump(
    describe: Annotated[
        bool, typer.Option("--describe", help="Each parameter under a comment: what it does, its unit.")
    ] = False,
) -> None:
    """Print every parameter (YAML): the defaults, or the values after `calib --config FILE`."""
    import yaml

    from calibrefine_cli.cli.options import build_config
    from calibrefine_cli.config import described_yaml, to_dict

    config = build_config()
    sys.stdout.write(described_yaml(config) if describe else yaml.safe_dump(to_dict(config), sort_keys=False))


# the options of `calib simulate`
SimulateOutOption = Annotated[
    Path, typer.Option("--out", "-o", help="Bag to write: a ROS2 bag folder (mcap/db3) or a .bag file.")
]
SimulateClockOffsetOption = Annotated[
    float, typer.Option(help="Seconds added to image header stamps (camera clock error).")
]
SimulateCameraYawOption = Annotated[
    float, typer.Option(help="Camera heading, degrees counter-clockwise from east.")
]
SimulateBumpFrameOption = Annotated[
    int | None, typer.Option(help="Sweep from which the camera is turned (decalibration).")
]
SimulateImageFormatOption = Annotated[
    str,
    typer.Option(
        help="jpeg | png (CompressedImage) or bgr8 | rgb8 | bgra8 | mono8 | mono16 | yuv422 (Image)."
    ),
]

SimulateFormatOption = Annotated[
    str | None,
    typer.Option(
        "--format",
        help="mcap, db3 or bag (ROS1); by default the --out name says: .bag is ROS1, .db3 db3, else mcap.",
    ),
]


@app.command()
def simulate(
    out: SimulateOutOption,
    seed: Annotated[int, typer.Option(help="Random seed; the same seed gives the same bag.")] = 0,
    frames: Annotated[int, typer.Option(help="LiDAR sweeps to simulate.")] = 300,
    objects: Annotated[int, typer.Option(help="Mean number of moving objects in the scene.")] = 14,
    width: Annotated[int, typer.Option(help="Image width, pixels.")] = 1920,
    height: Annotated[int, typer.Option(help="Image height, pixels.")] = 1080,
    channels: Annotated[int, typer.Option(help="LiDAR channels.")] = 32,
    azimuth_steps: Annotated[int, typer.Option(help="LiDAR azimuth steps per sweep.")] = 1800,
    lidar_rate: Annotated[float, typer.Option(help="LiDAR rate, Hz.")] = 10.0,
    min_elevation: Annotated[float, typer.Option(help="Lowest LiDAR channel elevation, degrees.")] = -25.0,
    max_elevation: Annotated[float, typer.Option(help="Highest LiDAR channel elevation, degrees.")] = 15.0,
    camera_rate: Annotated[float, typer.Option(help="Camera rate, Hz.")] = 15.0,
    clock_offset: SimulateClockOffsetOption = 0.0,
    camera_height: Annotated[float, typer.Option(help="Camera height above the road, m.")] = 6.6,
    camera_yaw: SimulateCameraYawOption = 45.0,
    camera_pitch: Annotated[float, typer.Option(help="Camera downward tilt, degrees.")] = 16.0,
    focal: Annotated[float, typer.Option(help="Focal length in pixels at 1920 px width.")] = 1150.0,
    k1: Annotated[float, typer.Option(help="Radial distortion k1 (0: none).")] = 0.0,
    k2: Annotated[float, typer.Option(help="Radial distortion k2.")] = 0.0,
    bump_frame: SimulateBumpFrameOption = None,
    bump_deg: Annotated[float, typer.Option(help="Pan of the camera from --bump-frame on, degrees.")] = 0.5,
    bump_tilt: Annotated[
        float,
        typer.Option(
            help="Tilt of the camera from --bump-frame on (after the pan; positive: down), degrees."
        ),
    ] = 0.0,
    image_format: SimulateImageFormatOption = "jpeg",
    jpeg_quality: Annotated[int, typer.Option(help="JPEG quality (1-100).")] = 90,
    bag_format: SimulateFormatOption = None,
    compress: Annotated[bool, typer.Option(help="zstd-compress messages (ROS2 bags).")] = False,
    force: ForceOption = False,
    json_output: JsonOption = False,
    quiet: QuietOption = False,
) -> None:
    """Simulate an intersection into a real bag with exact ground truth beside it."""
    from calibrefine_cli.sim.simulate import SimConfig, bag_format_for
    from calibrefine_cli.sim.simulate import simulate as run_simulation

    config = SimConfig(
        seed=seed,
        frames=frames,
        objects=objects,
        width=width,
        height=height,
        channels=channels,
        azimuth_steps=azimuth_steps,
        lidar_rate_hz=lidar_rate,
        lidar_min_elevation_deg=min_elevation,
        lidar_max_elevation_deg=max_elevation,
        camera_rate_hz=camera_rate,
        clock_offset_s=clock_offset,
        camera_height=camera_height,
        camera_yaw_deg=camera_yaw,
        camera_pitch_deg=camera_pitch,
        focal_px=focal,
        distortion_k1=k1,
        distortion_k2=k2,
        bump_frame=bump_frame,
        bump_deg=bump_deg if bump_frame is not None else 0.0,
        bump_tilt_deg=bump_tilt if bump_frame is not None else 0.0,
        image_format=image_format,
        jpeg_quality=jpeg_quality,
        bag_format=bag_format_for(out, bag_format),
        compress=compress,
    )
    console.quiet = quiet
    with progress_bars(not quiet) as progress:
        result = run_simulation(config, out, progress("simulate"), force=force)
    console.print(
        f"wrote {result['bag']} ({result['sweeps']} sweeps, {result['images']} images) and truth {result['truth']}"
    )
    if json_output:
        emit_json(result)


@app.command()
def extract(
    bag: Annotated[Path, typer.Argument(help="A .bag, .db3 or .mcap log, or a ROS2 bag folder.")],
    work: BagWorkOption = None,
    image_topic: Annotated[
        str | None, typer.Option(help="Image topic (default: the only Image/CompressedImage topic).")
    ] = None,
    cloud_topic: Annotated[
        str | None, typer.Option(help="PointCloud2 topic (default: the only one).")
    ] = None,
    max_dt: Annotated[float | None, typer.Option(help="Largest stamp gap for a sweep-image pair, s.")] = None,
    time_offset: Annotated[
        float | None,
        typer.Option(help="Seconds added to image stamps to put them on the LiDAR clock."),
    ] = None,
    max_frames: Annotated[int | None, typer.Option(help="Stop after this many pairs.")] = None,
    force: ForceOption = False,
    json_output: JsonOption = False,
    quiet: QuietOption = False,
) -> None:
    """Pair LiDAR sweeps with images by header stamp and write them to the work directory."""
    from calibrefine_cli.cli.options import build_config
    from calibrefine_cli.pipeline import default_work_dir, run_extract

    work = work or default_work_dir(bag)
    config = build_config(
        work,
        extract={
            "image_topic": image_topic,
            "cloud_topic": cloud_topic,
            "max_dt_s": max_dt,
            "time_offset_s": time_offset,
            "max_frames": max_frames,
        },
    )
    console.quiet = quiet
    with progress_bars(not quiet) as progress:
        result = run_extract(bag, work, config, force, progress)
    stage_line(result)
    pairing = result.manifest["counts"]["pairing"]
    console.print(
        f"pairs {pairing['pairs']} of {pairing['clouds']} sweeps ({pairing['images']} images), dropped {pairing['dropped']}, "
        f"|dt| median {pairing['dt_abs_median_s'] * 1e3:.1f} ms, max {pairing['dt_abs_max_s'] * 1e3:.1f} ms"
    )
    if json_output:
        emit_json(result.manifest)


@app.command()
def detect(
    work: WorkOption = Path("work"),
    camera_detector: Annotated[str | None, typer.Option(help="background | yolo | import.")] = None,
    weights: Annotated[
        Path | None, typer.Option(help="Ultralytics YOLO weights for --camera-detector yolo.")
    ] = None,
    camera_detections: Annotated[
        Path | None, typer.Option(help="CSV/Parquet boxes: stamp_ns, x0, y0, x1, y1[, label, score].")
    ] = None,
    lidar_detections: Annotated[
        Path | None,
        typer.Option(help="CSV/Parquet 3D boxes: stamp_ns, cx, cy, cz, sx, sy, sz, yaw[, label, score]."),
    ] = None,
    eps: Annotated[float | None, typer.Option(help="DBSCAN radius, m.")] = None,
    min_points: Annotated[int | None, typer.Option(help="DBSCAN core neighbours.")] = None,
    ground_margin: Annotated[
        float | None, typer.Option(help="Drop points this close to the ground plane, m.")
    ] = None,
    max_range: Annotated[float | None, typer.Option(help="Largest horizontal range kept, m.")] = None,
    min_box: Annotated[int | None, typer.Option(help="Smallest camera box side, pixels.")] = None,
    force: ForceOption = False,
    json_output: JsonOption = False,
    quiet: QuietOption = False,
) -> None:
    """Detect objects per frame: camera boxes and LiDAR clusters (with crops and point samples)."""
    from calibrefine_cli.cli.options import build_config
    from calibrefine_cli.pipeline import run_detect

    config = build_config(
        work,
        camera=camera_options(camera_detector, weights, camera_detections, min_box),
        lidar=lidar_options(lidar_detections, eps, min_points, ground_margin, max_range),
    )
    console.quiet = quiet
    with progress_bars(not quiet) as progress:
        result = run_detect(work, config, force, progress)
    stage_line(result)
    counts = result.manifest["counts"]
    console.print(
        f"{counts['camera_detections']} camera boxes, {counts['lidar_detections']} LiDAR clusters in {counts['frames']} frames"
    )
    unmatched = counts["imported_rows_without_frame"]
    if unmatched["camera"] or unmatched["lidar"]:
        console.print(
            f"[yellow]imported rows with no frame: camera {unmatched['camera']}, lidar {unmatched['lidar']}[/yellow]"
        )
    if json_output:
        emit_json(result.manifest)


def camera_options(
    detector: str | None, weights: Path | None, detections: Path | None, min_box: int | None
) -> dict[str, object]:
    if detections is not None and detector in (None, "background"):
        detector = "import"
    return {
        "detector": detector,
        "weights": str(weights) if weights else None,
        "detections_file": str(detections) if detections else None,
        "min_box_px": min_box,
    }


def lidar_options(
    detections: Path | None,
    eps: float | None,
    min_points: int | None,
    ground_margin: float | None,
    max_range: float | None,
) -> dict[str, object]:
    return {
        "detector": "import" if detections is not None else None,
        "detections_file": str(detections) if detections else None,
        "eps_m": eps,
        "min_points": min_points,
        "ground_margin_m": ground_margin,
        "max_range_m": max_range,
    }


@app.command("evaluate")
def evaluate(
    work: WorkOption = Path("work"),
    truth: Annotated[
        Path | None, typer.Option(help="Simulator object table (default: beside the extracted bag).")
    ] = None,
    json_output: JsonOption = False,
) -> None:
    """Score the work directory's detections (and matches, when present) against simulator truth."""
    from calibrefine_cli.truth.evaluate import evaluate_work

    report = evaluate_work(work, truth)
    from rich.table import Table

    table = Table(title="Detection vs simulator truth")
    for column in ("detector", "recall", "precision", "required", "detections"):
        table.add_column(column)
    detection = report["detection"]
    table.add_row(
        "camera",
        f"{detection['camera_recall']:.3f}",
        f"{detection['camera_precision']:.3f}",
        str(detection["camera_required"]),
        str(detection["camera_detections"]),
    )
    table.add_row(
        "lidar",
        f"{detection['lidar_recall']:.3f}",
        f"{detection['lidar_precision']:.3f}",
        str(detection["lidar_required"]),
        str(detection["lidar_detections"]),
    )
    print_table(table)
    if "matching" in report:
        matching = report["matching"]
        console.print(
            f"matching: top-1 {matching['top1']:.3f} over {matching['true_pairs']} true pairs "
            f"({matching['top1_unambiguous']:.3f} over the {matching['true_pairs'] - matching['ambiguous_true_pairs']} "
            f"not shared by two seen objects), precision {matching['precision']:.3f} of {matching['matches']} matches; "
            f"by object (any detection of the box's object): top-1 {matching['object_top1']:.3f}, "
            f"precision {matching['object_precision']:.3f}"
        )
    if json_output:
        emit_json(report)


match_app = typer.Typer(help="Match camera and LiDAR objects (CFD).", invoke_without_command=True)
app.add_typer(match_app, name="match")


@match_app.callback()
def match(
    context: typer.Context,
    work: WorkOption = Path("work"),
    model: Annotated[
        Path | None,
        typer.Option(
            help="CFD checkpoint, or `default` for the shipped simulated-site model (default: label-free bootstrap + training on this bag)."
        ),
    ] = None,
    labels: Annotated[
        Path | None, typer.Option(help="Label table (frame, camera_det, lidar_det) to train on instead.")
    ] = None,
    threshold: Annotated[float | None, typer.Option(help="Same-probability needed for a match.")] = None,
    epochs: Annotated[int | None, typer.Option(help="CFD training epochs.")] = None,
    device: Annotated[str | None, typer.Option(help="cpu or cuda.")] = None,
    force: ForceOption = False,
    json_output: JsonOption = False,
    quiet: QuietOption = False,
) -> None:
    """Score every camera x LiDAR pair per frame and keep one-to-one matches (pairs.parquet)."""
    if context.invoked_subcommand is not None:
        return
    from calibrefine_cli.cli.options import build_config
    from calibrefine_cli.pipeline import run_match

    config = build_config(work, match=match_options(model, labels, threshold, epochs, device))
    console.quiet = quiet
    with progress_bars(not quiet) as progress:
        result = run_match(work, config, force, progress)
    stage_line(result)
    counts = result.manifest["counts"]
    console.print(
        f"{counts['matches']} matches in {counts['frames_with_matches']} frames ({counts['source']})"
    )
    if json_output:
        emit_json(result.manifest)


def match_options(
    model: Path | None, labels: Path | None, threshold: float | None, epochs: int | None, device: str | None
) -> dict[str, object]:
    return {
        "model": str(model) if model else None,
        "labels": str(labels) if labels else None,
        "threshold": threshold,
        "epochs": epochs,
        "device": device,
    }


@match_app.command("train")
def match_train(
    work: WorkOption = Path("work"),
    labels: Annotated[
        str, typer.Option(help="'truth' (simulator truth beside the bag) or a label table file.")
    ] = "truth",
    out: Annotated[Path, typer.Option(help="Checkpoint to write (weights + config + metrics).")] = Path(
        "cfd.pt"
    ),
    epochs: Annotated[int, typer.Option(help="Epochs.")] = 12,
    device: Annotated[str, typer.Option(help="cpu or cuda.")] = "cpu",
    seed: Annotated[int, typer.Option(help="Random seed.")] = 0,
    force: ForceOption = False,
    json_output: JsonOption = False,
    quiet: QuietOption = False,
) -> None:
    """Train a CFD checkpoint from labelled pairs; an unfinished checkpoint at --out is resumed."""
    from calibrefine_cli.cli.options import check_option
    from calibrefine_cli.errors import InputError
    from calibrefine_cli.match.run import read_labels
    from calibrefine_cli.match.train import UNCAPPED_STEPS, TrainSettings, train_cfd
    from calibrefine_cli.pipeline.inputs import training_data
    from calibrefine_cli.truth.labels import truth_labels

    check_option("match.epochs", epochs)
    check_option("match.device", device)
    check_option("match.seed", seed, "--seed")

    if out.exists() and force:
        out.unlink()
    data = training_data(work)
    if labels == "truth":
        truth_labels(work, data)
    else:
        data.positives = read_labels(Path(labels), data.detections)
    if not data.positives:
        raise InputError(f"{work}: no labelled pairs; the bag has too few objects seen by both sensors")
    # an explicit training run trains every epoch asked for: no cap of the match stage's max_steps
    settings = TrainSettings(epochs=epochs, max_steps=UNCAPPED_STEPS, device=device, seed=seed)
    console.quiet = quiet
    with progress_bars(not quiet) as progress:
        _, report = train_cfd(data, settings, out, progress("train"))
    validation = report["validation"]
    console.print(f"wrote {out}: " + ", ".join(f"{k} {v:.3f}" for k, v in validation.items()))
    if json_output:
        emit_json({"checkpoint": str(out), **report})


@app.command()
def coarse(
    work: WorkOption = Path("work"),
    threshold: Annotated[float | None, typer.Option(help="RANSAC inlier threshold, pixels.")] = None,
    block: Annotated[int | None, typer.Option(help="Block size of block-based sampling, pixels.")] = None,
    force: ForceOption = False,
    json_output: JsonOption = False,
    quiet: QuietOption = False,
) -> None:
    """Coarse homography from the matched pairs (RANSAC + block-based sampling)."""
    from calibrefine_cli.cli.options import build_config
    from calibrefine_cli.pipeline import run_coarse

    config = build_config(work, coarse={"ransac_threshold_px": threshold, "block_px": block})
    console.quiet = quiet
    result = run_coarse(work, config, force)
    stage_line(result)
    counts = result.manifest["counts"]
    console.print(
        f"coarse H: AED {counts['aed_px']:.2f} px, RMSE {counts['rmse_px']:.2f} px on {counts['inliers']} of {counts['pairs']} pairs"
    )
    if json_output:
        emit_json(result.manifest)


# the options of `calib refine`
RefineBagsOption = Annotated[
    list[Path] | None,
    typer.Argument(
        metavar="BAG",
        help="A bag: run every stage it needs (cached). Several bags or work dirs of one site: one joint H "
        "in --work. Omit to refine --work.",
    ),
]
RefineWorkOption = Annotated[
    Path | None,
    typer.Option("--work", "-w", help="Work directory (default with a bag: <bag>.calib beside it)."),
]
RefineTimeOffsetOption = Annotated[
    float | None, typer.Option(help="Seconds added to image stamps (camera clock correction; default 0).")
]
RefineModelOption = Annotated[
    Path | None,
    typer.Option(help="CFD checkpoint for this site, or `default` (skips label-free training)."),
]
RefineAttentionOption = Annotated[
    bool | None,
    typer.Option(
        "--attention/--no-attention",
        help="Run the attention refinement after Algorithm 1 (default: attention.enabled, off).",
    ),
]
RefineAttentionEveryOption = Annotated[
    int | None,
    typer.Option(
        help="Online schedule: retrain the attention model every K frames and at decalibration flags (0: once over the bag)."
    ),
]
RefineTokensOption = Annotated[
    int | None, typer.Option(help="Most image/LiDAR points per frame in the attention model.")
]


@app.command()
def refine(
    bags: RefineBagsOption = None,
    work: RefineWorkOption = None,
    interval: Annotated[int | None, typer.Option(help="Recalibrate every N frames.")] = None,
    gate: Annotated[float | None, typer.Option(help="Greedy-match gate, pixels.")] = None,
    time_offset: RefineTimeOffsetOption = None,
    max_dt: Annotated[float | None, typer.Option(help="Largest stamp gap for a sweep-image pair, s.")] = None,
    model: RefineModelOption = None,
    epochs: Annotated[int | None, typer.Option(help="CFD training epochs (label-free).")] = None,
    attention: RefineAttentionOption = None,
    attention_epochs: Annotated[int | None, typer.Option(help="Attention training epochs.")] = None,
    attention_every: RefineAttentionEveryOption = None,
    tokens: RefineTokensOption = None,
    device: Annotated[str | None, typer.Option(help="cpu, cuda or cuda:N for the learned stages.")] = None,
    force: ForceOption = False,
    json_output: JsonOption = False,
    quiet: QuietOption = False,
) -> None:
    """Iterative refinement (Algorithm 1), then optionally attention; given a bag, runs every stage it needs."""
    from rich.markup import escape

    from calibrefine_cli.cli.options import build_config
    from calibrefine_cli.errors import InputError
    from calibrefine_cli.pipeline import refine_targets, run_pipeline
    from calibrefine_cli.report.render import refine_summary

    bag, captures, work = refine_targets(list(bags or []), work)
    config = build_config(
        work,
        extract={"time_offset_s": time_offset, "max_dt_s": max_dt},
        match={"model": str(model) if model else None, "epochs": epochs, "device": device},
        refine={"interval_frames": interval, "gate_px": gate},
        attention={
            "enabled": attention,
            "device": device,
            "epochs": attention_epochs,
            "every_k_frames": attention_every,
            "tokens": tokens,
        },
    )
    if captures and config.attention.enabled:
        raise InputError("--attention calibrates one capture; run the joint calibration without it")
    console.quiet = quiet
    with progress_bars(not quiet) as progress:
        summary = run_pipeline(bag, work, config, force, progress, on_stage=stage_line, captures=captures)
    lines, warnings = refine_summary(summary)
    for line in lines:
        console.print(line, markup=False)
    for line in warnings:
        alerts.print(
            f"[yellow]{line.split(':', 1)[0]}:[/yellow]{escape(line.split(':', 1)[1])}", soft_wrap=True
        )
    if json_output:
        emit_json(summary)


# the options of `calib report`
ReportWorksOption = Annotated[
    list[Path] | None,
    typer.Argument(
        help="The work directory of a finished run (as --work); with --compare, the ones to compare."
    ),
]
ReportWorkOption = Annotated[
    Path | None, typer.Option("--work", "-w", help="Work directory of a finished run.")
]
ReportOutOption = Annotated[
    Path | None, typer.Option("--out", "-o", help="Report folder (default: <work>/report).")
]
ReportCompareOption = Annotated[
    bool,
    typer.Option(
        "--compare",
        help="One table across the given results: work dirs, metrics.json files, batch summaries (summary.json/.csv/.parquet) or batch folders.",
    ),
]
ReportBaselineOption = Annotated[
    Path | None,
    typer.Option(help="With --compare: a metrics.json, batch summary or work dir to print deltas against."),
]
ReportCsvPathOption = Annotated[
    Path | None,
    typer.Option("--csv", help="With --compare: write the table as CSV (full paths, unrounded)."),
]
ReportMaxRegressionOption = Annotated[
    float | None,
    typer.Option(
        help="With --baseline: exit 1 when a run's AED exceeds its baseline's by more than this, px."
    ),
]
ReportCameraInfoOption = Annotated[
    Path | None,
    typer.Option(
        help="ROS camera_info YAML with K, for the 6-DoF extrinsic (default: the bag's CameraInfo)."
    ),
]
ReportMinPairsOption = Annotated[
    int | None,
    typer.Option(help="CI gate: exit 1 when the chosen H matches fewer camera boxes (scored frames)."),
]
ReportMinCoverageOption = Annotated[
    float | None,
    typer.Option(
        help="CI gate: exit 1 when the chosen H's matches cover a smaller share of the image (0..1, cells 1/8 of its width)."
    ),
]
ReportParentFrameOption = Annotated[
    str | None,
    typer.Option(
        help="Parent frame of the exported transform (default: the bag's camera frame; with --inverse its LiDAR frame)."
    ),
]
ReportChildFrameOption = Annotated[
    str | None,
    typer.Option(
        help="Child frame of the exported transform (default: the bag's LiDAR frame; with --inverse its camera frame)."
    ),
]
ReportInverseOption = Annotated[
    bool,
    typer.Option(
        "--inverse",
        help="Export the camera as the child of the LiDAR (T_lidar_camera, as koide3's tool writes it).",
    ),
]
ReportMcapOption = Annotated[
    Path | None,
    typer.Option(
        help="Also write an MCAP that Foxglove opens as it is: images, projected LiDAR points, matched pairs, the TF."
    ),
]
ReportFiguresOption = Annotated[
    bool, typer.Option("--figures/--no-figures", help="Render the plots and overlays.")
]


@app.command()
def report(
    works: ReportWorksOption = None,
    work: ReportWorkOption = None,
    out: ReportOutOption = None,
    compare: ReportCompareOption = False,
    baseline: ReportBaselineOption = None,
    csv_path: ReportCsvPathOption = None,
    max_regression: ReportMaxRegressionOption = None,
    camera_info: ReportCameraInfoOption = None,
    max_aed: MaxAedOption = None,
    max_rmse: MaxRmseOption = None,
    min_confidence: MinConfidenceOption = None,
    min_pairs: ReportMinPairsOption = None,
    min_coverage: ReportMinCoverageOption = None,
    junit: JunitOption = None,
    figures: ReportFiguresOption = True,
    parent_frame: ReportParentFrameOption = None,
    child_frame: ReportChildFrameOption = None,
    inverse: ReportInverseOption = False,
    mcap: ReportMcapOption = None,
    force: ForceOption = False,
    json_output: JsonOption = False,
    quiet: QuietOption = False,
) -> None:
    """HTML report, metrics.json, Markdown summary, ROS exports and CI gates for finished runs."""
    from calibrefine_cli.cli.options import check_bounds, gate_bounds
    from calibrefine_cli.errors import InputError
    from calibrefine_cli.io.artifacts import atomic_open
    from calibrefine_cli.report.build import build_report
    from calibrefine_cli.report.compare import (
        compare_inputs,
        compare_table,
        compare_targets,
        regressions,
        write_compare,
    )
    from calibrefine_cli.report.exports import FrameOptions
    from calibrefine_cli.report.render import gate_dict, gate_failures, junit_xml

    check_bounds(
        *gate_bounds(max_aed, max_rmse, min_confidence),
        ("--min-pairs", min_pairs, 0.0, math.inf),
        ("--min-coverage", min_coverage, 0.0, 1.0),
        ("--max-regression", max_regression, 0.0, math.inf),
    )
    bounds = gate_dict(max_aed, max_rmse, min_confidence, min_pairs, min_coverage)
    console.quiet = quiet
    if compare:
        compared, runs = compare_inputs(compare_targets(works, work, baseline, max_regression), baseline)
        print_table(compare_table(compared))
        write_compare(compared, runs, csv_path, out, force)
        regressed = regressions(compared, max_regression) if max_regression is not None else []
        if regressed:
            raise QualityGateError("; ".join(regressed))
    else:
        if works and (len(works) > 1 or work is not None):
            raise InputError(
                "several work directories need --compare (calib report --compare DIR ...); report one run with "
                "calib report DIR"
            )
        work = work if work is not None else (works[0] if works else None)
        if work is None:
            raise InputError("give the run to report on: calib report DIR")
        target_out = out or WorkDir(work).report
        frames = FrameOptions.named(parent_frame, child_frame, inverse)
        runs = [build_report(work, target_out, camera_info, force, figures, frames, mcap)]
        console.print(
            f"report: {target_out / 'report.html'} (final {runs[0]['stage']}: AED {runs[0]['aed_px']:.2f} px, "
            f"RMSE {runs[0]['rmse_px']:.2f} px)"
        )
    if junit is not None:
        with atomic_open(junit, "w") as stream:
            stream.write(junit_xml(runs, bounds))
    if json_output:
        emit_json({"runs": runs, "compared": [run.to_dict() for run in compared]} if compare else runs[0])
    failures = [line for run in runs for line in gate_failures(run, bounds)]
    if failures:
        raise QualityGateError("; ".join(failures))


def main() -> None:
    """Console-script entry: one line and exit 2 for CalibError, exit 1 for a failed gate.

    Once the command is done and its output flushed, the process ends with os._exit: the interpreter's
    teardown of torch, OpenCV and scipy adds ~0.5 s and has nothing left to do (every artifact is
    written and renamed, the LiDAR worker and thread pools are closed). `--debug` exits normally.

    OpenMP threads sleep when idle instead of spinning (OMP_WAIT_POLICY=PASSIVE unless set): the same
    results, as fast on a quiet machine, and 1.6x faster beside one other busy process on 2 cores (a spinning
    thread steals the core its partner needs; benchmarks/batch.py, docs/batch.md). Set before torch loads; the
    LiDAR worker and batch workers inherit it."""
    import os

    os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
    try:
        _dispatch()
    except SystemExit as exit_request:
        code = exit_request.code
        if code is None or isinstance(code, int):
            _quick_exit(code or 0)
        raise
    _quick_exit(0)


def _quick_exit(code: int) -> None:
    import contextlib
    import os

    if "--debug" in sys.argv[1:]:
        sys.exit(code)
    for stream in (sys.stdout, sys.stderr):
        with contextlib.suppress(BrokenPipeError, ValueError):  # a reader that went away, a closed stream
            stream.flush()
    os._exit(code)


from calibrefine_cli.cli.batch import batch  # noqa: E402  (registered here, written in its own module)
from calibrefine_cli.cli.options import show_config_defaults  # noqa: E402

app.command("batch")(batch)


def _dispatch() -> None:
    import importlib

    try:  # Typer >= 0.16 vendors click as typer._click; older ones use click itself
        exceptions = importlib.import_module("typer._click.exceptions")
    except ImportError:  # pragma: no cover - depends on the installed Typer
        exceptions = importlib.import_module("click.exceptions")
    ClickException = exceptions.ClickException

    from rich.markup import escape

    debug = "--debug" in sys.argv[1:]
    try:
        # with standalone_mode=False Typer returns an exit code instead of exiting: Ctrl-C becomes a
        # returned 130 (not a KeyboardInterrupt), typer.Exit(n) a returned n
        returned = show_config_defaults(typer.main.get_command(app))(standalone_mode=False)
        if returned == 130:
            raise KeyboardInterrupt
        if isinstance(returned, int) and not isinstance(returned, bool) and returned != 0:
            sys.exit(returned)
    except QualityGateError as error:
        alerts.print(f"[red]gate failed:[/red] {escape(str(error))}", soft_wrap=True)
        sys.exit(1)
    except CalibError as error:
        if debug:
            raise
        alerts.print(f"[red]error:[/red] {escape(str(error))}", soft_wrap=True)
        sys.exit(error.exit_code)
    except typer.Exit as exit_request:
        sys.exit(exit_request.exit_code)
    except typer.Abort:
        alerts.print("[red]aborted[/red]")
        sys.exit(130)
    except ClickException as error:
        error.show(file=sys.stderr)
        sys.exit(2)
    except KeyboardInterrupt:
        alerts.print("[red]interrupted[/red]; rerun the same command to resume (finished stages are cached)")
        sys.exit(130)
    except OSError as error:  # the machine, not the tool: a full disk, a permission, a path under a file
        if debug:
            raise
        alerts.print(f"[red]error:[/red] {escape(os_error_line(error))}", soft_wrap=True)
        sys.exit(2)
    except Exception as error:
        if debug:
            raise
        text = escape(" ".join(str(error).split())[:300])
        alerts.print(
            f"[red]internal error:[/red] {type(error).__name__}: {text} (a bug in calib: rerun with --debug "
            "and report the traceback)",
            soft_wrap=True,
        )
        sys.exit(3)


def os_error_line(error: OSError) -> str:
    """One line for an operating-system error: the file, what went wrong, what to do."""
    import errno

    advice = {
        errno.ENOSPC: "the disk is full: free space or choose another --work",
        errno.EDQUOT: "the disk quota is used up: free space or choose another --work",
        errno.EACCES: "no permission: choose a writable path or fix its permissions",
        errno.EPERM: "not permitted: choose a writable path or fix its permissions",
        errno.EROFS: "a read-only file system: choose a writable path",
        errno.ENOTDIR: "a part of the path is a file, not a directory: choose another path",
        errno.EISDIR: "it is a directory, not a file: choose a file path",
        errno.ENOENT: "no such file or directory: check the path",
    }.get(error.errno or 0, "check the path and the disk")
    where = f"{error.filename}: " if error.filename else ""
    return f"{where}{error.strerror or error} ({advice})"


if __name__ == "__main__":
    main()
