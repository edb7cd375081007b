"""ROS-ready exports: the homography (YAML, JSON, NPY) and, with intrinsics, the 6-DoF extrinsic."""

from __future__ import annotations

import contextlib
import io
import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from calibrefine_cli.errors import ArtifactError, InputError
from calibrefine_cli.io.artifacts import atomic_open, json_text, read_json, write_json
from calibrefine_cli.io.workdir import WorkDir, bag_path_of
from calibrefine_cli.report.extrinsic import (
    Extrinsic,
    camera_info_from_yaml,
    extrinsic_from_homography,
    extrinsic_from_pnp,
    pose_difference,
)
from calibrefine_cli.report.photometric import FISHEYE_MODELS
from calibrefine_cli.report.transforms import FrameTransform, camera_info_yaml

PNP_THRESHOLD_PX = 16.0  # pixels at 1920 px width: RANSAC PnP inlier threshold
# an extrinsic less certain than this (90th percentile over frame resamples) carries a warning in every export
UNCERTAIN_M, UNCERTAIN_DEG = 0.2, 1.0
# the ground-texture refinement: frames of the last segment it pools; the misalignment (image pixels, RMS) it
# cannot rule out, whose pose ambiguity is the floor of its uncertainty (on the bags it was chosen on, the errors
# were 0.3-1.3 times the pose ambiguity of 1 px); how far from its start (PnP) a refinement may move and still be used
TEXTURE_FRAMES, TEXTURE_SHIFT_PX = 24, 1.5
MAX_TEXTURE_MOVE_M, MAX_TEXTURE_MOVE_DEG = 1.5, 5.0

CONVENTIONS = (
    "T_camera_lidar maps points from the LiDAR frame into the camera optical frame: p_camera = R p_lidar + t [m]. "
    "Camera optical frame per REP 103: x right, y down, z forward. LiDAR frame: the bag's cloud frame (REP 103: x forward, y left, z up). "
    "Quaternion order (x, y, z, w); roll, pitch, yaw about the fixed x, y, z axes."
)


def direction(inverse: bool) -> str:
    """What the exported TF is, in words."""
    if inverse:
        return "The TF is T_lidar_camera = inverse(T_camera_lidar): the pose of the camera frame (child) in the LiDAR frame (parent)."
    return (
        "The TF is T_camera_lidar: the pose of the LiDAR frame (child) in the camera optical frame (parent)."
    )


def write_homography(out: Path, document: dict[str, Any]) -> list[Path]:
    """H as JSON, YAML and NPY; returns the paths."""
    import yaml

    H = np.asarray(document["H_pixel_from_lidar_ground"], float)
    payload = {
        "H_pixel_from_lidar_ground": H.tolist(),
        "direction": document["direction"],
        "source_frame": document.get("source_frame"),
        "target_frame": document.get("target_frame"),
        "image_width": document["image_width"],
        "image_height": document["image_height"],
        "stage": document["stage"],
    }
    write_json(out / "homography.json", payload)
    with atomic_open(out / "homography.yaml", "w") as stream:
        stream.write(f"# {document['direction']}\n")
        yaml.safe_dump(payload, stream, sort_keys=False, default_flow_style=None)
    buffer = io.BytesIO()
    np.save(buffer, H)
    with atomic_open(out / "H_pixel_from_lidar_ground.npy") as stream:
        stream.write(buffer.getvalue())
    return [out / "homography.json", out / "homography.yaml", out / "H_pixel_from_lidar_ground.npy"]


@dataclass(frozen=True)
class Intrinsics:
    """The camera model the exports use, and where it came from."""

    K: np.ndarray  # (3, 3)
    D: np.ndarray  # (k,) distortion coefficients
    distortion_model: str
    width: int
    height: int
    source: str


@dataclass(frozen=True)
class FrameOptions:
    """Names and direction of the exported transform (`calib report --parent-frame/--child-frame/--inverse`)."""

    camera_frame: str | None = None  # None: the bag's CameraInfo frame id, else camera_optical_frame
    lidar_frame: str | None = None  # None: the bag's cloud frame id, else lidar
    inverse: bool = False  # publish the camera in the LiDAR frame (T_lidar_camera) instead

    @classmethod
    def named(cls, parent: str | None, child: str | None, inverse: bool) -> FrameOptions:
        """From the published transform's parent and child names (the LiDAR is the parent when inverted)."""
        return cls(child, parent, True) if inverse else cls(parent, child, False)


