"""`calib simulate`: render an intersection into a real bag plus exact truth files.

Outputs for `--out PATH`:
    PATH                      the bag: a ROS2 bag folder (mcap, db3), a single `.mcap` file when PATH ends
                              in .mcap (format mcap), or a ROS1 `.bag` file
    <stem>.truth.json         K, distortion, T_camera_lidar, ground plane, H_gt, bump, rates
    <stem>.objects.parquet    one row per (LiDAR sweep, object present)
Objects are placed at each sweep's mid time (no rolling-shutter or spin skew); per-point `time` is
the azimuth fraction of the sweep period.
"""

from __future__ import annotations

import contextlib
import json
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from calibrefine_cli.errors import InputError
from calibrefine_cli.io.artifacts import write_table
from calibrefine_cli.io.pointcloud import array_to_cloud_fields
from calibrefine_cli.sim.render import Renderer
from calibrefine_cli.sim.scene import (
    CLASS_INDEX,
    agent_boxes,
    ground_texture,
    make_agents,
    static_boxes,
    texture_brightness,
)
from calibrefine_cli.sim.sensors import CameraModel, LidarModel, cast_rays, look_at, rotation_zyx, transform

Progress = Callable[[int, int], None]
FORMATS = ("mcap", "db3", "bag")
# sensor_msgs/Image encodings the simulator writes
RAW_IMAGE_FORMATS = ("bgr8", "rgb8", "bgra8", "mono8", "mono16", "yuv422")


def raw_image(image: np.ndarray, encoding: str) -> np.ndarray:
    """An (H, W, 3) uint8 BGR image as the pixels of a raw Image message: (H, W, C) uint8 with C the encoding's
    bytes per pixel. mono16 is a thermal-like narrow range, 7000 + 12 x grey counts, little-endian. yuv422 is UYVY,
    ITU-R BT.601 at video range (Y 16-235), each pixel pair sharing the mean of its two chroma values; it needs an
    even width."""
    import cv2

    if encoding == "bgr8":
        return image
    if encoding == "rgb8":
        return cv2.cvtColor(image, cv2.COLOR_BGR2RGB)
    if encoding == "bgra8":
        return cv2.cvtColor(image, cv2.COLOR_BGR2BGRA)
    if encoding == "mono8":
        return cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)[:, :, None]
    if encoding == "mono16":
        counts = 7000 + 12 * cv2.cvtColor(image, cv2.COLOR_BGR2GRAY).astype("<u2")
        return counts.view(np.uint8).reshape(*image.shape[:2], 2)
    if encoding != "yuv422":
        raise InputError(f"unknown raw image encoding '{encoding}'; choose {', '.join(RAW_IMAGE_FORMATS)}")
    if image.shape[1] % 2:
        raise InputError(f"a yuv422 image needs an even width, not {image.shape[1]}")
    blue, green, red = (image[:, :, k].astype(np.float64) for k in range(3))
    luma = 16.0 + (65.481 * red + 128.553 * green + 24.966 * blue) / 255.0
    blue_difference = 128.0 + (-37.797 * red - 74.203 * green + 112.0 * blue) / 255.0
    red_difference = 128.0 + (112.0 * red - 93.786 * green - 18.214 * blue) / 255.0
    pixels = np.empty((*image.shape[:2], 2), np.float64)
    pixels[:, :, 1] = luma
    pixels[:, 0::2, 0] = 0.5 * (blue_difference[:, 0::2] + blue_difference[:, 1::2])  # U Y0 V Y1
    pixels[:, 1::2, 0] = 0.5 * (red_difference[:, 0::2] + red_difference[:, 1::2])
    return np.clip(np.rint(pixels), 0, 255).astype(np.uint8)


