"""Every ROS and Autoware export of the extrinsic, read back the way its user's tool reads it, gives the transform."""

from __future__ import annotations

import json
import os
import xml.etree.ElementTree as ElementTree
from pathlib import Path

import numpy as np
import pytest
import yaml
from scipy.spatial.transform import Rotation

from calibrefine_cli.report.exports import Intrinsics, write_extrinsic
from calibrefine_cli.report.extrinsic import Extrinsic, camera_info_from_yaml
from calibrefine_cli.report.transforms import matrix_from_xyz_quaternion, matrix_from_xyz_rpy
from tests.conftest import RefinedSite, run_calib

T_CAMERA_LIDAR = np.eye(4)
T_CAMERA_LIDAR[:3, :3] = Rotation.from_euler("xyz", [-1.9, 0.12, -1.45]).as_matrix()
T_CAMERA_LIDAR[:3, 3] = [0.31, 1.42, -0.27]
CAMERA = Intrinsics(
    np.array([[1400.0, 0.0, 960.0], [0.0, 1400.0, 540.0], [0.0, 0.0, 1.0]]),
    np.array([-0.12, 0.03, 0.0, 0.0, 0.0]),
    "plumb_bob",
    1920,
    1080,
    "test",
)


def ros2_transform(arguments: list[str]) -> tuple[np.ndarray, str, str]:
    values = dict(zip(arguments[::2], arguments[1::2], strict=True))
    xyz = [float(values[f"--{k}"]) for k in "xyz"]
    quaternion = [float(values[f"--q{k}"]) for k in "xyzw"]
    return matrix_from_xyz_quaternion(xyz, quaternion), values["--frame-id"], values["--child-frame-id"]


def ros1_transform(arguments: list[str]) -> tuple[np.ndarray, str, str]:
    numbers = [float(v) for v in arguments[:7]]
    return matrix_from_xyz_quaternion(numbers[:3], numbers[3:7]), arguments[7], arguments[8]


def command_arguments(path: Path, program: str) -> list[str]:
    line = path.read_text().strip().splitlines()[-1]
    assert line.startswith(program), line
    return line[len(program) :].split()


@pytest.mark.parametrize("inverse", [False, True])
def test_each_export_reads_back_as_the_transform(tmp_path: Path, inverse: bool) -> None:
    write_extrinsic(tmp_path, Extrinsic(T_CAMERA_LIDAR, 0.0), CAMERA, ("cam_optical", "velodyne"), inverse)
    expected = np.linalg.inv(T_CAMERA_LIDAR) if inverse else T_CAMERA_LIDAR
    parent, child = ("velodyne", "cam_optical") if inverse else ("cam_optical", "velodyne")
    found = {
        "ros2 script": ros2_transform(
            command_arguments(
                tmp_path / "static_transform_publisher_ros2.sh", "ros2 run tf2_ros static_transform_publisher"
            )
        ),
        "ros1 script": ros1_transform(
            command_arguments(
                tmp_path / "static_transform_publisher_ros1.sh", "rosrun tf2_ros static_transform_publisher"
            )
        ),
    }
    ros2_node = ElementTree.parse(tmp_path / "calibration.launch.xml").getroot().find("node")
    assert ros2_node is not None and ros2_node.get("exec") == "static_transform_publisher"
    found["ros2 launch"] = ros2_transform(str(ros2_node.get("args")).split())
    ros1_node = ElementTree.parse(tmp_path / "calibration.launch").getroot().find("node")
    assert ros1_node is not None and ros1_node.get("type") == "static_transform_publisher"
    found["ros1 launch"] = ros1_transform(str(ros1_node.get("args")).split())
    joint = ElementTree.parse(tmp_path / "urdf_joint.xml").getroot()
    origin = joint.find("origin")
    assert origin is not None and joint.get("type") == "fixed"
    found["urdf"] = (
        matrix_from_xyz_rpy(
            [float(v) for v in str(origin.get("xyz")).split()],
            [float(v) for v in str(origin.get("rpy")).split()],
        ),
        str(joint.find("parent").get("link")),  # type: ignore[union-attr]
        str(joint.find("child").get("link")),  # type: ignore[union-attr]
    )
    autoware = yaml.safe_load((tmp_path / "sensor_kit_calibration.yaml").read_text())
    ((autoware_parent, children),) = autoware.items()
    ((autoware_child, pose),) = children.items()
    found["autoware"] = (
        matrix_from_xyz_rpy([pose[k] for k in "xyz"], [pose["roll"], pose["pitch"], pose["yaw"]]),
        autoware_parent,
        autoware_child,
    )
    for name, (T, found_parent, found_child) in found.items():
        np.testing.assert_allclose(T, expected, atol=2e-6, err_msg=name)
        assert (found_parent, found_child) == (parent, child), name
    document = json.loads((tmp_path / "extrinsic.json").read_text())
    np.testing.assert_allclose(np.array(document["T_lidar_camera"]) @ T_CAMERA_LIDAR, np.eye(4), atol=1e-12)
    assert (document["parent_frame"], document["child_frame"]) == (parent, child)
    assert ("T_lidar_camera" in document["conventions"]) == inverse
    for script in ("static_transform_publisher.sh", "static_transform_publisher_ros1.sh"):
        assert os.access(tmp_path / script, os.X_OK)