def intrinsics(work: Path, camera_info: Path | None) -> Intrinsics | None:
    """The camera model: --camera-info YAML first, else the bag's CameraInfo topic, else None."""
    import yaml

    if camera_info is not None:
        if not camera_info.is_file():
            raise InputError(f"{camera_info}: no such camera_info file; give a ROS camera_info YAML")
        text = camera_info.read_text()
        K, D, width, height = camera_info_from_yaml(text)
        model = str((yaml.safe_load(text) or {}).get("distortion_model") or "plumb_bob")
        return Intrinsics(K, D, model, width, height, str(camera_info))
    stored = WorkDir(work).camera_info
    if stored.exists():
        info = read_json(stored)
        K = np.asarray(info["K"], float)
        if np.any(K):
            D = np.asarray(info.get("D", []), float)
            model = str(info.get("distortion_model") or "plumb_bob")
            width, height = int(info.get("width", 0)), int(info.get("height", 0))
            return Intrinsics(K, D, model, width, height, "the bag's CameraInfo topic")
    return None


def frames_of(work: Path, options: FrameOptions | None = None) -> tuple[str, str]:
    """(camera frame id, LiDAR frame id): the options', else as recorded in the bag, with REP 103 defaults."""
    options = options or FrameOptions()
    camera, lidar = "camera_optical_frame", "lidar"
    stored = WorkDir(work).camera_info
    if stored.exists():
        camera = read_json(stored).get("frame_id") or camera
    manifest = WorkDir(work).manifest("extract")
    if manifest.exists():
        lidar = read_json(manifest).get("counts", {}).get("cloud_frame_id") or lidar
    return options.camera_frame or camera, options.lidar_frame or lidar


def uncertainty_warning(extrinsic: Extrinsic) -> str | None:
    """A warning sentence for an extrinsic more uncertain than UNCERTAIN_M or UNCERTAIN_DEG, or without an
    uncertainty (the homography decomposition), else None."""
    if extrinsic.uncertainty_m is None or extrinsic.uncertainty_deg is None:
        return (
            "WARNING: this extrinsic comes from the homography decomposition and has no measured uncertainty; on "
            "simulated bags it was 0.4-1.1 m and 0.5-1.8 deg off. Check it before use."
        )
    if extrinsic.uncertainty_m > UNCERTAIN_M or extrinsic.uncertainty_deg > UNCERTAIN_DEG:
        return (
            f"WARNING: this extrinsic is uncertain by {extrinsic.uncertainty_m:.2f} m and "
            f"{extrinsic.uncertainty_deg:.2f} deg (the 90th percentile over frame resamples, and at least what "
            "a pixel of misalignment cannot tell apart); check it before use."
        )
    return None


def ros1_bag(work: Path) -> bool:
    """Whether the work dir's bag is a ROS 1 .bag (its exports then lead with the ROS 1 forms)."""
    bag = bag_path_of(work)
    return bag is not None and bag.suffix == ".bag"


def write_extrinsic(
    out: Path,
    extrinsic: Extrinsic,
    camera: Intrinsics,
    frames: tuple[str, str],
    inverse: bool = False,
    ros1: bool = False,
) -> dict[str, Any]:
    """extrinsic.json/.yaml and what ROS and Autoware users paste (module `report/transforms.py`): the
    static_transform_publisher lines of ROS 1 and ROS 2 (static_transform_publisher.sh is the bag's), their launch
    files, a URDF joint, an Autoware sensor_kit_calibration.yaml entry and camera_info.yaml; returns the JSON
    document. frames: (camera frame, LiDAR frame); inverse: the camera is the child of the LiDAR."""
    import yaml

    camera_frame, lidar_frame = frames
    transform = FrameTransform.between(extrinsic.T_camera_lidar, camera_frame, lidar_frame, inverse)
    x, y, z = transform.xyz
    document = {
        "T_camera_lidar": extrinsic.T_camera_lidar.tolist(),
        "T_lidar_camera": np.linalg.inv(extrinsic.T_camera_lidar).tolist(),
        "published": "T_lidar_camera (the camera in the LiDAR frame)" if inverse else "T_camera_lidar",
        "translation_xyz_m": [x, y, z],
        "quaternion_xyzw": list(transform.quaternion_xyzw),
        "rpy_rad": list(transform.rpy),
        "parent_frame": transform.parent,
        "child_frame": transform.child,
        "conventions": " ".join(
            filter(None, [uncertainty_warning(extrinsic), CONVENTIONS, direction(inverse)])
        ),
        "intrinsics_from": camera.source,
        "residual": extrinsic.residual,
        "method": extrinsic.method,
        "uncertainty": {"translation_m": extrinsic.uncertainty_m, "rotation_deg": extrinsic.uncertainty_deg},
        "texture_correlation": extrinsic.texture_correlation,
        "warning": uncertainty_warning(extrinsic),
        "static_transform_publisher": transform.ros1_command() if ros1 else transform.ros2_command(),
        "static_transform_publisher_ros1": transform.ros1_command(),
        "static_transform_publisher_ros2": transform.ros2_command(),
        "urdf_joint": transform.urdf_joint(),
    }
    write_json(out / "extrinsic.json", document)
    with atomic_open(out / "extrinsic.yaml", "w") as stream:
        stream.write(f"# {document['conventions']}\n")
        yaml.safe_dump(json.loads(json_text(document)), stream, sort_keys=False, default_flow_style=None)
    for name, line in (
        ("static_transform_publisher.sh", document["static_transform_publisher"]),
        ("static_transform_publisher_ros1.sh", transform.ros1_command()),
        ("static_transform_publisher_ros2.sh", transform.ros2_command()),
    ):
        with atomic_open(out / name, "w", executable=True) as stream:
            stream.write(f"#!/bin/sh\n# {document['conventions']}\n{line}\n")
    for name, text in (
        ("calibration.launch.xml", transform.ros2_launch()),
        ("calibration.launch", transform.ros1_launch()),
        ("urdf_joint.xml", transform.urdf_joint()),
    ):
        with atomic_open(out / name, "w") as stream:
            stream.write(f"<!-- {document['conventions']} -->\n{text}")
    with atomic_open(out / "sensor_kit_calibration.yaml", "w") as stream:
        stream.write(
            "# an entry for Autoware's sensor_kit_calibration.yaml (x, y, z in m; roll, pitch, yaw in rad)\n"
        )
        yaml.safe_dump(transform.autoware_entry(), stream, sort_keys=False)
    with atomic_open(out / "camera_info.yaml", "w") as stream:
        info = camera_info_yaml(
            camera.K, camera.D, camera.distortion_model, camera.width, camera.height, camera_frame
        )
        yaml.safe_dump(info, stream, sort_keys=False, default_flow_style=None)
    return document


