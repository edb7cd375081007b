"""Reading ROS1 .bag, ROS2 .db3 and .mcap logs (file or bag folder) through rosbags' AnyReader."""

from __future__ import annotations

import contextlib
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from calibrefine_cli.errors import BagError, TopicError

IMAGE_TYPES = ("sensor_msgs/msg/Image", "sensor_msgs/msg/CompressedImage")
CLOUD_TYPES = ("sensor_msgs/msg/PointCloud2",)
CAMERA_INFO_TYPES = ("sensor_msgs/msg/CameraInfo",)
BAG_SUFFIXES = (".bag", ".db3", ".mcap")


@dataclass(frozen=True)
class Topics:
    image: str
    image_type: str
    cloud: str
    camera_info: str | None


def _typestore(path: Path) -> Any:
    from rosbags.typesys import Stores, get_typestore

    ros1 = path.suffix == ".bag"
    return get_typestore(Stores.ROS1_NOETIC if ros1 else Stores.ROS2_HUMBLE)


def is_bag_folder(path: Path) -> bool:
    """A ROS2 bag folder: a folder with its metadata.yaml (what rosbags needs to read the .db3 or .mcap in it)."""
    return path.is_dir() and (path / "metadata.yaml").is_file()


def bags_in(folder: Path) -> list[Path]:
    """The bags under `folder`, sorted: ROS2 bag folders (not looked into) and .bag and .mcap files, at any depth.
    Hidden entries and work directories (`*.calib`) are skipped; a linked folder that is no bag is not looked into
    (a link to a folder above would never end)."""
    found: list[Path] = []
    for entry in sorted(folder.iterdir()):
        if entry.name.startswith(".") or entry.name.endswith(".calib"):
            continue
        if is_bag_folder(entry):
            found.append(entry)
        elif entry.is_dir() and not entry.is_symlink():
            found.extend(bags_in(entry))
        elif entry.suffix in (".bag", ".mcap") and entry.is_file():
            found.append(entry)
    return found


def check_bag_path(path: Path) -> None:
    """Raise a BagError unless `path` looks like a bag file or a ROS2 bag folder."""
    if not path.exists():
        raise BagError(f"{path}: no such file or folder; pass a .bag, .db3 or .mcap log or a ROS2 bag folder")
    if path.is_dir():
        if is_bag_folder(path):
            return
        inside = bags_in(path)
        if not inside:
            raise BagError(f"{path}: folder holds no metadata.yaml and no bag; is it a ROS2 bag folder?")
        names = ", ".join(str(bag.relative_to(path)) for bag in inside[:3]) + (
            ", ..." if len(inside) > 3 else ""
        )
        raise BagError(
            f"{path}: a folder of {len(inside)} bag{'s' if len(inside) > 1 else ''} ({names}), not one ROS2 bag "
            "folder (no metadata.yaml); "
            f"pass one of them, or calibrate them all with `calib batch {path} --out DIR`"
        )
    if path.suffix not in BAG_SUFFIXES:
        raise BagError(f"{path}: not a bag (expected .bag, .db3 or .mcap, or a ROS2 bag folder)")
    if path.stat().st_size == 0:
        raise BagError(f"{path}: empty file; re-record or re-copy the bag")


@contextlib.contextmanager
def open_bag(path: Path) -> Iterator[Any]:
    """Open any ROS log with AnyReader; every reader failure becomes one BagError line."""
    from rosbags.highlevel import AnyReader

    check_bag_path(path)
    try:
        reader = AnyReader([path], default_typestore=_typestore(path))
        reader.open()
    except Exception as error:
        raise BagError(
            f"{path}: cannot open as a ROS bag ({_short(error)}); the file may be truncated or corrupt"
        ) from error
    try:
        yield reader
    finally:
        with contextlib.suppress(Exception):
            reader.close()


def _short(error: BaseException) -> str:
    text = str(error).strip().splitlines()[0] if str(error).strip() else type(error).__name__
    return text[:200]


def topic_listing(reader: Any) -> str:
    items = sorted({(c.topic, c.msgtype) for c in reader.connections})
    return ", ".join(f"{topic} [{msgtype}]" for topic, msgtype in items) or "none"


def find_topics(reader: Any, path: Path, image_topic: str | None, cloud_topic: str | None) -> Topics:
    """Pick the image and cloud topics by type (or check the user's choice); list topics on failure."""
    by_topic: dict[str, str] = {c.topic: c.msgtype for c in reader.connections}
    if not by_topic:
        raise BagError(f"{path}: the bag holds no topics; it is empty")

    def pick(requested: str | None, types: tuple[str, ...], what: str, option: str) -> str:
        if requested is not None:
            if requested not in by_topic:
                raise TopicError(f"{path}: no topic '{requested}'; topics: {topic_listing(reader)}")
            if by_topic[requested] not in types:
                raise TopicError(
                    f"{path}: topic '{requested}' is {by_topic[requested]}, not {' or '.join(types)}; "
                    f"topics: {topic_listing(reader)}"
                )
            return requested
        found = sorted(topic for topic, msgtype in by_topic.items() if msgtype in types)
        if not found:
            raise TopicError(
                f"{path}: no {what} topic ({' or '.join(types)}); topics: {topic_listing(reader)}"
            )
        if len(found) > 1:
            raise TopicError(f"{path}: several {what} topics ({', '.join(found)}); choose one with {option}")
        return found[0]

    image = pick(image_topic, IMAGE_TYPES, "image", "--image-topic")
    cloud = pick(cloud_topic, CLOUD_TYPES, "point cloud", "--cloud-topic")
    info = sorted(topic for topic, msgtype in by_topic.items() if msgtype in CAMERA_INFO_TYPES)
    return Topics(image, by_topic[image], cloud, info[0] if info else None)


def stamp_ns(message: Any) -> int:
    """Header stamp in integer nanoseconds (ROS1 and ROS2 headers)."""
    stamp = message.header.stamp
    seconds = getattr(stamp, "sec", None)
    if seconds is None:
        seconds = stamp.secs
        nanoseconds = stamp.nsecs
    else:
        nanoseconds = stamp.nanosec
    return int(seconds) * 1_000_000_000 + int(nanoseconds)


def iter_messages(reader: Any, path: Path, topics: list[str]) -> Iterator[tuple[str, Any]]:
    """Yield (topic, deserialized message) in log order; a corrupt record becomes one BagError line."""
    connections = [c for c in reader.connections if c.topic in topics]
    iterator = reader.messages(connections=connections)
    while True:
        try:
            connection, _, raw = next(iterator)
            message = reader.deserialize(raw, connection.msgtype)
        except StopIteration:
            return
        except Exception as error:
            raise BagError(
                f"{path}: unreadable record ({_short(error)}); the bag may be truncated or corrupt"
            ) from error
        yield connection.topic, message
