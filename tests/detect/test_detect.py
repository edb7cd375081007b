import subprocess
import sys
from pathlib import Path

import numpy as np

from calibrefine_cli.config import Config, LidarDetectConfig
from calibrefine_cli.detect.lidar import cluster_points
from calibrefine_cli.io.artifacts import read_table
from calibrefine_cli.pipeline import run_detect, run_extract
from calibrefine_cli.truth.detections import score_detections
from calibrefine_cli.truth.evaluate import truth_frames
from tests.conftest import run_calib


def test_background_detection_finds_moving_objects_not_structures(small_bag: Path, tmp_path: Path) -> None:
    run_extract(small_bag, tmp_path, Config())
    run_detect(tmp_path, Config())
    camera = read_table(tmp_path / "detect" / "camera.parquet")
    lidar = read_table(tmp_path / "detect" / "lidar.parquet")
    truth = truth_frames(tmp_path, small_bag.parent / "small.objects.parquet")
    score = score_detections(camera, lidar, truth)
    # small 640x360 / 16-channel bag of 24 frames (2.4 s): slow objects stay in the median background,
    # so the camera bounds are far below the 1080p / 300-frame figures reported in docs/results.md
    assert score.lidar_recall > 0.8 and score.lidar_precision > 0.8
    assert score.camera_recall > 0.2 and score.camera_precision > 0.4


def test_empty_and_static_frames_give_empty_tables() -> None:
    rng = np.random.default_rng(0)
    empty = cluster_points(np.zeros((0, 5), np.float32), LidarDetectConfig(), rng)
    assert len(empty.counts) == 0 and empty.samples.shape == (0, 128, 4)