def test_the_bag_format_picks_the_main_script_and_camera_info_reads_back(tmp_path: Path) -> None:
    write_extrinsic(tmp_path, Extrinsic(T_CAMERA_LIDAR, 0.0), CAMERA, ("cam", "lidar"), ros1=True)
    main = (tmp_path / "static_transform_publisher.sh").read_text().splitlines()[-1]
    assert main.startswith("rosrun tf2_ros static_transform_publisher ")
    text = (tmp_path / "camera_info.yaml").read_text()
    K, D, width, height = camera_info_from_yaml(text)
    np.testing.assert_array_equal(K, CAMERA.K)
    np.testing.assert_array_equal(D, CAMERA.D)
    info = yaml.safe_load(text)
    assert (width, height, info["distortion_model"], info["camera_name"]) == (1920, 1080, "plumb_bob", "cam")
    projection = np.array(info["projection_matrix"]["data"]).reshape(3, 4)
    np.testing.assert_array_equal(projection[:, :3], CAMERA.K)


def test_calib_report_exports_the_inverse_under_the_names_given(
    refined_site: RefinedSite, tmp_path: Path
) -> None:
    out = tmp_path / "report"
    result = run_calib(
        "report", "-w", str(refined_site.work), "--out", str(out), "--no-figures",
        "--inverse", "--parent-frame", "base_lidar", "--child-frame", "front_camera",
    )  # fmt: skip
    assert result.returncode == 0, result.stderr
    document = json.loads((out / "extrinsic.json").read_text())
    assert (document["parent_frame"], document["child_frame"]) == ("base_lidar", "front_camera")
    T, parent, child = ros2_transform(
        command_arguments(
            out / "static_transform_publisher.sh", "ros2 run tf2_ros static_transform_publisher"
        )
    )  # a ROS 2 bag: the main script is the ROS 2 form
    np.testing.assert_allclose(T, np.array(document["T_lidar_camera"]), atol=2e-6)
    assert (parent, child) == ("base_lidar", "front_camera")
    for name in ("calibration.launch.xml", "sensor_kit_calibration.yaml", "camera_info.yaml"):
        assert (out / name).is_file(), name


def test_pnp_recovers_a_known_extrinsic_and_reports_a_small_uncertainty() -> None:
    import cv2

    from calibrefine_cli.report.extrinsic import extrinsic_from_pnp

    rng = np.random.default_rng(4)
    # a camera looking along the LiDAR's x axis, tilted a little: lidar x -> camera z, y -> -x, z -> -y
    T_true = np.eye(4)
    axes = np.array([[0.0, -1.0, 0.0], [0.0, 0.0, -1.0], [1.0, 0.0, 0.0]])
    T_true[:3, :3] = Rotation.from_euler("xyz", [0.25, -0.05, 0.1]).as_matrix() @ axes
    T_true[:3, 3] = [0.2, 1.5, 0.4]
    points = np.column_stack(
        [rng.uniform(8, 45, 400), rng.uniform(-10, 10, 400), rng.uniform(-1.5, 0.5, 400)]
    )
    rvec, _ = cv2.Rodrigues(T_true[:3, :3])
    pixels, _ = cv2.projectPoints(points, rvec, T_true[:3, 3], CAMERA.K, CAMERA.D)
    pixels = pixels.reshape(-1, 2) + rng.normal(0, 1.0, (400, 2))
    pixels[:30] += rng.uniform(-300, 300, (30, 2))  # wrong matches
    frames = np.repeat(np.arange(40), 10)
    found = extrinsic_from_pnp(points, pixels, frames, CAMERA.K, CAMERA.D, threshold_px=8.0)
    assert found is not None and found.method.startswith("PnP")
    T = found.T_camera_lidar
    assert np.linalg.norm(T[:3, 3] - T_true[:3, 3]) < 0.03
    assert np.degrees(Rotation.from_matrix(T[:3, :3] @ T_true[:3, :3].T).magnitude()) < 0.05
    assert found.uncertainty_m is not None and 0 < found.uncertainty_m < 0.05
    assert found.uncertainty_deg is not None and 0 < found.uncertainty_deg < 0.1
    assert found.residual < 2.0
    assert extrinsic_from_pnp(points[:5], pixels[:5], frames[:5], CAMERA.K, CAMERA.D, 8.0) is None


def test_a_second_report_of_the_same_stages_reuses_the_extrinsic_and_another_camera_model_recomputes_it(
    refined_site: RefinedSite, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The PnP bootstrap and the texture refinement take seconds: `calib report` keeps the extrinsic it found
    (work/extrinsic_cache.json) and reuses it while the H, the camera model and every stage's run are the same."""
    from calibrefine_cli.report import exports
    from calibrefine_cli.report.transforms import camera_info_yaml

    work = refined_site.work
    H = np.asarray(
        json.loads((work / "refine" / "calibration.json").read_text())["H_pixel_from_lidar_ground"]
    )
    found = exports.extrinsic_for_work(work, H, None)
    assert found is not None and (work / "extrinsic_cache.json").is_file()
    refinements: list[object] = []

    def counted(*args: object) -> None:
        refinements.append(args)

    monkeypatch.setattr(exports, "refined_on_texture", counted)
    again = exports.extrinsic_for_work(work, H, None)
    assert again is not None and refinements == []
    np.testing.assert_array_equal(again[0].T_camera_lidar, found[0].T_camera_lidar)
    fields = ("method", "residual", "uncertainty_m", "uncertainty_deg", "texture_correlation")
    assert [getattr(again[0], k) for k in fields] == [getattr(found[0], k) for k in fields]
    other = tmp_path / "camera_info.yaml"  # another focal length: another camera, another extrinsic
    K = found[1].K.copy()
    K[0, 0] *= 1.1
    K[1, 1] *= 1.1
    camera = found[1]
    other.write_text(
        yaml.safe_dump(
            camera_info_yaml(K, camera.D, camera.distortion_model, camera.width, camera.height, "cam")
        )
    )
    exports.extrinsic_for_work(work, H, other)
    assert len(refinements) == 1