@dataclass(frozen=True)
class SimConfig:
    seed: int = 0
    frames: int = 300  # LiDAR sweeps
    objects: int = 14  # mean number of moving objects in the scene
    queued_vehicles: int = 0  # cars standing in queues at the stop bars (stopped traffic)
    queue_release_s: float = float("inf")  # s: when the queues drive off (inf: never)
    width: int = 1920
    height: int = 1080
    channels: int = 32
    azimuth_steps: int = 1800
    lidar_rate_hz: float = 10.0
    camera_rate_hz: float = 15.0
    camera_phase_s: float = 0.013  # s: first image after the first sweep (capture, true time)
    clock_offset_s: float = 0.0  # s added to every image header stamp (camera clock error)
    camera_x: float = -12.4
    camera_y: float = -11.8
    camera_height: float = 6.6  # m above the road
    camera_yaw_deg: float = 45.0  # heading, counter-clockwise from east
    camera_pitch_deg: float = 16.0  # downward tilt
    camera_roll_deg: float = 0.0
    focal_px: float = 1150.0  # at 1920 px width
    distortion_k1: float = 0.0
    distortion_k2: float = 0.0
    lidar_min_elevation_deg: float = -25.0
    lidar_max_elevation_deg: float = 15.0
    lidar_height: float = 6.0
    lidar_yaw_deg: float = 33.0
    lidar_pitch_deg: float = 1.3
    lidar_roll_deg: float = -0.9
    bump_frame: int | None = None  # LiDAR sweep from which the camera is turned
    bump_deg: float = 0.0  # pan of the camera from bump_frame on, degrees
    bump_tilt_deg: float = 0.0  # and its tilt (positive: down), degrees
    image_format: str = "jpeg"  # jpeg | png (CompressedImage) or one of RAW_IMAGE_FORMATS (Image)
    jpeg_quality: int = 90
    bag_format: str = "mcap"
    compress: bool = False  # zstd message compression (ROS2 bags)


def truth_paths(bag: Path) -> tuple[Path, Path]:
    """The truth JSON and object table that belong beside `bag`."""
    stem = bag.name[: -len(bag.suffix)] if bag.suffix in (".bag", ".mcap", ".db3") else bag.name
    return bag.parent / f"{stem}.truth.json", bag.parent / f"{stem}.objects.parquet"


def find_truth(bag: Path) -> tuple[Path, Path] | None:
    """Truth files beside a bag (or beside the folder holding a bag file), if the simulator wrote them."""
    candidates = [bag]
    if bag.parent.name and bag.suffix in (".mcap", ".db3"):
        candidates.append(bag.parent)
    for candidate in candidates:
        truth, objects = truth_paths(candidate)
        if truth.exists() and objects.exists():
            return truth, objects
    return None


def ground_homography(K: np.ndarray, T_camera_lidar: np.ndarray, plane: np.ndarray) -> np.ndarray:
    """H (3, 3) mapping LiDAR (x, y, 1) on the ground z = a x + b y + c to pixels (u, v, 1); H[2,2] = 1."""
    a, b, c = plane
    lift = np.array([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [a, b, c]])
    rotation, translation = T_camera_lidar[:3, :3], T_camera_lidar[:3, 3]
    H = K @ (rotation @ lift + np.outer(translation, [0.0, 0.0, 1.0]))
    return H / H[2, 2]


def _poses(config: SimConfig) -> tuple[np.ndarray, np.ndarray]:
    lidar_rotation = rotation_zyx(
        np.radians(config.lidar_yaw_deg),
        np.radians(config.lidar_pitch_deg),
        np.radians(config.lidar_roll_deg),
    )
    T_world_lidar = transform(lidar_rotation, np.array([-12.0, -12.0, config.lidar_height]))
    yaw, pitch = np.radians(config.camera_yaw_deg), np.radians(config.camera_pitch_deg)
    position = np.array([config.camera_x, config.camera_y, config.camera_height])
    forward = np.array([np.cos(pitch) * np.cos(yaw), np.cos(pitch) * np.sin(yaw), -np.sin(pitch)])
    rotation = look_at(position, position + forward)
    roll = np.radians(config.camera_roll_deg)
    roll_matrix = np.array([[np.cos(roll), -np.sin(roll), 0], [np.sin(roll), np.cos(roll), 0], [0, 0, 1]])
    T_world_camera = transform(rotation @ roll_matrix, position)
    return T_world_lidar, T_world_camera