EXTRINSIC_FILES = [
    "extrinsic.json",
    "extrinsic.yaml",
    "static_transform_publisher.sh",
    "static_transform_publisher_ros1.sh",
    "static_transform_publisher_ros2.sh",
    "calibration.launch.xml",
    "calibration.launch",
    "urdf_joint.xml",
    "sensor_kit_calibration.yaml",
    "camera_info.yaml",
]


def extrinsic_for_work(
    work: Path, H: np.ndarray, camera_info: Path | None
) -> tuple[Extrinsic, Intrinsics] | None:
    """The extrinsic when intrinsics are known (else None), with the camera model: PnP on the refine stage's
    pairs (`extrinsic_from_pnp`, with a bootstrap uncertainty), else the decomposition of H; then refined on the
    ground texture (`report/photometric.py`) when the clouds carry intensity and the texture settles it."""
    known = intrinsics(work, camera_info)
    if known is None:
        return None
    key = _extrinsic_key(work, H, known)
    cached = _cached_extrinsic(work, key)
    if cached is not None:
        return cached, known
    start = pnp_for_work(work, known) or decomposition_for_work(work, H, known)
    found = refined_on_texture(work, start, known) or start
    with contextlib.suppress(OSError):  # a work dir the user may not write to: no cache, same result
        write_json(WorkDir(work).extrinsic_cache, {"key": key, "extrinsic": vars(found)})
    return found, known


def _extrinsic_key(work: Path, H: np.ndarray, known: Intrinsics) -> str:
    """What the extrinsic depends on: the H, the camera model, the tool version and every stage's run id."""
    from calibrefine_cli import __version__
    from calibrefine_cli.io.artifacts import load_manifest, params_digest
    from calibrefine_cli.io.workdir import STAGES

    runs = {stage: (load_manifest(WorkDir(work).stage(stage)) or {}).get("run_id") for stage in STAGES}
    camera = {
        "K": known.K,
        "D": known.D,
        "model": known.distortion_model,
        "size": [known.width, known.height],
    }
    return params_digest({"H": np.asarray(H, float), "camera": camera, "runs": runs, "version": __version__})


def _cached_extrinsic(work: Path, key: str) -> Extrinsic | None:
    """The extrinsic an earlier report of this work dir found for the same inputs (`_extrinsic_key`), or None:
    the PnP bootstrap and the texture refinement take seconds, and a report is often rerun (other gates, frames)."""
    path = WorkDir(work).extrinsic_cache
    try:
        stored = read_json(path) if path.is_file() else {}
        if stored.get("key") != key:
            return None
        fields = dict(stored["extrinsic"])
        fields["T_camera_lidar"] = np.asarray(fields["T_camera_lidar"], float).reshape(4, 4)
        fields["residual"] = float("nan") if fields.get("residual") is None else float(fields["residual"])
        return Extrinsic(**fields)
    except (KeyError, TypeError, ValueError, ArtifactError):
        return None  # an unreadable or foreign cache is recomputed


