"""Report figures as PNG bytes (matplotlib, Agg backend): overlays, trajectories, errors, evolution, monitor."""

from __future__ import annotations

import io
from pathlib import Path
from typing import Any

import numpy as np

from calibrefine_cli.io.artifacts import read_table
from calibrefine_cli.io.workdir import WorkDir
from calibrefine_cli.report.render import reconverged

STAGE_COLORS = {"Coarse": "#d62728", "Iterative": "#1f77b4", "Attention": "#2ca02c"}


def _figure(width: float, height: float) -> tuple[Any, Any]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    figure, axes = plt.subplots(figsize=(width, height), dpi=110)
    return figure, axes


def _png(figure: Any) -> bytes:
    import matplotlib.pyplot as plt

    buffer = io.BytesIO()
    figure.savefig(buffer, format="png", bbox_inches="tight")
    plt.close(figure)
    return buffer.getvalue()


def overlay_frames(work: Path, count: int = 3) -> list[int]:
    """One frame from each of `count` equal parts of the bag: the one with the most iterative-stage pairs."""
    pairs = WorkDir(work).refined_pairs
    frames = read_table(pairs)["frame"] if pairs.exists() else np.zeros(0, np.int64)
    if len(frames) == 0:
        return [0]
    total = int(frames.max()) + 1
    chosen = []
    for part in range(count):
        low, high = part * total // count, (part + 1) * total // count
        inside = frames[(frames >= low) & (frames < high)]
        if len(inside):
            values, counts = np.unique(inside, return_counts=True)
            chosen.append(int(values[np.argmax(counts)]))
    return chosen