def _bumped(T_world_camera: np.ndarray, pan_deg: float, tilt_deg: float = 0.0) -> np.ndarray:
    """The camera turned by `pan_deg` about its own vertical (optical y) axis, then tilted by `tilt_deg` about its
    own horizontal (optical x) axis (positive: down)."""
    from scipy.spatial.transform import Rotation

    turn = Rotation.from_euler("YX", [pan_deg, -tilt_deg], degrees=True).as_matrix()
    out = T_world_camera.copy()
    out[:3, :3] = T_world_camera[:3, :3] @ turn
    return out


class _BagSink:
    """Writes PointCloud2, an image topic and CameraInfo with rosbags' writers (ROS1 or ROS2)."""

    def __init__(self, path: Path, bag_format: str, image_format: str, compress: bool) -> None:
        from rosbags.typesys import Stores, get_typestore

        self.ros1 = bag_format == "bag"
        self.typestore = get_typestore(Stores.ROS1_NOETIC if self.ros1 else Stores.ROS2_HUMBLE)
        if self.ros1:
            from rosbags.rosbag1 import Writer as Ros1Writer

            self.writer: Any = Ros1Writer(path)
        else:
            from rosbags.rosbag2 import StoragePlugin, Writer
            from rosbags.rosbag2.enums import CompressionFormat, CompressionMode

            plugin = StoragePlugin.MCAP if bag_format == "mcap" else StoragePlugin.SQLITE3
            self.writer = Writer(path, version=9, storage_plugin=plugin)
            if compress:
                self.writer.set_compression(CompressionMode.MESSAGE, CompressionFormat.ZSTD)
        self.writer.open()
        self.image_format = image_format
        compressed = image_format in ("jpeg", "png")
        self.image_type = "sensor_msgs/msg/CompressedImage" if compressed else "sensor_msgs/msg/Image"
        self.image_topic = "/camera/image/compressed" if compressed else "/camera/image_raw"
        self.connections = {
            "cloud": self._add("/lidar/points", "sensor_msgs/msg/PointCloud2"),
            "image": self._add(self.image_topic, self.image_type),
            "info": self._add("/camera/camera_info", "sensor_msgs/msg/CameraInfo"),
        }
        self.sequence = 0

    def _add(self, topic: str, msgtype: str) -> Any:
        return self.writer.add_connection(topic, msgtype, typestore=self.typestore)

    def _header(self, stamp_ns: int, frame_id: str) -> Any:
        types = self.typestore.types
        stamp = types["builtin_interfaces/msg/Time"](
            sec=int(stamp_ns // 1_000_000_000), nanosec=int(stamp_ns % 1_000_000_000)
        )
        self.sequence += 1
        if self.ros1:
            return types["std_msgs/msg/Header"](seq=self.sequence, stamp=stamp, frame_id=frame_id)
        return types["std_msgs/msg/Header"](stamp=stamp, frame_id=frame_id)

    def _write(self, name: str, log_ns: int, message: Any, msgtype: str) -> None:
        if self.ros1:
            data = self.typestore.serialize_ros1(message, msgtype)
        else:
            data = self.typestore.serialize_cdr(message, msgtype)
        self.writer.write(self.connections[name], log_ns, data)

    def cloud(self, log_ns: int, stamp_ns: int, columns: dict[str, np.ndarray]) -> None:
        types = self.typestore.types
        fields, step, payload = array_to_cloud_fields(columns)
        point_field = types["sensor_msgs/msg/PointField"]
        count = len(columns["x"])
        message = types["sensor_msgs/msg/PointCloud2"](
            header=self._header(stamp_ns, "lidar"),
            height=1,
            width=count,
            fields=[point_field(name=n, offset=o, datatype=d, count=1) for n, o, d in fields],
            is_bigendian=False,
            point_step=step,
            row_step=step * count,
            data=np.frombuffer(payload, np.uint8),
            is_dense=True,
        )
        self._write("cloud", log_ns, message, "sensor_msgs/msg/PointCloud2")

    def image(self, log_ns: int, stamp_ns: int, image: np.ndarray, quality: int) -> None:
        import cv2

        types = self.typestore.types
        header = self._header(stamp_ns, "camera")
        if self.image_format in ("jpeg", "png"):
            extension = ".jpg" if self.image_format == "jpeg" else ".png"
            params = [cv2.IMWRITE_JPEG_QUALITY, quality] if self.image_format == "jpeg" else []
            ok, encoded = cv2.imencode(extension, image, params)
            if not ok:
                raise InputError(f"cannot encode a {self.image_format} image")
            message = types["sensor_msgs/msg/CompressedImage"](
                header=header, format=self.image_format, data=encoded.reshape(-1)
            )
            self._write("image", log_ns, message, self.image_type)
            return
        pixels = raw_image(image, self.image_format)
        height, width = image.shape[:2]
        message = types["sensor_msgs/msg/Image"](
            header=header,
            height=height,
            width=width,
            encoding=self.image_format,
            is_bigendian=0,
            step=pixels.size // height,
            data=np.ascontiguousarray(pixels).reshape(-1),
        )
        self._write("image", log_ns, message, self.image_type)

    def camera_info(
        self, log_ns: int, stamp_ns: int, K: np.ndarray, D: np.ndarray, width: int, height: int
    ) -> None:
        types = self.typestore.types
        projection = np.hstack([K, np.zeros((3, 1))])
        fields = {
            "d": D.astype(np.float64),
            "k": K.reshape(-1),
            "r": np.eye(3).reshape(-1),
            "p": projection.reshape(-1),
        }
        if self.ros1:
            fields = {"D": fields["d"], "K": fields["k"], "R": fields["r"], "P": fields["p"]}
        roi = types["sensor_msgs/msg/RegionOfInterest"](
            x_offset=0, y_offset=0, height=0, width=0, do_rectify=False
        )
        message = types["sensor_msgs/msg/CameraInfo"](
            header=self._header(stamp_ns, "camera"),
            height=height,
            width=width,
            distortion_model="plumb_bob",
            binning_x=0,
            binning_y=0,
            roi=roi,
            **fields,
        )
        self._write("info", log_ns, message, "sensor_msgs/msg/CameraInfo")

    def close(self) -> None:
        self.writer.close()


SUFFIX_FORMATS = {".bag": "bag", ".mcap": "mcap", ".db3": "db3"}
FORMAT_NAMES = {"bag": "a ROS1 bag", "mcap": "an MCAP bag", "db3": "a ROS2 SQLite bag"}


def bag_format_for(out: Path, requested: str | None) -> str:
    """The bag format to write at `out`: `requested` (--format), else the one its suffix names (.bag: ROS1, .db3:
    a ROS2 SQLite bag, otherwise mcap). A suffix that names another format than the requested one is an InputError:
    `--out site.bag --format mcap` would make an MCAP folder named like a ROS1 file."""
    implied = SUFFIX_FORMATS.get(out.suffix)
    if requested is None:
        return implied or "mcap"
    # an unknown --format is `_check_config`'s to name
    if implied is not None and implied != requested and requested in FORMATS:
        suffix = next(suffix for suffix, name in SUFFIX_FORMATS.items() if name == requested)
        folder = "" if requested == "bag" else " or a folder"
        raise InputError(
            f"{out}: its name says {FORMAT_NAMES[implied]} but --format is {requested}; drop --format, or name "
            f"the bag {out.stem}{suffix}{folder}"
        )
    return requested


def _check_config(config: SimConfig, out: Path) -> None:
    """An InputError for an option outside its range (the message names the option)."""
    if config.bag_format not in FORMATS:
        raise InputError(f"unknown --format '{config.bag_format}'; choose one of {', '.join(FORMATS)}")
    if config.bag_format == "bag" and out.suffix != ".bag":
        raise InputError(f"{out}: a ROS1 bag path must end in .bag")
    if config.image_format not in ("jpeg", "png", *RAW_IMAGE_FORMATS):
        raise InputError(
            f"unknown --image-format '{config.image_format}'; choose jpeg, png or {', '.join(RAW_IMAGE_FORMATS)}"
        )
    if config.image_format == "yuv422" and config.width % 2:
        raise InputError(f"--image-format yuv422 needs an even --width, not {config.width}")
    for option, value, low, high in (
        ("--frames", config.frames, 1, 1_000_000),
        ("--objects", config.objects, 0, 500),
        ("--width", config.width, 32, 16384),
        ("--height", config.height, 32, 16384),
        ("--channels", config.channels, 2, 512),
        ("--azimuth-steps", config.azimuth_steps, 16, 100_000),
        ("--lidar-rate", config.lidar_rate_hz, 0.1, 100.0),
        ("--camera-rate", config.camera_rate_hz, 0.1, 1000.0),
        ("--camera-height", config.camera_height, 0.5, 200.0),
        ("--focal", config.focal_px, 10.0, 100_000.0),
        ("--jpeg-quality", config.jpeg_quality, 1, 100),
        ("--bump-deg", config.bump_deg, -90.0, 90.0),
        ("--bump-tilt-deg", config.bump_tilt_deg, -90.0, 90.0),
        ("--clock-offset", config.clock_offset_s, -3600.0, 3600.0),
    ):
        if not low <= value <= high:  # NaN fails too
            raise InputError(f"{option} {value:g}: give a value from {low:g} to {high:g}")
    if config.lidar_min_elevation_deg >= config.lidar_max_elevation_deg:
        raise InputError("--min-elevation must be below --max-elevation")


def _writable_out(config: SimConfig, out: Path, force: bool) -> Path:
    """The path the bag writer writes: `out`, or a hidden folder beside a single .mcap file (moved to `out`
    when done). An existing `out` is removed only with force."""
    import shutil

    if out.exists() or out.is_symlink():  # a dangling link too: the bag writer would refuse it
        if not force:
            raise InputError(f"{out}: already exists; pass --force to overwrite it or choose another --out")
        # a link goes, not what it points to
        shutil.rmtree(out) if out.is_dir() and not out.is_symlink() else out.unlink()
    out.parent.mkdir(parents=True, exist_ok=True)
    # `--out site.mcap`: the writer makes a bag folder (site.mcap/site.mcap.mcap); write it beside, keep the file
    single_file = config.bag_format == "mcap" and out.suffix == ".mcap"
    written = out.parent / f".{out.stem}.partial" if single_file else out
    if written != out and written.exists():
        shutil.rmtree(written)
    return written


@dataclass
class _World:
    """The simulated site: sensors, their poses, the agents and static boxes, the renderer."""

    config: SimConfig
    lidar: LidarModel
    camera: CameraModel
    agents: list[Any]
    statics: list[Any]
    texture: np.ndarray
    texture_to_world: np.ndarray
    renderer: Renderer
    T_world_lidar: np.ndarray
    T_world_camera: np.ndarray
    T_world_camera_bumped: np.ndarray
    directions_lidar: np.ndarray  # (R, 3) ray directions, LiDAR frame
    rings: np.ndarray
    fractions: np.ndarray

    @property
    def duration_s(self) -> float:
        return self.config.frames / self.config.lidar_rate_hz


def _world(config: SimConfig, rng: np.random.Generator) -> _World:
    lidar = LidarModel(
        channels=config.channels,
        azimuth_steps=config.azimuth_steps,
        rate_hz=config.lidar_rate_hz,
        min_elevation_deg=config.lidar_min_elevation_deg,
        max_elevation_deg=config.lidar_max_elevation_deg,
    )
    camera = CameraModel(
        width=config.width,
        height=config.height,
        focal_px=config.focal_px,
        rate_hz=config.camera_rate_hz,
        distortion_k1=config.distortion_k1,
        distortion_k2=config.distortion_k2,
    )
    duration = config.frames / config.lidar_rate_hz
    agents = make_agents(rng, duration, config.objects, config.queued_vehicles, config.queue_release_s)
    statics = static_boxes()
    texture, texture_to_world = ground_texture()
    renderer = Renderer(camera, texture, texture_to_world, config.seed)
    T_world_lidar, T_world_camera = _poses(config)
    directions_lidar, rings, fractions = lidar.directions()
    return _World(
        config,
        lidar,
        camera,
        agents,
        statics,
        texture,
        texture_to_world,
        renderer,
        T_world_lidar,
        T_world_camera,
        _bumped(T_world_camera, config.bump_deg, config.bump_tilt_deg),
        directions_lidar,
        rings,
        fractions,
    )


def _sweep(
    world: _World,
    rng: np.random.Generator,
    present: list[Any],
    index: int,
    log_ns: int,
    nearest_image: np.ndarray,
) -> tuple[dict[str, np.ndarray], list[dict[str, Any]]]:
    """One LiDAR sweep: the cloud's columns and a truth row per present agent."""
    lidar, config = world.lidar, world.config
    boxes = world.statics + [box for _, box in present]
    directions_world = world.directions_lidar @ world.T_world_lidar[:3, :3].T
    origin = world.T_world_lidar[:3, 3]
    distance, which = cast_rays(origin, directions_world, boxes, lidar.max_range_m)
    hit = np.isfinite(distance)
    noisy = distance[hit] + rng.normal(0, lidar.range_noise_m, int(hit.sum()))
    points = world.directions_lidar[hit] * noisy[:, None]
    ground_points = origin + directions_world[hit] * distance[hit][:, None]
    owner = which[hit]
    intensity = np.empty(len(owner), np.float32)
    on_ground = owner == -1
    brightness = texture_brightness(
        world.texture, world.texture_to_world, ground_points[on_ground, 0], ground_points[on_ground, 1]
    )
    intensity[on_ground] = 5.0 + 90.0 * brightness**2
    reflect = np.array([box.reflectivity for box in boxes] + [0.0])
    intensity[~on_ground] = 100.0 * reflect[owner[~on_ground]]
    intensity += rng.normal(0, 2.0, len(intensity)).astype(np.float32)
    columns = {
        "x": points[:, 0].astype(np.float32),
        "y": points[:, 1].astype(np.float32),
        "z": points[:, 2].astype(np.float32),
        "intensity": np.clip(intensity, 0, 255).astype(np.float32),
        "ring": world.rings[hit].astype(np.uint16),
        "time": (world.fractions[hit] / lidar.rate_hz).astype(np.float32),
    }
    T_lidar_world = np.linalg.inv(world.T_world_lidar)
    rows = []
    for slot, (agent, box) in enumerate(present):
        mask = owner == len(world.statics) + slot
        center = T_lidar_world @ np.array([box.x, box.y, box.z0 + box.height / 2, 1.0])
        yaw_lidar = box.yaw - np.radians(config.lidar_yaw_deg)
        hits = int(mask.sum())
        rows.append(
            {
                "frame": index,
                "cloud_stamp_ns": log_ns,
                "object_id": agent.identifier,
                "class": agent.kind,
                "class_index": CLASS_INDEX[agent.kind],
                "cx": center[0],
                "cy": center[1],
                "cz": center[2],
                "sx": box.length,
                "sy": box.width,
                "sz": box.height,
                "yaw": float(np.arctan2(np.sin(yaw_lidar), np.cos(yaw_lidar))),
                "hits": hits,
                "hit_cx": float(points[mask, 0].mean()) if hits else np.nan,
                "hit_cy": float(points[mask, 1].mean()) if hits else np.nan,
                "image": int(nearest_image[index]),
            }
        )
    return columns, rows


def _object_table(lidar_rows: list[dict[str, Any]], rendered: dict[int, Any]) -> dict[str, np.ndarray]:
    """<bag>.objects.parquet: each sweep's truth rows with the boxes of its nearest image."""
    rows = []
    for row in lidar_rows:
        stamp, boxes_2d, visible_boxes, visibility = rendered[row["image"]]
        amodal = boxes_2d.get(row["object_id"])
        visible = visible_boxes.get(row["object_id"])
        row = dict(row)
        row["image_stamp_ns"] = stamp
        row["in_image"] = amodal is not None
        for prefix, box in (("", amodal), ("visible_", visible)):
            for key, value in zip(
                ("u0", "v0", "u1", "v1"), box if box is not None else (np.nan,) * 4, strict=True
            ):
                row[prefix + key] = float(value)
        row["visibility"] = float(visibility.get(row["object_id"], 0.0))
        rows.append(row)
    if not rows:
        return {"frame": np.zeros(0, np.int64), "object_id": np.zeros(0, np.int64)}
    return {key: np.array([row[key] for row in rows]) for key in rows[0]}


def _truth_document(world: _World, image_topic: str, images: int) -> dict[str, Any]:
    """<bag>.truth.json: intrinsics, poses, the ground plane, H and the bump's after-state."""
    config, camera = world.config, world.camera
    K, D = camera.intrinsics(), camera.distortion()
    T_camera_lidar = np.linalg.inv(world.T_world_camera) @ world.T_world_lidar
    rotation = world.T_world_lidar[:3, :3]
    translation = world.T_world_lidar[:3, 3]
    plane = np.array(
        [-rotation[2, 0] / rotation[2, 2], -rotation[2, 1] / rotation[2, 2], -translation[2] / rotation[2, 2]]
    )
    T_camera_lidar_bumped = np.linalg.inv(world.T_world_camera_bumped) @ world.T_world_lidar
    return {
        "description": "calibrefine simulator truth; see docs/simulator.md",
        "config": asdict(config),
        "image_width": camera.width,
        "image_height": camera.height,
        "K": K.tolist(),
        "D": D.tolist(),
        "T_camera_lidar": T_camera_lidar.tolist(),
        "T_world_lidar": world.T_world_lidar.tolist(),
        "T_world_camera": world.T_world_camera.tolist(),
        "ground_plane_lidar": {
            "a": plane[0],
            "b": plane[1],
            "c": plane[2],
            "equation": "z = a*x + b*y + c (LiDAR frame, m)",
        },
        "H_pixel_from_lidar_ground": ground_homography(K, T_camera_lidar, plane).tolist(),
        "bump": None
        if config.bump_frame is None
        else {
            "frame": config.bump_frame,
            "deg": config.bump_deg,
            "tilt_deg": config.bump_tilt_deg,
            "T_camera_lidar_after": T_camera_lidar_bumped.tolist(),
            "H_pixel_from_lidar_ground_after": ground_homography(K, T_camera_lidar_bumped, plane).tolist(),
        },
        "topics": {"cloud": "/lidar/points", "image": image_topic, "camera_info": "/camera/camera_info"},
        "sweeps": config.frames,
        "images": images,
    }


def _record(
    world: _World, rng: np.random.Generator, sink: _BagSink, progress: Progress | None
) -> tuple[list[dict[str, Any]], dict[int, Any], int]:
    """Every sweep and image in time order into the bag; (truth rows of the sweeps, the rendered boxes of the
    images nearest a sweep, the image count)."""
    config, camera = world.config, world.camera
    sweep_times = np.arange(config.frames) / config.lidar_rate_hz
    image_count = int(np.floor((world.duration_s - config.camera_phase_s) * config.camera_rate_hz)) + 1
    image_times = config.camera_phase_s + np.arange(max(image_count, 1)) / config.camera_rate_hz
    events = sorted(
        [(t, 0, i) for i, t in enumerate(sweep_times)] + [(t, 1, j) for j, t in enumerate(image_times)]
    )
    base_ns = 1_700_000_000_000_000_000
    bump_time = None if config.bump_frame is None else config.bump_frame / config.lidar_rate_hz
    nearest_image = np.abs(image_times[None, :] - sweep_times[:, None]).argmin(axis=1)
    wanted_images = set(nearest_image.tolist())
    rendered: dict[int, Any] = {}
    lidar_rows: list[dict[str, Any]] = []
    done = 0
    sink.camera_info(base_ns, base_ns, camera.intrinsics(), camera.distortion(), camera.width, camera.height)
    for time, kind, index in events:
        log_ns = base_ns + round(time * 1e9)
        present = agent_boxes(world.agents, time)
        if kind == 0:
            columns, rows = _sweep(world, rng, present, index, log_ns, nearest_image)
            sink.cloud(log_ns, log_ns, columns)
            lidar_rows.extend(rows)
            done += 1
            if progress:
                progress(done, config.frames)
            continue
        bumped = bump_time is not None and time >= bump_time - 1e-9
        T_camera_world = np.linalg.inv(world.T_world_camera_bumped if bumped else world.T_world_camera)
        gain = 1.0 + 0.12 * np.sin(2 * np.pi * time / 17.0) + 0.02 * float(rng.normal())
        frame = world.renderer.render(
            T_camera_world[:3, :3],
            T_camera_world[:3, 3],
            world.statics,
            [(agent.identifier, box) for agent, box in present],
            gain,
            index,
        )
        stamp = log_ns + round(config.clock_offset_s * 1e9)
        sink.image(log_ns, stamp, frame.image, config.jpeg_quality)
        if index in wanted_images:
            rendered[index] = (stamp, frame.boxes, frame.visible_boxes, frame.visibility)
    return lidar_rows, rendered, len(image_times)


def simulate(
    config: SimConfig, out: Path, progress: Progress | None = None, force: bool = False
) -> dict[str, Any]:
    """Simulate `config.frames` sweeps and the camera frames between them into a bag at `out`, with the truth
    files beside it (`truth_paths`)."""
    import shutil

    _check_config(config, out)
    truth_file, objects_file = truth_paths(out)
    written = _writable_out(config, out, force)
    rng = np.random.default_rng(config.seed)
    world = _world(config, rng)
    finished = False
    sink: _BagSink | None = None
    try:
        sink = _BagSink(written, config.bag_format, config.image_format, config.compress)
        lidar_rows, rendered, images = _record(world, rng, sink, progress)
        finished = True
    finally:
        # interrupted or failed (even while the writer was opening): a partial bag must not look valid
        if sink is not None:
            if finished:
                sink.close()
            else:
                with contextlib.suppress(Exception):
                    sink.close()
        if finished and written != out:
            (written / f"{written.name}.mcap").replace(out)
        if written != out and written.exists():
            shutil.rmtree(written)
        if not finished and out.exists():
            shutil.rmtree(out) if out.is_dir() else out.unlink()
    write_table(objects_file, _object_table(lidar_rows, rendered))
    with open(truth_file, "w") as stream:
        json.dump(_truth_document(world, sink.image_topic, images), stream, indent=2)
    return {
        "bag": str(out),
        "truth": str(truth_file),
        "objects": str(objects_file),
        "sweeps": config.frames,
        "images": images,
        "agents": len(world.agents),
    }