def test_imported_detections_land_on_their_frames(small_bag: Path, tmp_path: Path) -> None:
    run_extract(small_bag, tmp_path, Config())
    frames = read_table(tmp_path / "extract" / "frames.parquet")
    stamps = frames["image_stamp_ns"]
    csv = tmp_path / "boxes.csv"
    csv.write_text(
        "stamp_ns,x0,y0,x1,y1,label\n"
        + f"{stamps[3]},10,20,60,90,car\n{stamps[3]},100,100,150,160,bus\n{stamps[7]},5,5,40,40,car\n123,1,1,5,5,car\n"
    )
    result = subprocess.run(
        [
            sys.executable,
            "-m",
            "calibrefine_cli.cli.app",
            "detect",
            "--work",
            str(tmp_path),
            "--camera-detections",
            str(csv),
            "-q",
            "--json",
        ],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert result.returncode == 0, result.stderr
    camera = read_table(tmp_path / "detect" / "camera.parquet")
    assert camera["frame"].tolist() == [3, 3, 7]
    assert '"camera": 1' in result.stdout  # the row with no frame is reported


def test_bad_import_file_exits_2(small_bag: Path, tmp_path: Path) -> None:
    run_extract(small_bag, tmp_path, Config())
    csv = tmp_path / "bad.csv"
    csv.write_text("stamp_ns,x0,y0\n1,2,3\n")
    result = subprocess.run(
        [
            sys.executable,
            "-m",
            "calibrefine_cli.cli.app",
            "detect",
            "--work",
            str(tmp_path),
            "--camera-detections",
            str(csv),
            "-q",
        ],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert result.returncode == 2 and "missing column" in result.stderr and "Traceback" not in result.stderr


def test_lidar_worker_process_gives_the_same_tables_as_one_process(small_bag: Path, tmp_path: Path) -> None:
    import dataclasses

    run_extract(small_bag, tmp_path, Config())
    tables = []
    for parallel_min_frames in (-1, 0):  # one process; LiDAR in the worker process
        config = Config(
            lidar=dataclasses.replace(LidarDetectConfig(), parallel_min_frames=parallel_min_frames)
        )
        result = run_detect(tmp_path, config, force=True)
        assert result.manifest["counts"]["lidar_worker_process"] == (parallel_min_frames == 0)
        lidar = read_table(tmp_path / "detect" / "lidar.parquet")
        points = np.load(tmp_path / "detect" / "points.npy")
        tables.append((lidar, points))
    (one, one_points), (two, two_points) = tables
    assert len(one["frame"]) > 0
    for column in ("frame", "x", "y", "fx", "fy", "points"):
        np.testing.assert_array_equal(one[column], two[column])
    np.testing.assert_array_equal(one_points, two_points)


def test_lidar_worker_error_reaches_the_user_as_one_line(tmp_path: Path) -> None:
    from tests.bags import handmade_bag

    stamps = [2_000_000_000 + i * 100_000_000 for i in range(20)]
    bag = handmade_bag(tmp_path / "no_points", stamps, stamps, points=0)  # every sweep empty
    work = tmp_path / "w"
    assert run_calib("extract", str(bag), "--work", str(work), "-q").returncode == 0
    config = tmp_path / "site.yaml"
    config.write_text("lidar:\n  parallel_min_frames: 0\n")  # LiDAR detection in the worker process
    result = run_calib("--config", str(config), "detect", "--work", str(work), "-q")
    assert result.returncode == 2 and "Traceback" not in result.stderr, result.stderr
    assert "LiDAR sweep" in result.stderr and len(result.stderr.strip().splitlines()) == 1


def test_nan_percentile_matches_numpy() -> None:
    import warnings

    from calibrefine_cli.detect.lidar import nan_percentile

    rng = np.random.default_rng(3)
    stack = rng.random((17, 4, 50)).astype(np.float32)
    stack[rng.random(stack.shape) < 0.4] = np.nan
    stack[:, 0, 0] = np.nan  # a cell with no value at all
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        expected = np.nanpercentile(stack, 90, axis=0)
    np.testing.assert_allclose(nan_percentile(stack, 90.0), expected, rtol=1e-6, equal_nan=True)


def test_background_of_a_spot_traffic_covers_most_of_the_time_is_the_free_road() -> None:
    """40 frames of a light grey road; a patch of it is covered in 60 % of them by vehicles of random colours (a
    queue at a stop line), most of them darker than the road. The median there is a vehicle mixture; the traffic-robust background gives the road back, within noise, and is the
    median itself wherever the road is seen in most frames."""
    from calibrefine_cli.detect.camera import temporal_median, traffic_robust_background

    rng = np.random.default_rng(4)
    road = np.array([195, 200, 205], np.float64)
    frames = np.clip(road + rng.normal(0, 2.0, (40, 60, 80, 3)), 0, 255)
    covered = rng.permutation(40)[:24]
    for frame in covered:
        frames[frame, 20:40, 30:60] = rng.integers(0, 256, 3)  # one vehicle colour per frame
    frames = frames.astype(np.uint8)
    background = traffic_robust_background(frames).astype(np.float64)
    median = temporal_median(frames).astype(np.float64)
    patch = (slice(20, 40), slice(30, 60))
    assert np.abs(background[patch] - road).max() <= 4
    assert np.abs(median[patch] - road).max(axis=-1).mean() > 8  # what the plain median gave
    free = np.ones((60, 80), bool)
    free[patch] = False
    assert np.array_equal(background[free], median[free].astype(np.uint8))
    assert np.array_equal(traffic_robust_background(frames, support=0.0), median.astype(np.uint8))


def test_temporal_median_matches_numpy() -> None:
    from calibrefine_cli.detect.camera import temporal_median

    rng = np.random.default_rng(5)
    frames = rng.integers(0, 256, (12, 37, 23, 3), dtype=np.uint8)  # 37 rows: bands of unequal height
    np.testing.assert_array_equal(temporal_median(frames), np.median(frames, axis=0))
    np.testing.assert_array_equal(temporal_median(frames[:, :1]), np.median(frames[:, :1], axis=0))


def test_middle_value_is_numpys_median_to_the_bit() -> None:
    from calibrefine_cli.detect.lidar import middle_value

    rng = np.random.default_rng(6)
    dtypes: tuple[type[np.floating], ...] = (np.float32, np.float64)
    for dtype in dtypes:
        for count in (1, 2, 3, 8, 9, 255, 256, 1001):
            for _ in range(20):
                values: np.ndarray = (rng.standard_normal(count) * 10 ** rng.uniform(-3, 3)).astype(dtype)
                if rng.random() < 0.3:
                    values = np.round(values, 1)  # ties
                median = middle_value(values)
                assert median.dtype == dtype and median == np.median(values), (dtype, count)


def test_connected_components_are_opencvs_32_bit_ones_however_many_there_are() -> None:
    import cv2

    from calibrefine_cli.detect.camera import connected_components

    rng = np.random.default_rng(7)
    blobs = cv2.morphologyEx(
        ((rng.random((540, 960)) < 0.45) * 255).astype(np.uint8), cv2.MORPH_OPEN, np.ones((3, 3), np.uint8)
    )
    grid = np.zeros((600, 600), np.uint8)
    grid[::2, ::2] = 255  # 90,000 single pixels: more than 16-bit labels hold
    for mask in (blobs, grid, np.zeros((30, 40), np.uint8)):
        count, labels, stats, _ = cv2.connectedComponentsWithStats(mask, connectivity=8, ltype=cv2.CV_32S)
        fast_count, fast_labels, fast_stats = connected_components(mask)
        assert fast_count == count and np.array_equal(fast_stats, stats)
        assert np.array_equal(fast_labels.astype(np.int64), labels)
    assert connected_components(grid)[0] == 90_001


def test_inside_pixels_are_boolean_indexing() -> None:
    from calibrefine_cli.detect.camera import inside_pixels

    rng = np.random.default_rng(8)
    image = rng.random((37, 23, 2)).astype(np.float32)
    for mask in (rng.random((37, 23)) < 0.4, np.zeros((37, 23), bool), np.ones((37, 23), bool)):
        np.testing.assert_array_equal(inside_pixels(image, mask), image[mask])
    window = rng.integers(0, 256, (50, 60, 3), dtype=np.uint8)[5:45, 7:50]  # a view, not contiguous
    mask = rng.random((40, 43)) < 0.5
    np.testing.assert_array_equal(inside_pixels(window, mask), window[mask])


def test_weighted_dbscan_gives_scikit_learns_labels() -> None:
    from sklearn.cluster import DBSCAN

    from calibrefine_cli.detect.lidar import weighted_dbscan

    rng = np.random.default_rng(7)
    for _ in range(10):
        centers = rng.uniform(-20, 20, (4, 3))
        points = np.vstack([rng.normal(center, 0.5, (int(rng.integers(2, 150)), 3)) for center in centers])
        weights = rng.integers(1, 30, len(points))
        expected = DBSCAN(eps=0.7, min_samples=12, algorithm="ball_tree").fit_predict(
            points, sample_weight=weights
        )
        np.testing.assert_array_equal(weighted_dbscan(points, weights, 0.7, 12), expected)


def _arc(distance_m: float, z_m: float, azimuth_deg: float = 40.0, span_m: float = 2.0) -> np.ndarray:
    """(12, 5) points x, y, z, intensity, ring on an arc across the line of sight (one ring's hits)."""
    along = np.linspace(-span_m / 2, span_m / 2, 12)
    angle = np.deg2rad(azimuth_deg) + along / distance_m
    return np.column_stack(
        [
            distance_m * np.cos(angle),
            distance_m * np.sin(angle),
            np.full(12, z_m),
            np.full(12, 40.0),
            np.zeros(12),
        ]
    ).astype(np.float32)


def test_far_object_fragments_are_joined_but_a_queue_is_not() -> None:
    rng = np.random.default_rng(0)
    # a car 55 m away: its lowest ring hits the near side 0.4 m above the ground, the next ring its roof 2.3 m
    # farther and 1.1 m higher; the 2.3 m gap is beyond the DBSCAN radius (1.5 m), so DBSCAN sees two clusters
    car = np.concatenate([_arc(55.0, -4.1), _arc(57.3, -3.0)])
    separate = cluster_points(car, LidarDetectConfig(fragment_merge=False), rng)
    joined = cluster_points(car, LidarDetectConfig(), rng)
    assert len(separate.counts) == 2
    assert len(joined.counts) == 1 and joined.counts[0] == 24
    assert np.isclose(np.hypot(*joined.centers[0, :2]), 56.15, atol=0.05)
    # two cars queued along the line of sight, both seen at the same height: two objects, kept apart
    queue = np.concatenate([_arc(55.0, -4.1), _arc(57.3, -4.1)])
    assert len(cluster_points(queue, LidarDetectConfig(), rng).counts) == 2
    # two cars side by side (3.5 m lanes), the far one higher than the near one: no azimuth overlap
    side_by_side = np.concatenate(
        [_arc(55.0, -4.1), _arc(56.0, -3.0, azimuth_deg=40.0 + np.rad2deg(3.5 / 55))]
    )
    assert len(cluster_points(side_by_side, LidarDetectConfig(), rng).counts) == 2


def _car_surface(
    center_xy: tuple[float, float], length_m: float, width_m: float, spacing_m: float = 0.15
) -> np.ndarray:
    """(N, 5) points x, y, z, intensity, ring: the outline of a vehicle's footprint at three heights."""
    along = np.arange(-length_m / 2, length_m / 2 + 1e-9, spacing_m)
    across = np.arange(-width_m / 2, width_m / 2 + 1e-9, spacing_m)
    outline = np.concatenate(
        [
            np.column_stack([along, np.full_like(along, -width_m / 2)]),
            np.column_stack([along, np.full_like(along, width_m / 2)]),
            np.column_stack([np.full_like(across, -length_m / 2), across]),
            np.column_stack([np.full_like(across, length_m / 2), across]),
        ]
    ) + np.asarray(center_xy)
    rows = [
        np.column_stack(
            [outline, np.full(len(outline), z), np.full(len(outline), 40.0), np.zeros(len(outline))]
        )
        for z in (-1.2, -0.7, -0.2)
    ]
    return np.concatenate(rows).astype(np.float32)


def test_two_cars_side_by_side_are_split_but_a_bus_is_not() -> None:
    rng = np.random.default_rng(0)
    # two 4.5 x 1.8 m cars 12 m ahead, side by side with 1.2 m between them: within the DBSCAN radius (1.5 m)
    pair = np.concatenate([_car_surface((12.0, 1.5), 4.5, 1.8), _car_surface((12.0, -1.5), 4.5, 1.8)])
    merged = cluster_points(pair, LidarDetectConfig(), rng)
    split = cluster_points(pair, LidarDetectConfig(split_width_m=2.8), rng)
    assert len(merged.counts) == 1
    assert len(split.counts) == 2 and split.counts.sum() == len(pair)
    np.testing.assert_allclose(np.sort(split.centers[:, 1]), [-1.5, 1.5], atol=0.05)
    # one 12 x 2.5 m bus is narrower than split_width_m: kept whole
    bus = _car_surface((20.0, 0.0), 12.0, 2.5)
    assert len(cluster_points(bus, LidarDetectConfig(split_width_m=2.8), rng).counts) == 1


def test_two_pedestrians_walking_close_are_split_but_one_cyclist_is_not() -> None:
    rng = np.random.default_rng(0)
    # two 0.5 x 0.5 m pedestrians 10 m ahead, 1.4 m apart (0.9 m between them): within the DBSCAN radius (1.5 m)
    pair = np.concatenate(
        [_car_surface((10.0, 0.0), 0.5, 0.5, 0.1), _car_surface((10.0, 1.4), 0.5, 0.5, 0.1)]
    )
    assert len(cluster_points(pair, LidarDetectConfig(split_small_length_m=0.0), rng).counts) == 1
    split = cluster_points(pair, LidarDetectConfig(), rng)
    assert len(split.counts) == 2 and split.counts.sum() == len(pair)
    np.testing.assert_allclose(np.sort(split.centers[:, 1]), [0.0, 1.4], atol=0.05)
    # one 1.8 x 0.6 m cyclist is as short, but its points lie closer together than split_small_eps_m: kept whole
    cyclist = _car_surface((15.0, 0.0), 1.8, 0.6, 0.1)
    assert len(cluster_points(cyclist, LidarDetectConfig(), rng).counts) == 1


def test_a_roof_line_joins_its_body_though_it_rises_less_than_a_fragment_must() -> None:
    rng = np.random.default_rng(0)
    # a car 20 m away: rings 3 and 4 on its side (0.3 m apart in height), ring 5 along its roof 0.25 m above the
    # side's median height and 2.1 m beyond its upper ring (past the DBSCAN radius): less than fragment_min_rise_m
    side = np.concatenate([_arc(20.0, -4.4), _arc(20.2, -4.1)])
    side[:12, 4], side[12:, 4] = 3, 4
    roof = _arc(22.3, -4.0)
    roof[:, 4] = 5
    car = np.concatenate([side, roof])
    joined = cluster_points(car, LidarDetectConfig(), rng)
    assert len(joined.counts) == 1 and joined.counts[0] == 36
    # the same roof points on two rings are no roof line: they must rise fragment_min_rise_m, and do not
    roof[:6, 4] = 6
    assert len(cluster_points(np.concatenate([side, roof]), LidarDetectConfig(), rng).counts) == 2
    # with the roof-line rise set to the fragment rise, the line stays apart too
    roof[:, 4] = 5
    strict = LidarDetectConfig(fragment_line_min_rise_m=0.5)
    assert len(cluster_points(np.concatenate([side, roof]), strict, rng).counts) == 2


def test_a_monochrome_camera_keeps_dark_objects_a_colour_camera_calls_shadows() -> None:
    """A patch darkened by one factor in every channel is a shadow to a colour camera (its chroma is kept) and is
    dropped; on a grey background there is no chroma to tell it from a dark vehicle, so it is detected, in place."""
    from calibrefine_cli.config import CameraDetectConfig
    from calibrefine_cli.detect.camera import BackgroundModel, is_monochrome

    rng = np.random.default_rng(3)
    texture = rng.normal(0.0, 4.0, (360, 640)).clip(-10, 10)
    colour = np.stack([120 + texture, 150 + texture, 170 + texture], axis=2).astype(np.uint8)
    grey = np.repeat((150 + texture)[:, :, None], 3, axis=2).astype(np.uint8)
    config = CameraDetectConfig(scale=1.0)
    for background, expect_box in ((colour, False), (grey, True)):
        frame = background.copy()
        frame[200:260, 300:420] = (frame[200:260, 300:420] * 0.6).astype(np.uint8)
        model = BackgroundModel([background] * 5, config)
        assert model.monochrome == expect_box == is_monochrome(frame)
        boxes = model.detect(frame).boxes
        if not expect_box:
            assert len(boxes) == 0
            continue
        assert len(boxes) == 1
        assert np.abs(boxes[0] - np.array([300, 200, 420, 260])).max() <= 3


def test_a_mono8_bag_is_detected_about_as_well_as_its_colour_twin(tmp_path: Path) -> None:
    """The same simulated scene written as mono8 and as JPEG: the grey camera finds most of what the colour one
    finds (it lacks colour contrast, so a vehicle close to the road's grey is lost), and its boxes are whole."""
    from tests.conftest import make_bag

    scores = {}
    for image_format in ("jpeg", "mono8"):
        bag = make_bag(tmp_path, image_format, image_format=image_format, frames=40, seed=6)
        work = tmp_path / f"{image_format}.calib"
        run_extract(bag, work, Config())
        run_detect(work, Config())
        camera = read_table(work / "detect" / "camera.parquet")
        lidar = read_table(work / "detect" / "lidar.parquet")
        scores[image_format] = score_detections(
            camera, lidar, truth_frames(work, bag.parent / f"{bag.name}.objects.parquet")
        )
    colour, mono = scores["jpeg"], scores["mono8"]
    assert mono.camera_recall >= colour.camera_recall - 0.2 and mono.camera_precision > 0.7


def test_a_capture_too_short_for_the_camera_background_is_refused_with_what_it_needs(tmp_path: Path) -> None:
    from tests.conftest import make_bag

    bag = make_bag(tmp_path, "short", frames=10, seed=8)
    work = tmp_path / "work"
    assert run_calib("extract", str(bag), "--work", str(work), "-q").returncode == 0
    result = run_calib("detect", "--work", str(work), "-q")
    assert result.returncode == 4 and "Traceback" not in result.stderr, result.stderr
    assert "10 frames over 0.9 s" in result.stderr and "--camera-detections" in result.stderr
    assert not (work / "detect" / "manifest.json").exists()
    # the camera's own boxes lift the refusal: the LiDAR background needs no long capture
    frames = read_table(work / "extract" / "frames.parquet")
    boxes = tmp_path / "boxes.csv"
    boxes.write_text(
        "stamp_ns,x0,y0,x1,y1\n"
        + "".join(f"{int(stamp)},100,100,140,130\n" for stamp in frames["image_stamp_ns"])
    )
    result = run_calib("detect", "--work", str(work), "--camera-detections", str(boxes), "-q")
    assert result.returncode == 0, result.stderr