def overlay(work: Path, frame: int, H: np.ndarray, max_range_m: float = 80.0) -> bytes:
    """Sample image with the LiDAR points projected by H (colored by range), camera centers (circles)
    and projected LiDAR centers (crosses)."""
    from calibrefine_cli.geometry.homography import project_in_front
    from calibrefine_cli.io.detections import load_detections
    from calibrefine_cli.io.extract import FrameStore

    store = FrameStore(WorkDir(work).extract)
    image = store.image(frame)[:, :, ::-1]
    height, width = image.shape[:2]
    cloud = store.cloud(frame)
    points = cloud[np.hypot(cloud[:, 0], cloud[:, 1]) < max_range_m]
    if len(points) > 60000:
        points = points[:: len(points) // 60000 + 1]
    projected = project_in_front(H, points[:, :2].astype(float))
    inside = (
        np.isfinite(projected[:, 0])
        & (projected[:, 0] >= 0)
        & (projected[:, 0] < width)
        & (projected[:, 1] >= 0)
        & (projected[:, 1] < height)
    )
    det = load_detections(work)
    figure, axes = _figure(9.0, 9.0 * height / width + 0.4)
    axes.imshow(image)
    ranges = np.linalg.norm(points[inside, :3], axis=1)
    scatter = axes.scatter(
        projected[inside, 0],
        projected[inside, 1],
        c=ranges,
        s=1.2,
        cmap="turbo",
        vmin=0,
        vmax=min(max_range_m, 60.0),
        linewidths=0,
    )
    uv = det.camera_uv[det.camera_rows[frame]]
    centers = project_in_front(H, det.lidar_xy[det.lidar_rows[frame]])
    axes.scatter(
        uv[:, 0],
        uv[:, 1],
        s=70,
        facecolors="none",
        edgecolors="#00ff66",
        linewidths=1.6,
        label="camera box centers",
    )
    axes.scatter(
        centers[:, 0],
        centers[:, 1],
        s=60,
        marker="x",
        c="#ff2d2d",
        linewidths=1.8,
        label="projected LiDAR centers",
    )
    axes.set_xlim(0, width)
    axes.set_ylim(height, 0)
    axes.set_axis_off()
    axes.set_title(f"frame {frame}: LiDAR points projected with the final H (color = range)", fontsize=10)
    axes.legend(loc="lower right", fontsize=8, framealpha=0.8)
    colorbar = figure.colorbar(scatter, ax=axes, fraction=0.025, pad=0.01)
    colorbar.set_label("range, m", fontsize=8)
    return _png(figure)


def trajectories(work: Path, H: np.ndarray) -> bytes:
    """Accumulated camera centers and projected LiDAR centers of every frame over the first image."""
    from calibrefine_cli.geometry.homography import project_in_front
    from calibrefine_cli.io.detections import load_detections
    from calibrefine_cli.io.extract import FrameStore

    store = FrameStore(WorkDir(work).extract)
    image = store.image(0)[:, :, ::-1]
    height, width = image.shape[:2]
    det = load_detections(work)
    projected = project_in_front(H, det.lidar_xy) if len(det.lidar_xy) else np.zeros((0, 2))
    figure, axes = _figure(9.0, 9.0 * height / width + 0.4)
    axes.imshow(image, alpha=0.55)
    axes.scatter(
        det.camera_uv[:, 0],
        det.camera_uv[:, 1],
        s=3,
        c="#00c853",
        label="camera centers, all frames",
        linewidths=0,
    )
    axes.scatter(
        projected[:, 0],
        projected[:, 1],
        s=3,
        c="#ff1744",
        label="projected LiDAR centers, all frames",
        linewidths=0,
    )
    axes.set_xlim(0, width)
    axes.set_ylim(height, 0)
    axes.set_axis_off()
    axes.set_title("trajectory image: where the tracks overlap, the calibration agrees", fontsize=10)
    axes.legend(loc="lower right", fontsize=8, framealpha=0.8, markerscale=4)
    return _png(figure)


def error_histograms(errors: dict[str, np.ndarray], title: str) -> bytes:
    """Per-stage error distributions as cumulative curves (fraction of pairs within an error), same axes."""
    figure, axes = _figure(7.0, 3.2)
    finite = [e[np.isfinite(e)] for e in errors.values()]
    top = max([float(np.percentile(e, 98)) for e in finite if len(e)] + [1.0])
    for (name, _), kept in zip(errors.items(), finite, strict=True):
        if not len(kept):
            continue
        ordered = np.sort(kept)
        axes.step(
            ordered,
            np.arange(1, len(ordered) + 1) / len(ordered),
            where="post",
            linewidth=1.8,
            color=STAGE_COLORS.get(name),
            label=f"{name}: AED {kept.mean():.2f} px, median {np.median(kept):.2f} px",
        )
    axes.set_xlim(0, top)
    axes.set_ylim(0, 1.01)
    axes.set_xlabel("reprojection error, px")
    axes.set_ylabel("fraction of pairs within")
    axes.set_title(title, fontsize=10)
    axes.legend(fontsize=8, loc="lower right")
    axes.grid(alpha=0.3)
    return _png(figure)


def evolution(work: Path) -> bytes | None:
    """New vs best error per recalibration interval (paper Tables II-III), updates shaded."""
    path = WorkDir(work).evolution
    if not path.exists():
        return None
    table = read_table(path)
    if len(table["interval_end"]) == 0 or not np.isfinite(table["score_new_px"]).any():
        return None
    figure, axes = _figure(7.0, 3.0)
    ends = table["interval_end"].astype(int)
    for index, end in enumerate(ends):
        if bool(table["updated"][index]):
            axes.axvspan(int(table["interval_start"][index]), end, color="#2ca02c", alpha=0.12, linewidth=0)
    axes.plot(
        ends,
        table["score_new_px"],
        "o-",
        color="#ff7f0e",
        markersize=10,
        markerfacecolor="none",
        markeredgewidth=2,
        label="new H (fair score)",
    )
    axes.plot(
        ends,
        table["score_best_px"],
        "s-",
        color="#1f77b4",
        markersize=5,
        label="best H before the interval (fair score)",
    )
    axes.set_xlabel("frame (end of interval); shaded: the new matrix was kept")
    axes.set_ylabel("truncated mean error, px")
    top = float(np.nanmax(np.concatenate([table["score_new_px"], table["score_best_px"]])))
    axes.set_ylim(0, top * 1.15 if np.isfinite(top) else 1.0)
    axes.set_title("iterative refinement: evolution per interval", fontsize=10)
    axes.legend(fontsize=8)
    axes.grid(alpha=0.3)
    return _png(figure)


def monitor_timeline(work: Path, flags: list[dict[str, int]], threshold_px: float) -> bytes | None:
    """Residual shift of the decalibration monitor over frames, with flag and re-convergence marks."""
    path = WorkDir(work).monitor
    if not path.exists() or not flags:
        return None
    table = read_table(path)
    figure, axes = _figure(7.0, 3.0)
    axes.plot(table["frame"], table["shift_px"], color="#444", linewidth=1.2, label="window residual shift")
    axes.axhline(threshold_px, color="#999", linestyle=":", label=f"min shift {threshold_px:.1f} px")
    for flag in flags:
        axes.axvline(
            flag["flagged_frame"], color="#d62728", linewidth=1.5, label=f"flagged at {flag['flagged_frame']}"
        )
        if reconverged(flag):
            axes.axvline(
                flag["reconverged_frame"],
                color="#2ca02c",
                linewidth=1.5,
                label=f"re-converged at {flag['reconverged_frame']}",
            )
    axes.set_xlabel("frame")
    axes.set_ylabel("shift, px")
    axes.set_title("decalibration monitor", fontsize=10)
    axes.legend(fontsize=8)
    axes.grid(alpha=0.3)
    return _png(figure)


def timing_bars(timings: dict[str, dict[str, float]]) -> bytes:
    """Per-stage ms per frame (Table VIII analog)."""
    figure, axes = _figure(7.0, 2.6)
    names = list(timings)
    values = [timings[n]["ms_per_frame"] for n in names]
    axes.barh(names, values, color="#4c72b0")
    for index, value in enumerate(values):
        axes.text(value, index, f" {value:.1f}", va="center", fontsize=8)
    axes.invert_yaxis()
    axes.set_xlabel("ms per frame (stage wall time / frames, this machine)")
    axes.set_title("timing profile", fontsize=10)
    axes.grid(alpha=0.3, axis="x")
    return _png(figure)


def cloud_overlay(work: Path, frame: int, K: np.ndarray, T_camera_lidar: np.ndarray, H: np.ndarray) -> bytes:
    """The whole cloud projected through K and T_camera_lidar (every point in front of the camera, colored by
    range), beside what the ground-plane H maps: points near the ground only."""
    from calibrefine_cli.io.artifacts import read_json
    from calibrefine_cli.io.extract import FrameStore
    from calibrefine_cli.report.foxglove import projected_cloud

    store = FrameStore(WorkDir(work).extract)
    image = store.image(frame)[:, :, ::-1]
    height, width = image.shape[:2]
    ground_doc = read_json(WorkDir(work).ground)
    ground = (float(ground_doc["a"]), float(ground_doc["b"]), float(ground_doc["c"]))
    cloud = store.cloud(frame)
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    figure, axes = plt.subplots(1, 2, figsize=(14.0, 7.0 * height / width + 0.6), dpi=110)
    for side, (title, projection) in zip(
        axes,
        (
            ("every point through K and T_camera_lidar", (K, T_camera_lidar)),
            ("ground points (within 0.3 m) through H", (None, None)),
        ),
        strict=True,
    ):
        pixels, ranges = projected_cloud(cloud, (width, height), H, ground, *projection)
        side.imshow(image)
        side.scatter(
            pixels[:, 0], pixels[:, 1], c=ranges, s=4.0, cmap="turbo_r", vmin=0, vmax=80, linewidths=0
        )
        side.set_title(f"frame {frame}: {title}", fontsize=9)
        side.set_axis_off()
    return _png(figure)


def error_timeline(work: Path) -> bytes | None:
    """Per frame: the median and 90th percentile error (px) of the refine stage's accumulated pairs under its H
    (refine/pairs.parquet), and how many there are."""
    path = WorkDir(work).refined_pairs
    if not path.exists():
        return None
    pairs = read_table(path)
    frames, errors = np.asarray(pairs["frame"]), np.asarray(pairs["error_px"], float)
    if len(frames) == 0:
        return None
    unique = np.unique(frames)
    median = np.array([np.median(errors[frames == f]) for f in unique])
    high = np.array([np.percentile(errors[frames == f], 90) for f in unique])
    count = np.array([np.sum(frames == f) for f in unique])
    figure, axes = _figure(9.0, 3.2)
    axes.plot(unique, median, color="#1f77b4", lw=1.2, label="median")
    axes.plot(unique, high, color="#ff7f0e", lw=0.9, label="90th percentile")
    axes.set_xlabel("frame")
    axes.set_ylabel("error under the iterative H, px")
    twin = axes.twinx()
    twin.bar(unique, count, color="#999999", alpha=0.25, width=1.0)
    twin.set_ylabel("pairs")
    axes.legend(loc="upper left", fontsize=8)
    axes.set_title("per-frame error of the iterative H on its accumulated pairs", fontsize=9)
    return _png(figure)


def birds_eye(work: Path) -> bytes | None:
    """The refine stage's pairs: their LiDAR centers on the ground (x forward, y left, m), colored by their error
    under the iterative H."""
    from calibrefine_cli.io.detections import load_detections

    path = WorkDir(work).refined_pairs
    if not path.exists():
        return None
    pairs = read_table(path)
    if len(pairs["frame"]) == 0:
        return None
    det = load_detections(work)
    xy = det.lidar_xy[np.asarray(pairs["lidar_row"], np.int64)]
    errors = np.asarray(pairs["error_px"], float)
    figure, axes = _figure(6.5, 6.5)
    scatter = axes.scatter(
        -xy[:, 1], xy[:, 0], c=errors, s=6, cmap="viridis", vmin=0, vmax=float(np.percentile(errors, 95))
    )
    axes.scatter([0], [0], marker="^", color="black", s=40, label="LiDAR")
    axes.set_aspect("equal")
    axes.set_xlabel("right of the LiDAR, m (-y)")
    axes.set_ylabel("ahead of the LiDAR, m (x)")
    axes.legend(loc="lower right", fontsize=8)
    figure.colorbar(scatter, ax=axes, label="error under the iterative H, px", shrink=0.8)
    axes.set_title("bird's-eye view of the matched pairs", fontsize=9)
    return _png(figure)
