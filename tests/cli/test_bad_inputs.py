"""The bad-input suite: every case exits 2 with one line naming the problem (or 0 where the input is usable),
never 3, and leaves no stage manifest behind a failed stage.

Option and config cases run in this process (`calib_here`, the CLI's own dispatch); bag, artifact and
concurrency cases run `calib` as a user does."""

from __future__ import annotations

import errno
import shutil
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from calibrefine_cli.io.artifacts import read_table
from tests.bags import handmade_bag
from tests.conftest import RefinedSite, run_calib


def calib_here(
    monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str], *args: str
) -> tuple[int, str]:
    """(exit code, stderr) of `calib ARGS` run by the CLI's dispatch in this process."""
    from calibrefine_cli.cli import app as cli

    monkeypatch.setattr(sys, "argv", ["calib", *args])
    code = 0
    try:
        cli._dispatch()
    except SystemExit as exit_request:
        code = int(exit_request.code or 0)
    return code, capsys.readouterr().err


def assert_one_line_error(code: int, stderr: str, *named: str, exit_code: int = 2) -> None:
    assert code == exit_code, stderr
    assert "Traceback" not in stderr and "internal error" not in stderr, stderr
    lines = [line for line in stderr.strip().splitlines() if line.strip()]
    assert lines and lines[-1].startswith("error:"), stderr
    assert len([line for line in lines if line.startswith("error:")]) == 1, stderr
    for text in named:
        assert text in lines[-1], (text, stderr)


# ---------------------------------------------------------------------------------------------- option values
OPTION_CASES = [
    (["refine", "-w", "W", "--interval", "-1"], "--interval -1"),
    (["refine", "-w", "W", "--interval", "0"], "--interval 0"),
    (["refine", "-w", "W", "--gate", "-5"], "--gate -5"),
    (["refine", "-w", "W", "--gate", "0"], "--gate 0"),
    (["refine", "-w", "W", "--gate", "nan"], "--gate nan"),
    (["refine", "-w", "W", "--gate", "inf"], "--gate inf"),
    (["refine", "-w", "W", "--epochs", "0"], "--epochs 0"),
    (["refine", "-w", "W", "--epochs", "-3"], "--epochs -3"),
    (["refine", "-w", "W", "--attention-epochs", "0"], "--attention-epochs 0"),
    (["refine", "-w", "W", "--tokens", "0"], "--tokens 0"),
    (["refine", "-w", "W", "--attention-every", "-1"], "--attention-every -1"),
    (["refine", "-w", "W", "--device", "tpu9"], "--device tpu9"),
    (["refine", "-w", "W", "--device", "cuda:x"], "--device cuda:x"),
    (["refine", "-w", "W", "--time-offset", "nan"], "--time-offset nan"),
    (["refine", "-w", "W", "--time-offset", "1e9"], "--time-offset 1e+09"),
    (["refine", "-w", "W", "--max-dt", "0"], "--max-dt 0"),
    (["refine", "-w", "W", "--max-dt", "-1"], "--max-dt -1"),
    (["refine", "-w", "W", "--max-dt", "nan"], "--max-dt nan"),
    (["refine", "-w", "W", "--model", "missing.pt"], "--model"),
    (["match", "-w", "W", "--threshold", "-1"], "--threshold -1"),
    (["match", "-w", "W", "--threshold", "5"], "--threshold 5"),
    (["match", "-w", "W", "--threshold", "nan"], "--threshold nan"),
    (["match", "-w", "W", "--epochs", "0"], "--epochs 0"),
    (["match", "-w", "W", "--device", "tpu9"], "--device tpu9"),
    (["match", "-w", "W", "--labels", "missing.csv"], "--labels"),
    (["match", "train", "-w", "W", "--epochs", "0"], "--epochs 0"),
    (["match", "train", "-w", "W", "--device", "gpu"], "--device gpu"),
    (["match", "train", "-w", "W", "--seed", "-1"], "--seed -1"),
    (["detect", "-w", "W", "--min-points", "0"], "--min-points 0"),
    (["detect", "-w", "W", "--min-points", "-2"], "--min-points -2"),
    (["detect", "-w", "W", "--min-box", "-3"], "--min-box -3"),
    (["detect", "-w", "W", "--min-box", "0"], "--min-box 0"),
    (["detect", "-w", "W", "--max-range", "-5"], "--max-range -5"),
    (["detect", "-w", "W", "--max-range", "0"], "--max-range 0"),
    (["detect", "-w", "W", "--eps", "0"], "--eps 0"),
    (["detect", "-w", "W", "--eps", "-1"], "--eps -1"),
    (["detect", "-w", "W", "--eps", "nan"], "--eps nan"),
    (["detect", "-w", "W", "--ground-margin", "-1"], "--ground-margin -1"),
    (["detect", "-w", "W", "--camera-detector", "magic"], "--camera-detector magic"),
    (["detect", "-w", "W", "--camera-detections", "missing.csv"], "missing.csv"),
    (["detect", "-w", "W", "--lidar-detections", "missing.csv"], "missing.csv"),
    (["detect", "-w", "W", "--camera-detector", "yolo", "--weights", "missing.pt"], "missing.pt"),
    (["detect", "-w", "W", "--camera-detector", "import"], "camera.detections_file"),
    (["extract", "BAG", "-w", "W", "--max-frames", "-4"], "--max-frames -4"),
    (["extract", "BAG", "-w", "W", "--max-frames", "0"], "--max-frames 0"),
    (["extract", "BAG", "-w", "W", "--max-dt", "0"], "--max-dt 0"),
    (["extract", "BAG", "-w", "W", "--time-offset", "inf"], "--time-offset inf"),
    (["coarse", "-w", "W", "--threshold", "-1"], "--threshold -1"),
    (["coarse", "-w", "W", "--threshold", "0"], "--threshold 0"),
    (["coarse", "-w", "W", "--block", "0"], "--block 0"),
    (["report", "-w", "W", "--max-aed", "-5"], "--max-aed"),
    (["report", "-w", "W", "--max-aed", "nan"], "--max-aed"),
    (["report", "-w", "W", "--max-rmse", "-1"], "--max-rmse"),
    (["report", "-w", "W", "--min-confidence", "2"], "--min-confidence"),
    (["simulate", "--out", "B", "--frames", "0"], "--frames 0"),
    (["simulate", "--out", "B", "--width", "8"], "--width 8"),
    (["simulate", "--out", "B", "--jpeg-quality", "0"], "--jpeg-quality 0"),
    (["simulate", "--out", "B", "--lidar-rate", "0"], "--lidar-rate 0"),
    (["simulate", "--out", "B", "--camera-height", "nan"], "--camera-height nan"),
    (["simulate", "--out", "B", "--min-elevation", "20"], "--min-elevation"),
    (
        ["simulate", "--out", "B.bag", "--format", "mcap"],
        "B.bag: its name says a ROS1 bag but --format is mcap",
    ),
    (["simulate", "--out", "B.mcap", "--format", "db3"], "B.mcap: its name says an MCAP bag"),
    (["simulate", "--out", "B.bag", "--format", "ros1"], "unknown --format 'ros1'"),
]


