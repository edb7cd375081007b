"""`calib extract`: stream a bag into the work directory as paired frames.

Layout of `<work>/extract/` (documented in docs/artifacts.md):
    frames.parquet   one row per LiDAR sweep paired with an image
    images.bin       image payloads exactly as recorded (JPEG/PNG bytes are not re-encoded)
    clouds.bin       float32 (N, 5) x, y, z [m], intensity, ring per paired sweep, concatenated
    camera_info.json K, D, size from a CameraInfo topic (when the bag has one)
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from calibrefine_cli.config import ExtractConfig
from calibrefine_cli.errors import ArtifactError, BagError, InputError
from calibrefine_cli.io.arrays import PositionalFile
from calibrefine_cli.io.artifacts import atomic_open, read_json, read_table, write_json, write_table
from calibrefine_cli.io.bag import find_topics, iter_messages, open_bag, stamp_ns
from calibrefine_cli.io.images import (
    RAW_ENCODINGS,
    SIXTEEN_BIT,
    SUPPORTED_IMAGES,
    compressed_encoding,
    decode_image,
    sixteen_bit_range,
)
from calibrefine_cli.io.pointcloud import cloud_to_array

Progress = Callable[[int, int], None]


@dataclass(frozen=True)
class PairingStats:
    clouds: int
    images: int
    pairs: int
    dropped: int
    dt_abs_median_s: float
    dt_abs_max_s: float


def pair_stamps(cloud_ns: np.ndarray, image_ns: np.ndarray, offset_s: float, max_dt_s: float) -> np.ndarray:
    """Index of the nearest image (after adding `offset_s`) for each cloud, or -1 beyond `max_dt_s`.

    Args:
        cloud_ns: (C,) int64 header stamps of the sweeps, ns.
        image_ns: (I,) int64 header stamps of the images, ns.
    """
    if image_ns.size == 0:
        return np.full(cloud_ns.shape, -1, np.int64)
    corrected = image_ns + round(offset_s * 1e9)
    order = np.argsort(corrected, kind="stable")
    sorted_stamps = corrected[order]
    position = np.clip(np.searchsorted(sorted_stamps, cloud_ns), 1, max(len(sorted_stamps) - 1, 1))
    left = np.clip(position - 1, 0, len(sorted_stamps) - 1)
    right = np.clip(position, 0, len(sorted_stamps) - 1)
    take_right = np.abs(sorted_stamps[right] - cloud_ns) < np.abs(sorted_stamps[left] - cloud_ns)
    nearest = np.where(take_right, right, left)
    dt = np.abs(sorted_stamps[nearest] - cloud_ns) / 1e9
    return np.where(dt <= max_dt_s, order[nearest], -1).astype(np.int64)


def _image_record(message: Any, msgtype: str, topic: str) -> tuple[bytes, str, int, int]:
    if msgtype.endswith("CompressedImage"):
        return bytes(message.data), compressed_encoding(str(message.format)), 0, 0
    encoding = str(message.encoding).lower()
    if encoding not in RAW_ENCODINGS:
        raise InputError(
            f"topic {topic}: unsupported image encoding '{message.encoding}'; {SUPPORTED_IMAGES}"
        )
    width, height = int(message.width), int(message.height)
    step = int(message.step)
    row_bytes = width * RAW_ENCODINGS[encoding][0]
    data = np.asarray(message.data, np.uint8)
    if step < row_bytes or data.size < step * height:
        raise InputError(
            f"topic {topic}: a {encoding} image message holds {data.size} bytes with step {step}, but "
            f"{width}x{height} needs {row_bytes} bytes per row; the bag may be corrupt"
        )
    if step != row_bytes:
        data = data[: step * height].reshape(height, step)[:, :row_bytes].reshape(-1)
    if encoding in SIXTEEN_BIT and bool(getattr(message, "is_bigendian", 0)):
        data = data[: row_bytes * height].view(">u2").astype("<u2").view(np.uint8)
    return data.tobytes(), encoding, width, height


def compressed_size(payload: bytes, encoding: str, topic: str) -> tuple[int, int]:
    """(width, height) of a JPEG/PNG payload from its header (Pillow reads no pixels); a broken image is an error."""
    import io

    from PIL import Image, UnidentifiedImageError

    try:
        with Image.open(io.BytesIO(payload)) as image:
            return int(image.size[0]), int(image.size[1])
    except (UnidentifiedImageError, OSError) as error:
        raise InputError(
            f"topic {topic}: an image message is not a readable {encoding} ({error}); the bag may be corrupt"
        ) from error


@dataclass
class _Scan:
    """The first pass over a bag: every header stamp of the two topics and the first CameraInfo."""

    clouds: np.ndarray  # (C,) int64 ns
    images: np.ndarray  # (I,) int64 ns
    camera_info: dict[str, Any] | None
    cloud_frame_id: str


def _scan(reader: Any, bag: Path, topics: Any) -> _Scan:
    cloud_stamps: list[int] = []
    image_stamps: list[int] = []
    camera_info: dict[str, Any] | None = None
    cloud_frame_id = ""
    wanted = [topics.image, topics.cloud] + ([topics.camera_info] if topics.camera_info else [])
    for topic, message in iter_messages(reader, bag, wanted):
        if topic == topics.cloud:
            cloud_stamps.append(stamp_ns(message))
            cloud_frame_id = cloud_frame_id or str(message.header.frame_id)
        elif topic == topics.image:
            image_stamps.append(stamp_ns(message))
        elif camera_info is None:
            camera_info = {
                "width": int(message.width),
                "height": int(message.height),
                "K": np.asarray(message.k if hasattr(message, "k") else message.K, float).reshape(3, 3),
                "D": np.asarray(message.d if hasattr(message, "d") else message.D, float),
                "distortion_model": str(message.distortion_model),
                "frame_id": str(message.header.frame_id),
            }
    if not cloud_stamps:
        raise BagError(f"{bag}: topic {topics.cloud} has no messages; the bag holds no LiDAR sweeps")
    if not image_stamps:
        raise BagError(f"{bag}: topic {topics.image} has no messages; the bag holds no images")
    scan = _Scan(
        np.asarray(cloud_stamps, np.int64), np.asarray(image_stamps, np.int64), camera_info, cloud_frame_id
    )
    for topic, stamps in ((topics.cloud, scan.clouds), (topics.image, scan.images)):
        distinct = np.unique(stamps).size
        if stamps.size > 1 and distinct * 2 <= stamps.size:
            raise BagError(
                f"{bag}: topic {topic}: {stamps.size - distinct} of its {stamps.size} messages repeat another's "
                f"header stamp (first {int(stamps[0])} ns); sweeps and images are paired by header stamp, so the "
                "driver must stamp each message with its capture time: fix the stamps and re-record"
            )
    return scan


def _paired_clouds(bag: Path, scan: _Scan, config: ExtractConfig) -> tuple[np.ndarray, np.ndarray]:
    """(the paired cloud indices (F,), each cloud's nearest image index or -1 (C,)); an error when none pairs."""
    clouds, images = scan.clouds, scan.images
    nearest = pair_stamps(clouds, images, config.time_offset_s, config.max_dt_s)
    paired = np.flatnonzero(nearest >= 0)
    if config.max_frames is not None:
        paired = paired[: config.max_frames]
    if paired.size == 0:
        gap = float(np.min(np.abs(images[:, None] + config.time_offset_s * 1e9 - clouds[None, :])) / 1e9)
        raise BagError(
            f"{bag}: no sweep has an image within --max-dt {config.max_dt_s} s (nearest gap {gap:.3f} s); "
            "raise --max-dt or correct the clock with --time-offset"
        )
    return paired, nearest


@dataclass
class _Blobs:
    """Where each frame's image and cloud landed in images.bin / clouds.bin."""

    image_slot: dict[int, tuple[int, int, str, int, int]] = field(
        default_factory=dict
    )  # offset, size, enc, w, h
    cloud_slot: dict[int, tuple[int, int, int]] = field(default_factory=dict)  # offset, points, dropped
    grey_samples: list[np.ndarray] = field(default_factory=list)  # 16-bit pixel samples


def _copy_frames(
    reader: Any,
    bag: Path,
    topics: Any,
    out_dir: Path,
    paired: np.ndarray,
    nearest: np.ndarray,
    progress: Progress | None,
) -> _Blobs:
    """The second pass: the paired sweeps (float32 points) and images (as recorded) into the blob files."""
    wanted_images: dict[int, list[int]] = {int(nearest[index]): [] for index in paired}
    for frame, paired_index in enumerate(paired):
        wanted_images[int(nearest[paired_index])].append(frame)
    frame_of_cloud = {int(paired_index): frame for frame, paired_index in enumerate(paired)}
    blobs = _Blobs()
    cloud_index = image_index = -1
    image_position = cloud_position = done = 0
    with (
        atomic_open(out_dir / "images.bin") as image_stream,
        atomic_open(out_dir / "clouds.bin") as cloud_stream,
    ):
        for topic, message in iter_messages(reader, bag, [topics.image, topics.cloud]):
            if topic == topics.cloud:
                cloud_index += 1
                cloud_frame = frame_of_cloud.get(cloud_index)
                if cloud_frame is None:
                    continue
                try:
                    points, dropped = cloud_to_array(message)
                except InputError as error:
                    raise BagError(f"{bag}: topic {topics.cloud}, message {cloud_index}: {error}") from error
                cloud_stream.write(points.astype(np.float32).tobytes())
                blobs.cloud_slot[cloud_frame] = (cloud_position, points.shape[0], dropped)
                cloud_position += points.shape[0]
                done += 1
                if progress:
                    progress(done, int(paired.size))
                continue
            image_index += 1
            frames = wanted_images.get(image_index)
            if not frames:
                continue
            payload, encoding, width, height = _image_record(message, topics.image_type, topics.image)
            if width == 0:
                width, height = compressed_size(payload, encoding, topics.image)
            image_stream.write(payload)
            if encoding in SIXTEEN_BIT:  # every 32nd pixel each way, for the bag's 8-bit map
                counts = np.frombuffer(payload, "<u2", width * height).reshape(height, width)
                blobs.grey_samples.append(counts[::32, ::32].ravel())
            for frame in frames:
                blobs.image_slot[frame] = (image_position, len(payload), encoding, width, height)
            image_position += len(payload)
    return blobs


def _frames_table(
    scan: _Scan, paired: np.ndarray, nearest: np.ndarray, dt: np.ndarray, blobs: _Blobs
) -> dict[str, np.ndarray]:
    """frames.parquet: per frame its stamps, stamp gap and where its image and cloud are stored."""
    count = int(paired.size)
    image, cloud = blobs.image_slot, blobs.cloud_slot
    columns = {
        "frame": np.arange(count, dtype=np.int64),
        "cloud_stamp_ns": scan.clouds[paired],
        "image_stamp_ns": scan.images[nearest[paired]],
        "dt_s": dt.astype(np.float64),
        "image_offset": np.array([image[f][0] for f in range(count)], np.int64),
        "image_size": np.array([image[f][1] for f in range(count)], np.int64),
        "image_encoding": np.array([image[f][2] for f in range(count)]),
        "image_width": np.array([image[f][3] for f in range(count)], np.int64),
        "image_height": np.array([image[f][4] for f in range(count)], np.int64),
        "cloud_offset": np.array([cloud[f][0] for f in range(count)], np.int64),
        "cloud_points": np.array([cloud[f][1] for f in range(count)], np.int64),
        "cloud_nonfinite_dropped": np.array([cloud[f][2] for f in range(count)], np.int64),
    }
    samples = blobs.grey_samples
    grey_range = sixteen_bit_range(np.concatenate(samples)) if samples else (np.nan, np.nan)
    columns["image_grey_low"] = np.full(count, grey_range[0], np.float64)
    columns["image_grey_high"] = np.full(count, grey_range[1], np.float64)
    return columns


def extract_bag(
    bag: Path, out_dir: Path, config: ExtractConfig, progress: Progress | None = None
) -> dict[str, Any]:
    """Pair the bag's sweeps with images and write the extract artifacts; returns counts and stats."""
    with open_bag(bag) as reader:
        topics = find_topics(reader, bag, config.image_topic, config.cloud_topic)
        scan = _scan(reader, bag, topics)
        paired, nearest = _paired_clouds(bag, scan, config)
        dt = (scan.images[nearest[paired]] + round(config.time_offset_s * 1e9) - scan.clouds[paired]) / 1e9
        blobs = _copy_frames(reader, bag, topics, out_dir, paired, nearest, progress)
    count = int(paired.size)
    missing = [
        frame for frame in range(count) if frame not in blobs.image_slot or frame not in blobs.cloud_slot
    ]
    if missing:
        raise BagError(
            f"{bag}: {len(missing)} paired messages could not be read back; the bag may be corrupt"
        )
    columns = _frames_table(scan, paired, nearest, dt, blobs)
    write_table(out_dir / "frames.parquet", columns)
    if scan.camera_info is not None:
        write_json(out_dir / "camera_info.json", scan.camera_info)
    elif (out_dir / "camera_info.json").exists():
        (out_dir / "camera_info.json").unlink()
    stats = PairingStats(
        clouds=int(scan.clouds.size),
        images=int(scan.images.size),
        pairs=count,
        dropped=int(scan.clouds.size - np.count_nonzero(nearest >= 0)),
        dt_abs_median_s=float(np.median(np.abs(dt))),
        dt_abs_max_s=float(np.max(np.abs(dt))),
    )
    return {
        "topics": {"image": topics.image, "cloud": topics.cloud, "camera_info": topics.camera_info},
        "pairing": stats.__dict__,
        "nonfinite_points_dropped": int(columns["cloud_nonfinite_dropped"].sum()),
        "frames": count,
        "cloud_frame_id": scan.cloud_frame_id,
    }


class FrameStore:
    """Random access to the extracted frames: each image or cloud is read from its blob when asked for
    (positional reads, not memory maps, so a long bag's frames stay in the page cache, not in the process)."""

    def __init__(self, extract_dir: Path) -> None:
        self.directory = extract_dir
        self.table = read_table(extract_dir / "frames.parquet")
        # a pooled work dir (several captures of one site) keeps each capture's blobs where they are
        sources = capture_sources(extract_dir)
        self._images = [_open_blob(source / "images.bin") for source in sources]
        self._clouds = [_open_blob(source / "clouds.bin") for source in sources]
        self._capture = np.asarray(self.table.get("capture", np.zeros(len(self.table["frame"]), np.int64)))
        self._check_blobs(sources)
        info_path = sources[0] / "camera_info.json"
        self.camera_info = read_json(info_path) if info_path.exists() else None

    def _check_blobs(self, sources: list[Path]) -> None:
        """An ArtifactError when a blob is shorter than the frame table says (truncated after extract)."""
        for index, source in enumerate(sources):
            rows = self._capture == index
            if not rows.any():
                continue
            image_end = int((self.table["image_offset"][rows] + self.table["image_size"][rows]).max())
            cloud_end = int((self.table["cloud_offset"][rows] + self.table["cloud_points"][rows]).max()) * 20
            for name, blob, end in (
                ("images.bin", self._images[index], image_end),
                ("clouds.bin", self._clouds[index], cloud_end),
            ):
                if blob.size() < end:
                    raise ArtifactError(
                        f"{source / name}: {blob.size()} bytes, but its frame table needs {end}; the file was "
                        "truncated after extract: rerun `calib extract --force`"
                    )

    def __len__(self) -> int:
        return int(self.table["frame"].shape[0])

    @property
    def image_size(self) -> tuple[int, int]:
        """(width, height) of the first frame, pixels."""
        return int(self.table["image_width"][0]), int(self.table["image_height"][0])

    def image_bytes(self, frame: int) -> bytes:
        start = int(self.table["image_offset"][frame])
        images = self._images[int(self._capture[frame])]
        return images.read(start, int(self.table["image_size"][frame]))

    def image(self, frame: int, reduction: int = 1) -> np.ndarray:
        """(H, W, 3) uint8 BGR; with `reduction` 2, 4 or 8, about that many times smaller per side."""
        encoding = str(self.table["image_encoding"][frame])
        grey_range = None
        if encoding in SIXTEEN_BIT:
            grey_range = (
                float(self.table["image_grey_low"][frame]),
                float(self.table["image_grey_high"][frame]),
            )
        return decode_image(
            self.image_bytes(frame),
            encoding,
            int(self.table["image_width"][frame]),
            int(self.table["image_height"][frame]),
            reduction,
            grey_range,
        )

    def cloud(self, frame: int) -> np.ndarray:
        """(N, 5) float32: x, y, z [m], intensity, ring."""
        start = int(self.table["cloud_offset"][frame]) * 20
        count = int(self.table["cloud_points"][frame])
        if count == 0:
            return np.zeros((0, 5), np.float32)
        clouds = self._clouds[int(self._capture[frame])]
        return np.frombuffer(clouds.read(start, count * 20), np.float32).reshape(count, 5)


CAPTURES_FILE = "captures.json"  # in a pooled extract dir: {"extract_dirs": [...]}, one per capture


def capture_sources(extract_dir: Path) -> list[Path]:
    """The extract dirs whose blobs a frame table's `capture` column indexes: the dir itself, or the captures
    a pooled dir lists."""
    listing = extract_dir / CAPTURES_FILE
    if not listing.is_file():
        return [extract_dir]
    return [Path(entry) for entry in read_json(listing)["extract_dirs"]]


def _open_blob(path: Path) -> PositionalFile:
    if not path.exists():
        raise InputError(f"{path}: missing; run `calib extract` first")
    return PositionalFile(path)
