"""ROS-ready exports: the homography (YAML, JSON, NPY) and, with intrinsics, the 6-DoF extrinsic."""

from __future__ import annotations

import io
import json
from pathlib import Path
from typing import Any

import numpy as np

from calibrefine_cli.errors import InputError
from calibrefine_cli.io.artifacts import atomic_open, json_text, read_json, write_json
from calibrefine_cli.io.workdir import WorkDir
from calibrefine_cli.report.extrinsic import Extrinsic, camera_info_from_yaml, extrinsic_from_homography

CONVENTIONS = (
    "T_camera_lidar maps points from the LiDAR frame into the camera optical frame: p_camera = R p_lidar + t [m]. "
    "Camera optical frame per REP 103: x right, y down, z forward. LiDAR frame: the bag's cloud frame (REP 103: x forward, y left, z up). "
    "Quaternion order (x, y, z, w). In TF terms it is the pose of the LiDAR frame (child) in the camera optical frame (parent)."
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


def intrinsics(work: Path, camera_info: Path | None) -> tuple[np.ndarray, str] | None:
    """K and where it came from: --camera-info YAML first, else the bag's CameraInfo topic, else None."""
    if camera_info is not None:
        if not camera_info.is_file():
            raise InputError(f"{camera_info}: no such camera_info file; give a ROS camera_info YAML")
        K, _, _, _ = camera_info_from_yaml(camera_info.read_text())
        return K, str(camera_info)
    stored = WorkDir(work).camera_info
    if stored.exists():
        info = read_json(stored)
        K = np.asarray(info["K"], float)
        if np.any(K):
            return K, "the bag's CameraInfo topic"
    return None


def frames_of(work: Path) -> tuple[str, str]:
    """(camera frame id, LiDAR frame id) as recorded in the bag, with REP 103 defaults."""
    camera, lidar = "camera_optical_frame", "lidar"
    stored = WorkDir(work).camera_info
    if stored.exists():
        camera = read_json(stored).get("frame_id") or camera
    manifest = WorkDir(work).manifest("extract")
    if manifest.exists():
        lidar = read_json(manifest).get("counts", {}).get("cloud_frame_id") or lidar
    return camera, lidar


def write_extrinsic(
    out: Path, extrinsic: Extrinsic, source: str, camera_frame: str, lidar_frame: str
) -> dict[str, Any]:
    """extrinsic.json/.yaml, a static_transform_publisher line and a URDF joint; returns the JSON document."""
    import yaml

    x, y, z = (float(v) for v in extrinsic.translation)
    qx, qy, qz, qw = (float(v) for v in extrinsic.quaternion_xyzw)
    roll, pitch, yaw = (float(v) for v in extrinsic.rpy)
    tf_line = (
        f"ros2 run tf2_ros static_transform_publisher --x {x:.6f} --y {y:.6f} --z {z:.6f} "
        f"--qx {qx:.9f} --qy {qy:.9f} --qz {qz:.9f} --qw {qw:.9f} --frame-id {camera_frame} --child-frame-id {lidar_frame}"
    )
    urdf = (
        f'<joint name="{camera_frame}_to_{lidar_frame}" type="fixed">\n'
        f'  <parent link="{camera_frame}"/>\n  <child link="{lidar_frame}"/>\n'
        f'  <origin xyz="{x:.6f} {y:.6f} {z:.6f}" rpy="{roll:.9f} {pitch:.9f} {yaw:.9f}"/>\n</joint>\n'
    )
    document = {
        "T_camera_lidar": extrinsic.T_camera_lidar.tolist(),
        "translation_xyz_m": [x, y, z],
        "quaternion_xyzw": [qx, qy, qz, qw],
        "rpy_rad": [roll, pitch, yaw],
        "parent_frame": camera_frame,
        "child_frame": lidar_frame,
        "conventions": CONVENTIONS,
        "intrinsics_from": source,
        "decomposition_residual": extrinsic.residual,
        "method": (
            "plane-induced homography decomposition; plane: the LiDAR ground plane fitted by the detect stage, raised to "
            "the median height of the matched object centers (the points H was fitted to)"
        ),
        "static_transform_publisher": tf_line,
        "urdf_joint": urdf,
    }
    write_json(out / "extrinsic.json", document)
    with atomic_open(out / "extrinsic.yaml", "w") as stream:
        stream.write(f"# {CONVENTIONS}\n")
        yaml.safe_dump(json.loads(json_text(document)), stream, sort_keys=False, default_flow_style=None)
    with atomic_open(out / "static_transform_publisher.sh", "w", executable=True) as stream:
        stream.write(f"#!/bin/sh\n# {CONVENTIONS}\n{tf_line}\n")
    with atomic_open(out / "urdf_joint.xml", "w") as stream:
        stream.write(f"<!-- {CONVENTIONS} -->\n{urdf}")
    return document


def extrinsic_for_work(work: Path, H: np.ndarray, camera_info: Path | None) -> tuple[Extrinsic, str] | None:
    """The extrinsic of the work dir's H when intrinsics are known (else None)."""
    from calibrefine_cli.report.collect import stage_pairs

    known = intrinsics(work, camera_info)
    if known is None:
        return None
    K, source = known
    ground = read_json(WorkDir(work).ground)
    a, b, c = float(ground["a"]), float(ground["b"]), float(ground["c"])
    _, xy, _, z = stage_pairs(work, with_height=True)
    # H maps object centers, not ground contacts: the plane it induces is the ground raised to the
    # median height of the matched LiDAR object centers above it
    height = float(np.median(z - (a * xy[:, 0] + b * xy[:, 1] + c))) if len(z) else 0.0
    return extrinsic_from_homography(H, K, (a, b, c + height), xy), source