@pytest.mark.parametrize(("args", "named"), OPTION_CASES, ids=[" ".join(a) for a, _ in OPTION_CASES])
def test_an_option_outside_its_range_exits_2_naming_it(
    args: list[str],
    named: str,
    tmp_path: Path,
    monkeypatch: pytest.MonkeyPatch,
    capsys: pytest.CaptureFixture[str],
) -> None:
    monkeypatch.chdir(tmp_path)
    code, stderr = calib_here(monkeypatch, capsys, *args)
    assert_one_line_error(code, stderr, named)
    # refused before any work
    assert not any((tmp_path / name).exists() for name in ("W", "B", "B.bag", "B.mcap"))


# ---------------------------------------------------------------------------------------------- config files
CONFIG_CASES = [
    ("refine:\n  interval_frames: 0\n", "refine.interval_frames"),
    ("lidar:\n  eps_m: -1\n", "lidar.eps_m"),
    ("camera:\n  scale: 0\n", "camera.scale"),
    ("coarse:\n  block_px: 0\n", "coarse.block_px"),
    ("coarse:\n  ransac_iterations: 0\n", "coarse.ransac_iterations"),
    ("coarse:\n  ransac_threshold_px: -3\n", "coarse.ransac_threshold_px"),
    ("lidar:\n  background_frames: 0\n", "lidar.background_frames"),
    ("extract:\n  max_dt_s: null\n", "extract.max_dt_s"),
    ("lidar:\n  min_points: null\n", "lidar.min_points"),
    ("match:\n  epochs: 1.5\n", "match.epochs"),
    ("match:\n  epochs: ten\n", "match.epochs"),
    ("attention:\n  enabled: maybe\n", "attention.enabled"),
    ("match:\n  device: tpu9\n", "match.device"),
    ("lidar:\n  min_range_m: 100\n", "lidar.max_range_m"),
    ("attention:\n  patch: 15\n", "attention.patch"),
    ("attention:\n  heads: 3\n", "attention.heads"),
    ("camera:\n  detector: import\n", "camera.detections_file"),
    ("extract:\n  time_offset_s: .nan\n", "extract.time_offset_s"),
    ("camera:\n  background_support: 2\n", "camera.background_support"),
    ("match:\n  min_confidence: -0.1\n", "match.min_confidence"),
    ("refine:\n  monitor_window: 1\n", "refine.monitor_window"),
    ("lidar:\n  sample_points: 0\n", "lidar.sample_points"),
    ("camera:\n  detections_file: /no/such/boxes.csv\n", "camera.detections_file"),
    ("lidar:\n  detector: radar\n", "lidar.detector"),
    ("extract:\n  max_frames: -4\n", "extract.max_frames"),
    ("match:\n  time_budget_s: 60\n", "was removed"),
    ("lidr:\n  eps_m: 1.0\n", "unknown section 'lidr'"),
    ("lidar:\n  epsilon: 1.0\n", "lidar.epsilon"),
    ("- lidar\n- eps_m\n", "expected sections"),
    ("lidar: 5\n", "section 'lidar'"),
    ("lidar: [1, 2\n", "not valid YAML at line"),
    ("lidar:\n\teps_m: 1.0\n", "not valid YAML at line"),
]


