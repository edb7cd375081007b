import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from calibrefine_cli.config import Config, ExtractConfig
from calibrefine_cli.io.artifacts import read_table
from calibrefine_cli.io.extract import FrameStore, extract_bag, pair_stamps
from calibrefine_cli.pipeline import run_extract
from tests.conftest import make_bag


def calib(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "calibrefine_cli.cli.app", *args], capture_output=True, text=True, timeout=300
    )


@pytest.mark.parametrize(
    "bag_format, image_format",
    [("mcap", "jpeg"), ("db3", "bgr8"), ("bag", "rgb8"), ("mcap", "png"), ("mcap", "yuv422")],
)
def test_simulate_extract_round_trip(tmp_path: Path, bag_format: str, image_format: str) -> None:
    name = "ros1.bag" if bag_format == "bag" else "bag"
    bag = make_bag(tmp_path, name, bag_format=bag_format, image_format=image_format, frames=5)
    counts = extract_bag(bag, tmp_path / "extract", ExtractConfig())
    assert counts["frames"] == 5
    store = FrameStore(tmp_path / "extract")
    image = store.image(2)
    assert image.shape == (360, 640, 3)
    assert store.cloud(2).shape[1] == 5 and len(store.cloud(2)) > 1000
    table = read_table(tmp_path / "extract" / "frames.parquet")
    assert np.all(np.abs(table["dt_s"]) < 0.04)


def test_raw_encodings_decode_to_the_same_picture(tmp_path: Path) -> None:
    """The simulator's frames written as bgra8, mono8 and yuv422 (UYVY) decode to its bgr8 frames: exactly for
    bgra8, to their gray for mono8, and within the video-range rounding and shared chroma of yuv422."""
    import cv2

    images = {}
    for encoding in ("bgr8", "bgra8", "mono8", "yuv422"):
        bag = make_bag(tmp_path, encoding, bag_format="mcap", image_format=encoding, frames=3)
        extract_bag(bag, tmp_path / f"extract_{encoding}", ExtractConfig())
        images[encoding] = FrameStore(tmp_path / f"extract_{encoding}").image(1).astype(np.int64)
    reference = images["bgr8"]
    assert np.array_equal(images["bgra8"], reference)
    gray = cv2.cvtColor(reference.astype(np.uint8), cv2.COLOR_BGR2GRAY)
    assert np.array_equal(images["mono8"], np.repeat(gray[:, :, None], 3, axis=2))
    difference = np.abs(images["yuv422"] - reference)
    assert difference.mean() < 2.5 and np.percentile(difference, 99) < 12


def test_a_sixteen_bit_camera_decodes_to_its_grey_on_one_scale_for_the_bag(tmp_path: Path) -> None:
    """A mono16 bag (thermal-like counts 7000 + 12 x grey) decodes to a linear map of its mono8 twin's grey with one
    scale for every frame, spread over most of 0..255."""
    images = {}
    for encoding in ("mono8", "mono16"):
        bag = make_bag(tmp_path, encoding, image_format=encoding, frames=4)
        extract_bag(bag, tmp_path / f"extract_{encoding}", ExtractConfig())
        store = FrameStore(tmp_path / f"extract_{encoding}")
        images[encoding] = np.stack([store.image(frame)[:, :, 0] for frame in range(4)]).astype(np.float64)
    grey, mapped = images["mono8"].ravel(), images["mono16"].ravel()
    slope, offset = np.polyfit(grey, mapped, 1)
    assert np.abs(mapped - (slope * grey + offset)).max() <= 1.0  # one map for all four frames
    assert mapped.max() - mapped.min() > 180  # not squeezed into a few grey levels