def pnp_for_work(work: Path, known: Intrinsics) -> Extrinsic | None:
    """PnP on the refine stage's pairs, or None without pairs or a consistent pose."""
    from calibrefine_cli.io.artifacts import read_table
    from calibrefine_cli.io.detections import load_detections

    paths = WorkDir(work)
    if not paths.refined_pairs.is_file():
        return None
    det = load_detections(work)
    pairs = read_table(paths.refined_pairs)
    points = det.lidar_xyz[np.asarray(pairs["lidar_row"], np.int64)]
    pixels = det.camera_uv[np.asarray(pairs["camera_row"], np.int64)]
    threshold = PNP_THRESHOLD_PX * det.image_size[0] / 1920.0
    distortion = known.D
    if known.distortion_model in FISHEYE_MODELS:
        # OpenCV's PnP knows only the plumb_bob / rational models: undo a fisheye lens on the pixels first
        import cv2

        pixels = cv2.fisheye.undistortPoints(
            pixels.reshape(-1, 1, 2).astype(np.float64), known.K, known.D[:4], P=known.K
        ).reshape(-1, 2)
        distortion = np.zeros(5)
    return extrinsic_from_pnp(points, pixels, np.asarray(pairs["frame"]), known.K, distortion, threshold)


def decomposition_for_work(work: Path, H: np.ndarray, known: Intrinsics) -> Extrinsic:
    """The decomposition of H on the plane it was fitted on (the ground raised to the matched centers)."""
    from calibrefine_cli.report.collect import stage_pairs

    ground = read_json(WorkDir(work).ground)
    a, b, c = float(ground["a"]), float(ground["b"]), float(ground["c"])
    _, xy, _, z = stage_pairs(work, with_height=True)
    # H maps object centers, not ground contacts: the plane it induces is the ground raised to the
    # median height of the matched LiDAR object centers above it
    height = float(np.median(z - (a * xy[:, 0] + b * xy[:, 1] + c))) if len(z) else 0.0
    return extrinsic_from_homography(H, known.K, (a, b, c + height), xy)


def _segment_frames(work: Path, total: int, count: int) -> list[int]:
    """Up to `count` of the `total` frames, spread over the last segment of the refine stage (the camera as it
    ends the bag)."""
    from calibrefine_cli.detect.sweeps import sample_indices
    from calibrefine_cli.refine.files import Calibration

    first, last = 0, total - 1
    calibration = WorkDir(work).calibration("refine")
    if calibration.is_file():
        segments = Calibration.load(calibration).metrics.get("segments") or []
        if segments:
            first, last = int(segments[-1]["first_frame"]), min(int(segments[-1]["last_frame"]), total - 1)
    return [first + index for index in sample_indices(last - first + 1, count)]


def refined_on_texture(work: Path, start: Extrinsic, known: Intrinsics) -> Extrinsic | None:
    """`start` refined on the ground texture of TEXTURE_FRAMES frames of the last segment, or None when the
    clouds carry no intensity, the texture does not settle it or the refinement moves implausibly far."""
    from calibrefine_cli.io.extract import FrameStore
    from calibrefine_cli.report.photometric import ground_texture, refine_on_texture, shift_moves

    store = FrameStore(WorkDir(work).extract)
    frames = _segment_frames(work, len(store), TEXTURE_FRAMES)
    ground = read_json(WorkDir(work).ground)
    plane = (float(ground["a"]), float(ground["b"]), float(ground["c"]))
    texture = ground_texture(
        [store.cloud(f) for f in frames],
        [store.image(f) for f in frames],
        plane,
        known.K,
        known.D,
        start.T_camera_lidar,
        known.distortion_model,
    )
    if texture is None:
        return None
    fit = refine_on_texture(start.T_camera_lidar, texture, known.K)
    moved_m, moved_deg = pose_difference(fit.T_camera_lidar, start.T_camera_lidar)
    if not fit.improved or moved_m > MAX_TEXTURE_MOVE_M or moved_deg > MAX_TEXTURE_MOVE_DEG:
        return None
    floor_m, floor_deg = shift_moves(fit.T_camera_lidar, texture.points, known.K, TEXTURE_SHIFT_PX)
    return Extrinsic(
        fit.T_camera_lidar,
        start.residual,
        f"{start.method}; then refined on the ground texture: LiDAR intensity against the camera's background "
        f"(Pearson correlation {fit.correlation_start:.2f} -> {fit.correlation:.2f})",
        max(fit.uncertainty_m or 0.0, floor_m),
        max(fit.uncertainty_deg or 0.0, floor_deg),
        fit.correlation,
    )
