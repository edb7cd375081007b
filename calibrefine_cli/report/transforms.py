"""The calibrated transform in the forms ROS and Autoware users paste: static_transform_publisher lines (ROS 1 and
ROS 2), launch files, a URDF joint, an Autoware sensor_kit_calibration.yaml entry, and camera_info YAML.

A `FrameTransform` is the pose of a child frame in a parent frame: p_parent = T p_child (4 x 4, metres). By default
the parent is the camera optical frame and the child the LiDAR frame (T = T_camera_lidar); inverted, the camera is
the child of the LiDAR (T = T_lidar_camera, as koide3's direct_visual_lidar_calibration writes it). Rotations go
through scipy's `Rotation`: quaternions (x, y, z, w) with w >= 0, and roll, pitch, yaw about the fixed x, y, z
axes (URDF and Autoware: R = Rz(yaw) Ry(pitch) Rx(roll)).
"""

from __future__ import annotations

import xml.etree.ElementTree as ElementTree
from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation


@dataclass(frozen=True)
class FrameTransform:
    parent: str
    child: str
    T: np.ndarray  # (4, 4) p_parent = T p_child, metres

    @classmethod
    def between(
        cls, T_camera_lidar: np.ndarray, camera_frame: str, lidar_frame: str, inverse: bool = False
    ) -> FrameTransform:
        """The LiDAR in the camera frame, or with inverse the camera in the LiDAR frame."""
        T = np.asarray(T_camera_lidar, float)
        if inverse:
            return cls(lidar_frame, camera_frame, np.linalg.inv(T))
        return cls(camera_frame, lidar_frame, T)

    @property
    def xyz(self) -> tuple[float, float, float]:
        x, y, z = (float(v) for v in self.T[:3, 3])
        return x, y, z

    @property
    def quaternion_xyzw(self) -> tuple[float, float, float, float]:
        q = Rotation.from_matrix(self.T[:3, :3]).as_quat()
        q = q if q[3] >= 0 else -q
        return float(q[0]), float(q[1]), float(q[2]), float(q[3])

    @property
    def rpy(self) -> tuple[float, float, float]:
        roll, pitch, yaw = Rotation.from_matrix(self.T[:3, :3]).as_euler("xyz")
        return float(roll), float(pitch), float(yaw)

    def ros2_command(self) -> str:
        """`ros2 run tf2_ros static_transform_publisher` with named arguments (Humble and later)."""
        return "ros2 run tf2_ros static_transform_publisher " + " ".join(self.ros2_arguments())

    def ros2_arguments(self) -> list[str]:
        x, y, z = self.xyz
        qx, qy, qz, qw = self.quaternion_xyzw
        return [
            f"--x {x:.6f}", f"--y {y:.6f}", f"--z {z:.6f}",
            f"--qx {qx:.9f}", f"--qy {qy:.9f}", f"--qz {qz:.9f}", f"--qw {qw:.9f}",
            f"--frame-id {self.parent}", f"--child-frame-id {self.child}",
        ]  # fmt: skip

    def ros1_arguments(self) -> list[str]:
        """x y z qx qy qz qw parent child: the positional form of ROS 1's tf2_ros static_transform_publisher."""
        x, y, z = self.xyz
        qx, qy, qz, qw = self.quaternion_xyzw
        numbers = [f"{x:.6f}", f"{y:.6f}", f"{z:.6f}", f"{qx:.9f}", f"{qy:.9f}", f"{qz:.9f}", f"{qw:.9f}"]
        return [*numbers, self.parent, self.child]

    def ros1_command(self) -> str:
        return "rosrun tf2_ros static_transform_publisher " + " ".join(self.ros1_arguments())

    def ros2_launch(self) -> str:
        """A ROS 2 XML launch file (`ros2 launch calibration.launch.xml`) publishing the transform."""
        return _launch("exec", self.ros2_arguments())

    def ros1_launch(self) -> str:
        """A ROS 1 roslaunch file (`roslaunch calibration.launch`) publishing the transform."""
        return _launch("type", self.ros1_arguments())

    def urdf_joint(self) -> str:
        x, y, z = self.xyz
        roll, pitch, yaw = self.rpy
        joint = ElementTree.Element("joint", name=f"{self.parent}_to_{self.child}", type="fixed")
        ElementTree.SubElement(joint, "parent", link=self.parent)
        ElementTree.SubElement(joint, "child", link=self.child)
        ElementTree.SubElement(
            joint, "origin", xyz=f"{x:.6f} {y:.6f} {z:.6f}", rpy=f"{roll:.9f} {pitch:.9f} {yaw:.9f}"
        )
        ElementTree.indent(joint)
        return ElementTree.tostring(joint, encoding="unicode") + "\n"

    def autoware_entry(self) -> dict[str, dict[str, dict[str, float]]]:
        """{parent: {child: {x, y, z, roll, pitch, yaw}}}, as in Autoware's sensor_kit_calibration.yaml."""
        x, y, z = self.xyz
        roll, pitch, yaw = self.rpy
        return {self.parent: {self.child: {"x": x, "y": y, "z": z, "roll": roll, "pitch": pitch, "yaw": yaw}}}


def _launch(executable_key: str, arguments: list[str]) -> str:
    """A launch file with one tf2_ros static_transform_publisher node; ROS 2 names its executable `exec`, ROS 1
    `type`."""
    launch = ElementTree.Element("launch")
    node = {"pkg": "tf2_ros", executable_key: "static_transform_publisher", "name": "calibrefine_static_tf"}
    ElementTree.SubElement(launch, "node", {**node, "args": " ".join(arguments)})
    ElementTree.indent(launch)
    return ElementTree.tostring(launch, encoding="unicode") + "\n"


def matrix_from_xyz_quaternion(xyz: list[float], quaternion_xyzw: list[float]) -> np.ndarray:
    """(4, 4) from a translation and an (x, y, z, w) quaternion (to read the exports back)."""
    T = np.eye(4)
    T[:3, :3] = Rotation.from_quat(quaternion_xyzw).as_matrix()
    T[:3, 3] = xyz
    return T


def matrix_from_xyz_rpy(xyz: list[float], rpy: list[float]) -> np.ndarray:
    """(4, 4) from a translation and fixed-axis roll, pitch, yaw (URDF, Autoware)."""
    T = np.eye(4)
    T[:3, :3] = Rotation.from_euler("xyz", rpy).as_matrix()
    T[:3, 3] = xyz
    return T


def camera_info_yaml(
    K: np.ndarray, D: np.ndarray, distortion_model: str, width: int, height: int, camera_name: str
) -> dict[str, object]:
    """A camera_info YAML document in camera_calibration_parsers' format (rectification identity, projection
    [K | 0])."""
    K = np.asarray(K, float)
    D = np.asarray(D, float).ravel()
    projection = np.column_stack([K, np.zeros(3)])
    return {
        "image_width": int(width),
        "image_height": int(height),
        "camera_name": camera_name,
        "camera_matrix": {"rows": 3, "cols": 3, "data": K.ravel().tolist()},
        "distortion_model": distortion_model,
        "distortion_coefficients": {"rows": 1, "cols": len(D), "data": D.tolist()},
        "rectification_matrix": {"rows": 3, "cols": 3, "data": np.eye(3).ravel().tolist()},
        "projection_matrix": {"rows": 3, "cols": 4, "data": projection.ravel().tolist()},
    }