def test_big_endian_sixteen_bit_images_are_stored_little_endian() -> None:
    from types import SimpleNamespace

    from calibrefine_cli.io.extract import _image_record
    from calibrefine_cli.io.images import decode_image, sixteen_bit_range

    counts = np.array([[1000, 2000, 3000], [4000, 5000, 6000]], np.uint16)
    message = SimpleNamespace(
        encoding="16UC1",
        width=3,
        height=2,
        step=6,
        is_bigendian=1,
        data=counts.astype(">u2").view(np.uint8).ravel(),
    )
    payload, encoding, width, height = _image_record(message, "sensor_msgs/msg/Image", "/thermal")
    assert np.array_equal(np.frombuffer(payload, "<u2").reshape(2, 3), counts)
    image = decode_image(payload, encoding, width, height, grey_range=(1000.0, 6000.0))
    assert image[:, :, 0].tolist() == [[0, 51, 102], [153, 204, 255]]
    low, high = sixteen_bit_range(counts.ravel())
    assert low < 1000 and high > 6000  # widened beyond the sampled span


def test_yuv_layouts_decode_reference_colors() -> None:
    """BT.601 video-range values of pure red, green and blue, packed by hand as UYVY and YUYV, decode to them."""
    from calibrefine_cli.io.images import decode_image

    colors = {
        (0, 0, 255): (81, 90, 240),
        (0, 255, 0): (145, 54, 34),
        (255, 0, 0): (41, 240, 110),
    }  # BGR: Y, U, V
    for bgr, (y, u, v) in colors.items():
        uyvy = np.array([u, y, v, y] * 8, np.uint8)  # 4 x 4 pixels
        yuyv = np.array([y, u, y, v] * 8, np.uint8)
        for encoding, payload in (("yuv422", uyvy), ("uyvy", uyvy), ("yuv422_yuy2", yuyv), ("yuyv", yuyv)):
            image = decode_image(payload.tobytes(), encoding, 4, 4)
            assert image.shape == (4, 4, 3)
            assert np.abs(image.astype(int) - np.array(bgr)).max() <= 3, (encoding, bgr, image[0, 0])


def test_image_messages_strip_row_padding_and_reject_bad_ones() -> None:
    """A padded row step is cut to the pixels; a short buffer, an odd-width yuv422 image and an encoding that is
    not read each give one clear error naming the topic."""
    from types import SimpleNamespace

    from calibrefine_cli.errors import InputError
    from calibrefine_cli.io.extract import _image_record
    from calibrefine_cli.io.images import decode_image

    pixels = np.arange(3 * 5 * 4, dtype=np.uint8).reshape(3, 5, 4)
    padded = np.zeros((3, 24), np.uint8)
    padded[:, :20] = pixels.reshape(3, 20)

    def message(encoding: str, data: np.ndarray, width: int = 5, step: int = 24) -> SimpleNamespace:
        return SimpleNamespace(encoding=encoding, width=width, height=3, step=step, data=data.reshape(-1))

    payload, encoding, width, height = _image_record(
        message("BGRA8", padded), "sensor_msgs/msg/Image", "/cam"
    )
    assert (encoding, width, height) == ("bgra8", 5, 3)
    assert np.array_equal(decode_image(payload, encoding, width, height), pixels[:, :, :3])
    with pytest.raises(InputError, match=r"/cam.*may be corrupt"):
        _image_record(message("bgra8", padded[:2]), "sensor_msgs/msg/Image", "/cam")
    with pytest.raises(InputError, match=r"/cam: unsupported image encoding '32FC1'.*republish"):
        _image_record(message("32FC1", padded), "sensor_msgs/msg/Image", "/cam")
    with pytest.raises(InputError, match="even width"):
        decode_image(np.zeros(30, np.uint8).tobytes(), "yuv422", 5, 3)


def test_clock_offset_is_corrected_by_time_offset(tmp_path: Path) -> None:
    bag = make_bag(tmp_path, "offset", clock_offset_s=3.2, frames=8)
    failing = calib("extract", str(bag), "--work", str(tmp_path / "w1"), "-q")
    assert failing.returncode == 2 and "--time-offset" in failing.stderr
    counts = extract_bag(bag, tmp_path / "w2", ExtractConfig(time_offset_s=-3.2))
    assert counts["frames"] == 8 and counts["pairing"]["dt_abs_max_s"] < 0.04