@pytest.mark.parametrize(("text", "named"), CONFIG_CASES, ids=[n for _, n in CONFIG_CASES])
def test_a_bad_config_file_exits_2_naming_the_file_and_key(
    text: str,
    named: str,
    tmp_path: Path,
    monkeypatch: pytest.MonkeyPatch,
    capsys: pytest.CaptureFixture[str],
) -> None:
    config = tmp_path / "site.yaml"
    config.write_text(text)
    code, stderr = calib_here(monkeypatch, capsys, "--config", str(config), "config", "dump")
    assert_one_line_error(code, stderr, named, "site.yaml")


@pytest.mark.parametrize("kind", ["binary", "directory", "missing"])
def test_a_config_path_that_is_no_yaml_file_exits_2(
    kind: str, tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    config = tmp_path / "site.yaml"
    if kind == "binary":
        config.write_bytes(bytes(range(256)) * 4)
    elif kind == "directory":
        config.mkdir()
    code, stderr = calib_here(monkeypatch, capsys, "--config", str(config), "config", "dump")
    assert_one_line_error(code, stderr, "site.yaml")


def test_an_empty_config_file_is_the_defaults(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    config = tmp_path / "site.yaml"
    config.write_text("")
    code, stderr = calib_here(monkeypatch, capsys, "--config", str(config), "config", "dump")
    assert code == 0, stderr


def test_config_values_hold_unless_an_option_is_given(small_bag: Path, tmp_path: Path) -> None:
    """The options' defaults no longer override the config file (extract.max_dt_s, time_offset_s)."""
    import json

    config = tmp_path / "site.yaml"
    config.write_text("extract:\n  max_dt_s: 0.015\n  time_offset_s: 0.002\n")
    work = tmp_path / "w"
    assert (
        run_calib("--config", str(config), "extract", str(small_bag), "-w", str(work), "-q").returncode == 0
    )
    params = json.loads((work / "extract" / "manifest.json").read_text())["params"]
    assert params["max_dt_s"] == 0.015 and params["time_offset_s"] == 0.002
    result = run_calib(
        "--config", str(config), "extract", str(small_bag), "-w", str(work), "-q", "--max-dt", "0.04"
    )
    assert result.returncode == 0, result.stderr
    params = json.loads((work / "extract" / "manifest.json").read_text())["params"]
    assert params["max_dt_s"] == 0.04 and params["time_offset_s"] == 0.002


# ---------------------------------------------------------------------------------------------- PointCloud2
def _cloud(**layout: object) -> SimpleNamespace:
    points = np.zeros(4, np.dtype([("x", "<f4"), ("y", "<f4"), ("z", "<f4")]))
    fields = [
        SimpleNamespace(name=n, offset=o, datatype=7, count=1) for n, o in (("x", 0), ("y", 4), ("z", 8))
    ]
    message = {
        "width": 4,
        "height": 1,
        "fields": fields,
        "point_step": 12,
        "row_step": 48,
        "is_bigendian": False,
        "data": np.frombuffer(points.tobytes(), np.uint8),
    }
    message.update(layout)
    return SimpleNamespace(**message)


CLOUD_CASES: dict[str, tuple[dict[str, object], str]] = {
    "point_step smaller than the fields": ({"point_step": 8, "row_step": 32}, "point_step smaller"),
    "a field beyond point_step": (
        {
            "fields": [
                SimpleNamespace(name=n, offset=o, datatype=7, count=1)
                for n, o in (("x", 0), ("y", 4), ("z", 12))
            ]
        },
        "spans bytes 12-16",
    ),
    "a zero point_step": ({"point_step": 0}, "point_step is 0"),
    "width x height beyond the data": ({"width": 8, "row_step": 96}, "truncated"),
    "an organized cloud whose row_step does not add up": (
        {"width": 2, "height": 2, "row_step": 30},
        "height/row_step",
    ),
    "rows beyond the data": ({"width": 2, "height": 4, "row_step": 28}, "4 rows"),
    "a field named twice": (
        {
            "fields": [
                SimpleNamespace(name=n, offset=o, datatype=7, count=1)
                for n, o in (("x", 0), ("x", 4), ("z", 8))
            ]
        },
        "twice",
    ),
    "an unknown datatype": (
        {
            "fields": [
                SimpleNamespace(name=n, offset=o, datatype=d, count=1)
                for n, o, d in (("x", 0, 7), ("y", 4, 99), ("z", 8, 7))
            ]
        },
        "unknown datatype 99",
    ),
}


@pytest.mark.parametrize("case", list(CLOUD_CASES))
def test_an_inconsistent_cloud_layout_is_an_input_error(case: str) -> None:
    from calibrefine_cli.errors import InputError
    from calibrefine_cli.io.pointcloud import cloud_to_array

    layout, named = CLOUD_CASES[case]
    with pytest.raises(InputError, match=named):
        cloud_to_array(_cloud(**layout))


def test_a_bag_with_a_broken_cloud_layout_exits_2_naming_the_topic(tmp_path: Path) -> None:
    stamps = [2_000_000_000 + i * 100_000_000 for i in range(4)]
    bag = handmade_bag(tmp_path / "broken", stamps, stamps, cloud_layout={"point_step": 8})
    result = run_calib("extract", str(bag), "-w", str(tmp_path / "w"), "-q")
    assert_one_line_error(result.returncode, result.stderr, "/lidar/points", "point_step")
    assert not (tmp_path / "w" / "extract" / "manifest.json").exists()


@pytest.mark.parametrize("which", ["equal", "zero"])
def test_a_bag_whose_stamps_repeat_exits_2_saying_so(which: str, tmp_path: Path) -> None:
    stamp = 5_000_000_000 if which == "equal" else 0
    bag = handmade_bag(tmp_path / which, [stamp] * 6, [stamp] * 9)
    result = run_calib("extract", str(bag), "-w", str(tmp_path / "w"), "-q")
    assert_one_line_error(result.returncode, result.stderr, "repeat another's header stamp")


@pytest.mark.parametrize("case", ["directory", "random_bytes", "missing"])
def test_what_is_not_a_bag_exits_2(case: str, tmp_path: Path) -> None:
    path = tmp_path / "x.bag"
    if case == "directory":
        path = tmp_path / "folder"
        path.mkdir()
    elif case == "random_bytes":
        path.write_bytes(np.random.default_rng(0).bytes(4096))
    result = run_calib("extract", str(path), "-w", str(tmp_path / "w"), "-q")
    assert_one_line_error(result.returncode, result.stderr, path.name)
    assert not (tmp_path / "w").exists()  # the work dir this run made is gone again, lock and all


def test_a_folder_of_bags_is_not_one_bag_and_the_error_says_what_to_run(tmp_path: Path) -> None:
    # a ROS2 bag folder needs its metadata.yaml; a folder of recordings is a batch
    folder = tmp_path / "recordings"
    folder.mkdir()
    for name in ("north.mcap", "south.mcap"):
        (folder / name).write_bytes(b"not read")
    result = run_calib("refine", str(folder), "-w", str(tmp_path / "w"), "-q")
    assert_one_line_error(
        result.returncode, result.stderr, "a folder of 2 bags (north.mcap, south.mcap)", "calib batch"
    )


def test_a_failed_run_keeps_a_work_dir_that_was_there_before(tmp_path: Path) -> None:
    bag = tmp_path / "x.bag"
    bag.write_bytes(np.random.default_rng(1).bytes(4096))
    work = tmp_path / "x.calib"
    assert run_calib("refine", str(bag), "-q").returncode == 2
    assert not work.exists()  # the default work dir, made by this run: removed
    (work / "notes").mkdir(parents=True)
    assert run_calib("refine", str(bag), "-q").returncode == 2
    assert (work / "notes").is_dir()  # the user's folder: kept as it was


# ---------------------------------------------------------------------------------------------- work dirs
@pytest.fixture(scope="module")
def detected(small_bag: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The small bag extracted and detected once; tests take copies."""
    work = tmp_path_factory.mktemp("detected") / "w"
    assert run_calib("extract", str(small_bag), "-w", str(work), "-q").returncode == 0
    result = run_calib("detect", "-w", str(work), "-q")
    assert result.returncode == 0, result.stderr
    return work


def _copy(work: Path, tmp_path: Path) -> Path:
    target = tmp_path / "w"
    shutil.copytree(work, target)
    return target


def _boxes(path: Path, stamps: np.ndarray, box: tuple[float, float, float, float]) -> Path:
    path.write_text(
        "stamp_ns,x0,y0,x1,y1\n" + "".join(f"{int(s)},{box[0]},{box[1]},{box[2]},{box[3]}\n" for s in stamps)
    )
    return path


@pytest.mark.parametrize(
    "case", ["header_only", "outside_image", "no_stamp_matches", "nan_value", "text_column", "xlsx"]
)
def test_a_camera_box_file_that_gives_no_usable_box_exits_2(
    detected: Path, tmp_path: Path, case: str
) -> None:
    work = _copy(detected, tmp_path)
    stamps = read_table(work / "extract" / "frames.parquet")["image_stamp_ns"]
    path = tmp_path / "boxes.csv"
    named = {
        "header_only": "holds no boxes",
        "outside_image": "overlaps the 640 x 360 image",
        "no_stamp_matches": "none of its",
        "nan_value": "non-finite",
        "text_column": "numeric",
        "xlsx": ".csv or .parquet",
    }[case]
    if case == "header_only":
        path.write_text("stamp_ns,x0,y0,x1,y1\n")
    elif case == "outside_image":
        _boxes(path, stamps, (5000, 5000, 5100, 5100))
    elif case == "no_stamp_matches":
        _boxes(path, stamps // 1_000_000_000, (10, 10, 50, 50))  # seconds, not nanoseconds
    elif case == "nan_value":
        path.write_text(f"stamp_ns,x0,y0,x1,y1\n{int(stamps[0])},1,2,,4\n")
    elif case == "text_column":
        path.write_text(f"stamp_ns,x0,y0,x1,y1\n{int(stamps[0])},a,2,3,4\n")
    else:
        path = tmp_path / "boxes.xlsx"
        path.write_text("x")
    result = run_calib("detect", "-w", str(work), "--camera-detections", str(path), "--force", "-q")
    assert_one_line_error(result.returncode, result.stderr, named)
    assert not (work / "detect" / "manifest.json").exists()


@pytest.mark.parametrize("case", ["header_only", "no_stamp_matches", "negative_size"])
def test_a_lidar_box_file_that_gives_no_usable_box_exits_2(detected: Path, tmp_path: Path, case: str) -> None:
    work = _copy(detected, tmp_path)
    stamps = read_table(work / "extract" / "frames.parquet")["cloud_stamp_ns"]
    path = tmp_path / "lidar.csv"
    header = "stamp_ns,cx,cy,cz,sx,sy,sz,yaw\n"
    if case == "header_only":
        path.write_text(header)
    elif case == "no_stamp_matches":
        path.write_text(header + "".join(f"{int(s) + 10**11},5,5,0,4,2,1.5,0\n" for s in stamps))
    else:
        path.write_text(header + f"{int(stamps[0])},5,5,0,-4,2,1.5,0\n")
    named = {
        "header_only": "holds no boxes",
        "no_stamp_matches": "none of its",
        "negative_size": "non-positive",
    }[case]
    result = run_calib("detect", "-w", str(work), "--lidar-detections", str(path), "--force", "-q")
    assert_one_line_error(result.returncode, result.stderr, named)


@pytest.mark.parametrize("damage", ["truncated", "same_size_garbage", "frames_table_garbage"])
def test_a_damaged_extract_artifact_is_refused_downstream_even_with_force(
    detected: Path, tmp_path: Path, damage: str
) -> None:
    work = _copy(detected, tmp_path)
    clouds = work / "extract" / "clouds.bin"
    if damage == "truncated":
        clouds.write_bytes(clouds.read_bytes()[: clouds.stat().st_size // 2])
    elif damage == "same_size_garbage":
        data = bytearray(clouds.read_bytes())
        data[1000:1400] = np.random.default_rng(1).bytes(400)
        clouds.write_bytes(bytes(data))
    else:
        table = work / "extract" / "frames.parquet"
        table.write_bytes(np.random.default_rng(2).bytes(table.stat().st_size))
    before = (work / "detect" / "manifest.json").read_text()
    result = run_calib("detect", "-w", str(work), "--force", "-q")
    assert_one_line_error(result.returncode, result.stderr, "extract")
    assert "calib extract --force" in result.stderr
    assert (work / "detect" / "manifest.json").read_text() == before  # refused before the stage began


@pytest.mark.parametrize("damage", ["empty_object", "directory", "garbage"])
def test_a_damaged_manifest_means_the_stage_is_not_finished(
    detected: Path, tmp_path: Path, damage: str
) -> None:
    work = _copy(detected, tmp_path)
    manifest = work / "detect" / "manifest.json"
    if damage == "empty_object":
        manifest.write_text("{}")
    elif damage == "directory":
        manifest.unlink()
        manifest.mkdir()
    else:
        manifest.write_bytes(b"\x00\xff" * 50)
    result = run_calib("match", "-w", str(work), "-q")
    assert_one_line_error(result.returncode, result.stderr, "detect")


def test_a_calibration_without_its_matrix_is_refused(detected: Path, tmp_path: Path) -> None:
    from calibrefine_cli.errors import ArtifactError
    from calibrefine_cli.refine.files import calibration_matrix

    for document in (
        {},
        {"H_pixel_from_lidar_ground": [[1, 0], [0, 1]]},
        {"H_pixel_from_lidar_ground": [[np.nan] * 3] * 3},
    ):
        with pytest.raises(ArtifactError, match=r"calibration\.json"):
            calibration_matrix(document, tmp_path / "calibration.json")


def test_a_work_dir_under_a_regular_file_exits_2(small_bag: Path, tmp_path: Path) -> None:
    blocker = tmp_path / "file"
    blocker.write_text("x")
    result = run_calib("refine", str(small_bag), "--work", str(blocker / "sub"), "-q")
    assert_one_line_error(result.returncode, result.stderr, "sub")


def test_a_junit_path_under_a_regular_file_exits_2(refined_site: RefinedSite, tmp_path: Path) -> None:
    blocker = tmp_path / "file"
    blocker.write_text("x")
    result = run_calib(
        "report",
        "-w",
        str(refined_site.work),
        "--out",
        str(tmp_path / "report"),
        "--no-figures",
        "--junit",
        str(blocker / "junit.xml"),
    )
    assert_one_line_error(result.returncode, result.stderr, "junit.xml", "not a directory")


@pytest.mark.parametrize("code", [errno.ENOSPC, errno.EACCES, errno.EROFS])
def test_a_full_or_read_only_disk_is_one_line_and_exit_2(
    code: int, tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    import os

    import calibrefine_cli.pipeline as pipeline

    def fail(*_: object, **__: object) -> None:
        raise OSError(code, os.strerror(code), str(tmp_path / "w" / "extract" / "clouds.bin"))

    monkeypatch.setattr(pipeline, "run_extract", fail)
    code_seen, stderr = calib_here(
        monkeypatch, capsys, "extract", "bag.mcap", "-w", str(tmp_path / "w"), "-q"
    )
    assert_one_line_error(code_seen, stderr, "clouds.bin", os.strerror(code))


def test_a_full_disk_while_saving_a_checkpoint_names_the_file(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    import torch

    from calibrefine_cli.errors import ArtifactError
    from calibrefine_cli.learning import save_torch_payload

    def full(*_: object, **__: object) -> None:
        raise RuntimeError(
            "[enforce fail at inline_container.cc:778] . PytorchStreamWriter failed writing file data/0: file write failed, unexpected pos 64"
        )

    monkeypatch.setattr(torch, "save", full)
    with pytest.raises(ArtifactError, match=r"cfd\.pt: cannot write the checkpoint"):
        save_torch_payload({"a": 1}, tmp_path / "cfd.pt")
    assert not (tmp_path / "cfd.pt").exists() and not list(tmp_path.iterdir())


def test_an_internal_error_is_one_line_that_says_how_to_report_it(
    monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str], tmp_path: Path
) -> None:
    import calibrefine_cli.pipeline as pipeline

    def bug(*_: object, **__: object) -> None:
        raise ZeroDivisionError("division by zero " + "x" * 200)

    monkeypatch.setattr(pipeline, "run_coarse", bug)
    code, stderr = calib_here(monkeypatch, capsys, "coarse", "-w", str(tmp_path / "w"))
    assert code == 3 and "Traceback" not in stderr
    assert len(stderr.strip().splitlines()) == 1 and "--debug" in stderr and "report" in stderr


# ---------------------------------------------------------------------------------------------- concurrency
def test_a_second_run_on_a_locked_work_dir_is_refused(detected: Path, tmp_path: Path) -> None:
    work = _copy(detected, tmp_path)
    holder = subprocess.Popen(
        [
            sys.executable,
            "-c",
            "import sys, time; from pathlib import Path; from calibrefine_cli.io.artifacts import work_lock\n"
            f"with work_lock(Path({str(work)!r})):\n    print('held', flush=True); time.sleep(60)",
        ],
        stdout=subprocess.PIPE,
        text=True,
    )
    try:
        assert holder.stdout is not None and holder.stdout.readline().strip() == "held"
        result = run_calib("match", "-w", str(work), "-q")
        assert_one_line_error(result.returncode, result.stderr, "another calib run", f"pid {holder.pid}")
        assert not (work / "match" / "manifest.json").exists()
    finally:
        holder.kill()
        holder.wait()
    # the lock dies with its holder: the next run goes ahead (and fails for its own reason: no match stage yet)
    result = run_calib("coarse", "-w", str(work))
    assert_one_line_error(result.returncode, result.stderr, "calib match")


def test_two_processes_racing_on_one_work_dir_never_mix_their_results(
    small_bag: Path, tmp_path: Path
) -> None:
    """Two `calib extract` with different --max-dt on one work dir: each either finishes or is refused by the
    lock; what is left is one run's complete, consistent result."""
    import json

    work = tmp_path / "w"
    commands = [
        [
            sys.executable,
            "-m",
            "calibrefine_cli.cli.app",
            "extract",
            str(small_bag),
            "-w",
            str(work),
            "-q",
            "--force",
            "--max-dt",
            dt,
        ]
        for dt in ("0.05", "0.03")
    ]
    for _ in range(2):
        processes = [
            subprocess.Popen(c, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True) for c in commands
        ]
        outcomes = [(p.wait(timeout=300), p.stderr.read() if p.stderr else "") for p in processes]
        for code, stderr in outcomes:
            assert code == 0 or (code == 2 and "another calib run" in stderr), stderr
        assert any(code == 0 for code, _ in outcomes)
        manifest = json.loads((work / "extract" / "manifest.json").read_text())
        assert manifest["params"]["max_dt_s"] in (0.05, 0.03)
        # the artifacts are the ones that manifest describes: a downstream stage accepts them
        from calibrefine_cli.io.artifacts import stage_run_id

        assert stage_run_id(work / "extract") == manifest["run_id"]
        time.sleep(0.1)


@pytest.mark.parametrize("stage", ["extract", "detect"])
def test_a_rerun_after_kill_9_gives_what_a_clean_run_gives(
    stage: str, small_bag: Path, detected: Path, tmp_path: Path
) -> None:
    import signal

    work = tmp_path / "w"
    if stage == "detect":
        shutil.copytree(detected / "extract", work / "extract")
        command = ["detect", "-w", str(work), "-q"]
    else:
        command = ["extract", str(small_bag), "-w", str(work), "-q"]
    for delay in (0.3, 1.0, 2.0):  # killed at different points of the stage
        process = subprocess.Popen([sys.executable, "-m", "calibrefine_cli.cli.app", *command])
        time.sleep(delay)
        process.send_signal(signal.SIGKILL)
        process.wait()
        result = run_calib(*command)
        assert result.returncode == 0, result.stderr
        for name in (
            ("camera.parquet", "lidar.parquet")
            if stage == "detect"
            else ("frames.parquet", "clouds.bin", "images.bin")
        ):
            if name.endswith(".parquet"):
                again, clean = read_table(work / stage / name), read_table(detected / stage / name)
                assert again.keys() == clean.keys()
                for column in clean:
                    np.testing.assert_array_equal(again[column], clean[column])
            else:
                assert (work / stage / name).read_bytes() == (detected / stage / name).read_bytes()
        shutil.rmtree(work / stage)


@pytest.fixture
def tiny_disk(tmp_path: Path) -> Iterator[tuple[Path, int]]:
    """A 3 MiB tmpfs (needs the right to mount: root in a container; skipped elsewhere) and its size."""
    mount = tmp_path / "disk"
    mount.mkdir()
    size = 3 << 20
    try:
        done = subprocess.run(
            ["mount", "-t", "tmpfs", "-o", f"size={size}", "tmpfs", str(mount)],
            capture_output=True,
            timeout=30,
        )
    except (OSError, subprocess.TimeoutExpired):
        pytest.skip("no mount command here")
    if done.returncode != 0:
        pytest.skip("cannot mount a small tmpfs here")
    try:
        yield mount, size
    finally:
        subprocess.run(["umount", str(mount)], capture_output=True)


def test_a_disk_that_fills_during_extract_is_one_line_naming_the_file(
    small_bag: Path, tiny_disk: tuple[Path, int]
) -> None:
    disk, _ = tiny_disk
    result = run_calib("extract", str(small_bag), "-w", str(disk / "w"), "-q")
    assert_one_line_error(result.returncode, result.stderr, "No space left on device", "extract/")
    assert not (disk / "w").exists()  # no temporary file left behind, nor the empty work dir this run made


def test_a_disk_that_fills_during_detect_is_one_line_naming_the_file(
    detected: Path, tiny_disk: tuple[Path, int]
) -> None:
    disk, size = tiny_disk
    work = disk / "w"
    (work / "extract").mkdir(parents=True)
    extract = detected / "extract"
    # the extract stage's small files and the frame table; the blobs are too large for this disk, so the test
    # cuts the capture to what fits and rebuilds a consistent extract stage there
    table = read_table(extract / "frames.parquet")
    keep = 6
    from calibrefine_cli.io.artifacts import begin_stage, write_table

    run = begin_stage(work / "extract", "extract", {}, {})
    cloud_end = int(table["cloud_offset"][keep - 1] + table["cloud_points"][keep - 1]) * 20
    image_end = int(table["image_offset"][keep - 1] + table["image_size"][keep - 1])
    (work / "extract" / "clouds.bin").write_bytes((extract / "clouds.bin").read_bytes()[:cloud_end])
    (work / "extract" / "images.bin").write_bytes((extract / "images.bin").read_bytes()[:image_end])
    write_table(work / "extract" / "frames.parquet", {k: v[:keep] for k, v in table.items()})
    run.finish(["frames.parquet", "clouds.bin", "images.bin"], {"frames": keep})
    used = sum(p.stat().st_size for p in (work / "extract").iterdir())
    filler = disk / "filler"
    filler.write_bytes(b"\0" * max(size - used - (64 << 10), 0))  # leave 64 KiB: less than detect writes
    config = disk.parent / "site.yaml"
    config.write_text("camera:\n  min_background_frames: 4\n  min_background_seconds: 0.3\n")
    result = run_calib("--config", str(config), "detect", "-w", str(work), "-q")
    assert_one_line_error(result.returncode, result.stderr, "No space left on device", "detect/")
    assert not (work / "detect" / "manifest.json").exists()


def test_a_pairing_gate_that_keeps_too_few_frames_is_refused_not_calibrated(
    small_bag: Path, tmp_path: Path
) -> None:
    """--max-dt 0.015 keeps about half of the 24 sweeps: too few for the automatic detectors (once: a calibration
    14,000 px off, reported as AED 3.6 px)."""
    result = run_calib(
        "refine", str(small_bag), "-w", str(tmp_path / "w"), "--max-dt", "0.015", "--json", "-q"
    )
    assert_one_line_error(result.returncode, result.stderr, "frames over", exit_code=4)
    assert result.stdout == "" and not (tmp_path / "w" / "refine" / "calibration.json").exists()
