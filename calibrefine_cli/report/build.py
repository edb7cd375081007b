"""Build a work directory's report folder: report.html, summary.md, metrics.json and the exports."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from calibrefine_cli.errors import ArtifactError
from calibrefine_cli.io.artifacts import atomic_open, holds_work_lock, read_json, write_json
from calibrefine_cli.report.collect import STAGE_NAMES, collect, stage_matrices, stage_pairs
from calibrefine_cli.report.exports import FrameOptions
from calibrefine_cli.report.transforms import FrameTransform

MARKER = ".calibrefine-report"


def check_out_dir(out: Path, force: bool, figures: bool = True) -> None:
    """A folder that holds anything but an earlier report is only written into with --force; nor is a report
    with figures replaced by one without (figures False)."""
    if out.exists() and any(out.iterdir()) and not (out / MARKER).exists() and not force:
        raise ArtifactError(
            f"{out}: exists and is not a calibrefine report folder; choose another --out or pass --force"
        )
    html = out / "report.html"
    if not figures and not force and html.is_file() and "data:image/png" in html.read_text(errors="replace"):
        raise ArtifactError(
            f"{html}: holds a report with figures, which --no-figures would replace with one without; "
            "choose another --out, or pass --force to replace it"
        )


def figures_for(
    work: Path, metrics: dict[str, Any], projection: tuple[np.ndarray, np.ndarray] | None = None
) -> dict[str, bytes]:
    """The report's figures (PNG); projection: (K, T_camera_lidar) for the whole-cloud overlay, when known."""
    from calibrefine_cli.geometry.homography import reprojection_errors
    from calibrefine_cli.report import plots

    H = np.asarray(metrics["H_pixel_from_lidar_ground"], float)
    figures: dict[str, bytes] = {}
    for index, frame in enumerate(plots.overlay_frames(work)):
        figures[f"overlay_{index}"] = plots.overlay(work, frame, H)
    if projection is not None:
        figures["cloud_overlay"] = plots.cloud_overlay(work, plots.overlay_frames(work)[0], *projection, H)
    figures["trajectories"] = plots.trajectories(work, H)
    for name, figure in (
        ("error_timeline", plots.error_timeline(work)),
        ("birds_eye", plots.birds_eye(work)),
    ):
        if figure is not None:
            figures[name] = figure
    matrices = stage_matrices(work)
    _, xy, uv = stage_pairs(work)
    figures["errors_common"] = plots.error_histograms(
        {STAGE_NAMES[s]: reprojection_errors(M, xy, uv) for s, M in matrices.items()},
        "error distribution on the common pairs (the iterative stage's matches)",
    )
    truth_pairs = _truth_pairs(work)
    if truth_pairs is not None:
        _, txy, tuv = truth_pairs
        figures["errors_truth"] = plots.error_histograms(
            {STAGE_NAMES[s]: reprojection_errors(M, txy, tuv) for s, M in matrices.items()},
            "error distribution on the true object-center pairs",
        )
    evolution = plots.evolution(work)
    if evolution is not None:
        figures["evolution"] = evolution
    refine_params = metrics.get("configuration", {}).get("refine") or {}
    monitor = plots.monitor_timeline(
        work,
        metrics.get("decalibration_flags") or [],
        float(refine_params.get("monitor_min_shift_px", 7.5)) * metrics["image_width"] / 1920.0,
    )
    if monitor is not None:
        figures["monitor"] = monitor
    if metrics.get("timings"):
        figures["timing"] = plots.timing_bars(metrics["timings"])
    return figures


def _truth_pairs(work: Path) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
    from calibrefine_cli.errors import InputError
    from calibrefine_cli.truth.evaluate import locate_truth, truth_pairs

    try:
        truth_path, objects_path = locate_truth(work)
    except InputError:
        return None
    bump = read_json(truth_path).get("bump")
    frames, xy, uv = truth_pairs(work, objects_path, int(bump["frame"]) if bump else 0)
    return (frames, xy, uv) if len(xy) else None


@holds_work_lock
def build_report(
    work: Path,
    out: Path,
    camera_info: Path | None = None,
    force: bool = False,
    figures: bool = True,
    frames: FrameOptions | None = None,
    mcap: Path | None = None,
) -> dict[str, Any]:
    """Write the report folder; returns the metrics document (also written as metrics.json). frames: the names
    and direction of the exported transform; mcap: also write the Foxglove MCAP there (`report/foxglove.py`)."""
    from calibrefine_cli.report.exports import (
        EXTRINSIC_FILES,
        extrinsic_for_work,
        frames_of,
        ros1_bag,
        write_extrinsic,
        write_homography,
    )
    from calibrefine_cli.report.render import render_html, render_markdown

    metrics = collect(work)
    check_out_dir(out, force, figures)
    out.mkdir(parents=True, exist_ok=True)
    (out / MARKER).touch()
    final_dir = {"Attention": "attention", "Iterative": "refine", "Coarse": "coarse"}[metrics["stage"]]
    document = read_json(work / final_dir / "calibration.json")
    files = [p.name for p in write_homography(out, document)]
    exports: dict[str, Any] = {}
    H = np.asarray(metrics["H_pixel_from_lidar_ground"], float)
    found = extrinsic_for_work(work, H, camera_info)
    transform = None
    if found is not None:
        extrinsic, camera = found
        options = frames or FrameOptions()
        names = frames_of(work, options)
        exports["extrinsic"] = write_extrinsic(out, extrinsic, camera, names, options.inverse, ros1_bag(work))
        transform = FrameTransform.between(extrinsic.T_camera_lidar, *names, inverse=options.inverse)
        metrics["extrinsic"] = {
            k: exports["extrinsic"][k]
            for k in ("T_camera_lidar", "translation_xyz_m", "quaternion_xyzw", "parent_frame", "child_frame")
        }
        files += EXTRINSIC_FILES
    files += ["metrics.json", "summary.md", "report.html"]
    exports["files"] = files
    projection = (found[1].K, found[0].T_camera_lidar) if found is not None else None
    rendered = figures_for(work, metrics, projection) if figures else {}
    if "overlay_0" in rendered:
        with atomic_open(out / "overlay.png") as stream:
            stream.write(rendered["overlay_0"])
        exports["files"].append("overlay.png")
    if mcap is not None:
        from calibrefine_cli.report.foxglove import write_foxglove_mcap

        K = found[1].K if found is not None else None
        T = found[0].T_camera_lidar if found is not None else None
        metrics["mcap"] = {"path": str(mcap), "messages": write_foxglove_mcap(mcap, work, H, K, T, transform)}
    write_json(out / "metrics.json", metrics)
    with atomic_open(out / "summary.md", "w") as stream:
        stream.write(render_markdown(metrics, exports))
    with atomic_open(out / "report.html", "w") as stream:
        stream.write(render_html(metrics, rendered, exports))
    return metrics
