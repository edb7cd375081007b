"""Batch inputs: bags from paths, globs and CSV/YAML manifests, and the work dir each bag gets."""

from __future__ import annotations

from pathlib import Path

import pytest

from calibrefine_cli.batch.inputs import BatchItem, batch_items, read_manifest, work_dirs
from calibrefine_cli.errors import InputError


def make_bags(folder: Path, *names: str) -> list[Path]:
    paths = []
    for name in names:
        path = folder / name
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_bytes(b"")
        paths.append(path)
    return paths


def test_csv_manifest_gives_sites_options_and_paths_relative_to_it(tmp_path: Path) -> None:
    make_bags(tmp_path, "logs/a.mcap", "logs/b.mcap", "boxes/a.csv")
    manifest = tmp_path / "fleet.csv"
    manifest.write_text(
        "bag,site,time_offset_s,camera_detections\nlogs/a.mcap,north,0.02,boxes/a.csv\nlogs/b.mcap,north,,\n"
    )
    first, second = read_manifest(manifest)
    assert first.bag == (tmp_path / "logs/a.mcap").resolve() and first.site == "north"
    assert first.options == {
        "extract": {"time_offset_s": 0.02},
        "camera": {"detections_file": str((tmp_path / "boxes/a.csv").resolve()), "detector": "import"},
    }
    assert second.options == {}  # empty cells keep the batch's options


def test_yaml_manifest_and_its_mistakes_are_one_clear_error(tmp_path: Path) -> None:
    make_bags(tmp_path, "a.bag")
    manifest = tmp_path / "fleet.yaml"
    manifest.write_text("bags:\n  - {bag: a.bag, site: east, max_dt_s: 0.03}\n")
    (item,) = read_manifest(manifest)
    assert item.site == "east" and item.options == {"extract": {"max_dt_s": 0.03}}
    manifest.write_text("bags:\n  - {bag: a.bag, speed: 3}\n")
    with pytest.raises(InputError, match=r"fleet.yaml \(entry 1\): unknown column or key 'speed'"):
        read_manifest(manifest)
    manifest.write_text("bags:\n  - {bag: a.bag, time_offset_s: soon}\n")
    with pytest.raises(InputError, match="time_offset_s 'soon' is not a number"):
        read_manifest(manifest)
    manifest.write_text("bags:\n  - {site: east}\n")
    with pytest.raises(InputError, match="no `bag`"):
        read_manifest(manifest)


def test_globs_expand_in_order_each_bag_once_and_an_empty_glob_is_an_error(tmp_path: Path) -> None:
    b, a = make_bags(tmp_path, "site1/b.mcap", "site1/a.mcap")
    items = batch_items([str(tmp_path / "site1" / "*.mcap"), str(a)])
    assert [item.bag for item in items] == [a.resolve(), b.resolve()]
    assert {item.site for item in items} == {"site1"}  # the folder names the site
    assert {item.site for item in batch_items([str(a)], site="depot")} == {"depot"}
    with pytest.raises(InputError, match="matches no bag"):
        batch_items([str(tmp_path / "nowhere" / "*.mcap")])


def test_a_folder_of_bags_stands_for_the_bags_under_it_each_of_its_own_site(tmp_path: Path) -> None:
    logs = tmp_path / "logs"
    north_b, north_a, east, ros1 = make_bags(
        logs, "north/b.mcap", "north/a.mcap", "east/run3/metadata.yaml", "east/old.bag"
    )
    make_bags(logs, "east/run3/run3.mcap", "north/a.calib/extract/x.mcap", ".trash/c.mcap", "notes.txt")
    (logs / "north" / "again").symlink_to(logs, target_is_directory=True)  # a loop is not followed
    items = batch_items([str(logs)])
    # ROS2 bag folders are bags (not looked into); work dirs and hidden folders are skipped
    assert [item.bag for item in items] == [
        ros1.resolve(),
        east.parent.resolve(),
        north_a.resolve(),
        north_b.resolve(),
    ]
    assert [item.site for item in items] == ["east", "east", "north", "north"]
    assert [item.bag for item in batch_items([str(east.parent)])] == [east.parent.resolve()]  # a bag itself
    (tmp_path / "empty").mkdir()
    with pytest.raises(InputError, match="empty: folder holds no bag"):
        batch_items([str(tmp_path / "empty")])


def test_work_dirs_are_per_site_and_unique_for_bags_with_one_name(tmp_path: Path) -> None:
    items = [
        BatchItem(Path("/logs/day1/run.mcap"), "north"),
        BatchItem(Path("/logs/day2/run.mcap"), "north"),
        BatchItem(Path("/logs/day2/run.mcap.d"), "south west"),
    ]
    assert work_dirs(items, tmp_path) == [
        tmp_path / "north" / "run.calib",
        tmp_path / "north" / "run-2.calib",
        tmp_path / "south_west" / "run.mcap.d.calib",
    ]