def test_pairing_nearest_within_max_dt() -> None:
    clouds = np.array([0, 100, 200], np.int64) * 1_000_000
    images = np.array([5, 140, 400], np.int64) * 1_000_000
    assert pair_stamps(clouds, images, 0.0, 0.05).tolist() == [0, 1, -1]


def test_caching_skips_current_and_reruns_changed(small_bag: Path, tmp_path: Path) -> None:
    first = run_extract(small_bag, tmp_path, Config())
    second = run_extract(small_bag, tmp_path, Config())
    assert not first.skipped and second.skipped
    changed = Config(extract=ExtractConfig(max_frames=5))
    third = run_extract(small_bag, tmp_path, changed)
    assert not third.skipped and third.manifest["counts"]["frames"] == 5


def test_another_bag_in_the_work_dir_needs_force(small_bag: Path, tmp_path: Path) -> None:
    run_extract(small_bag, tmp_path / "w", Config())
    other = make_bag(tmp_path, "other", seed=9, frames=4)
    result = calib("extract", str(other), "--work", str(tmp_path / "w"), "-q")
    assert result.returncode == 2 and "--force" in result.stderr
    assert calib("extract", str(other), "--work", str(tmp_path / "w"), "-q", "--force").returncode == 0


@pytest.mark.parametrize("case", ["not_a_bag", "truncated", "empty", "missing_topic"])
def test_bad_inputs_exit_2_with_one_line(small_bag: Path, tmp_path: Path, case: str) -> None:
    if case == "not_a_bag":
        path = tmp_path / "notes.txt"
        path.write_text("hello")
        args = [str(path)]
    elif case == "truncated":
        source = next(small_bag.glob("*.mcap"))
        path = tmp_path / "cut.mcap"
        path.write_bytes(source.read_bytes()[: source.stat().st_size // 3])
        args = [str(path)]
    elif case == "empty":
        path = tmp_path / "empty.mcap"
        path.write_bytes(b"")
        args = [str(path)]
    else:
        args = [str(small_bag), "--image-topic", "/nope"]
    result = calib("extract", *args, "--work", str(tmp_path / "w"), "-q")
    assert result.returncode == 2
    assert "Traceback" not in result.stderr
    assert result.stderr.strip().startswith("error:")
    assert not (tmp_path / "w" / "extract" / "manifest.json").exists()
    if case == "missing_topic":
        assert "/camera/image/compressed" in result.stderr  # the listing of existing topics


def test_unwritable_work_dir(small_bag: Path, tmp_path: Path) -> None:
    blocker = tmp_path / "file"
    blocker.write_text("x")
    result = calib("extract", str(small_bag), "--work", str(blocker / "sub"), "-q")
    assert result.returncode == 2 and "Traceback" not in result.stderr


def test_reduced_decode_matches_a_resized_full_decode() -> None:
    import cv2

    from calibrefine_cli.io.images import decode_image

    rng = np.random.default_rng(0)
    image = cv2.GaussianBlur(rng.integers(0, 255, (361, 641, 3), dtype=np.uint8), (9, 9), 3)
    encoded = cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, 95])[1].tobytes()
    for encoding, payload in (("jpeg", encoded), ("bgr8", image.tobytes())):
        full = decode_image(payload, encoding, 641, 361)
        half = decode_image(payload, encoding, 641, 361, reduction=2)
        assert half.shape == (181, 321, 3)  # ceil(size / 2)
        resized = cv2.resize(full, (321, 181), interpolation=cv2.INTER_AREA)
        assert np.abs(half.astype(int) - resized.astype(int)).mean() < 3.0
    with pytest.raises(ValueError):
        decode_image(encoded, "jpeg", reduction=3)
