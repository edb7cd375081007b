import json
from pathlib import Path

import numpy as np

from calibrefine_cli.config import ExtractConfig
from calibrefine_cli.io.extract import FrameStore, extract_bag


def test_truth_homography_maps_ground_hits_to_their_exact_projection(small_bag: Path, tmp_path: Path) -> None:
    truth = json.loads((small_bag.parent / "small.truth.json").read_text())
    H = np.array(truth["H_pixel_from_lidar_ground"])
    K, T = np.array(truth["K"]), np.array(truth["T_camera_lidar"])
    plane = truth["ground_plane_lidar"]
    extract_bag(small_bag, tmp_path, ExtractConfig())
    cloud = np.array(FrameStore(tmp_path).cloud(0))
    ground_z = plane["a"] * cloud[:, 0] + plane["b"] * cloud[:, 1] + plane["c"]
    ground = cloud[np.abs(cloud[:, 2] - ground_z) < 0.1]
    assert len(ground) > 500
    on_plane = np.column_stack(
        [ground[:, 0], ground[:, 1], plane["a"] * ground[:, 0] + plane["b"] * ground[:, 1] + plane["c"]]
    )
    camera = on_plane @ T[:3, :3].T + T[:3, 3]
    front = camera[:, 2] > 1.0
    pixels = camera[front] @ K.T
    pixels = pixels[:, :2] / pixels[:, 2:]
    mapped = np.column_stack([ground[front, :2], np.ones(front.sum())]) @ H.T
    mapped = mapped[:, :2] / mapped[:, 2:]
    assert np.abs(mapped - pixels).max() < 0.1  # sub-pixel


def test_simulator_is_deterministic_for_a_seed(tmp_path: Path) -> None:
    from calibrefine_cli.io.artifacts import read_table
    from tests.conftest import make_bag

    a = read_table(make_bag(tmp_path / "a", "bag").parent / "bag.objects.parquet")
    b = read_table(make_bag(tmp_path / "b", "bag").parent / "bag.objects.parquet")
    np.testing.assert_array_equal(a["cx"], b["cx"])
    assert len(a["object_id"]) > 0


def test_a_link_at_the_bag_path_needs_force_and_force_keeps_what_it_points_to(tmp_path: Path) -> None:
    import pytest

    from calibrefine_cli.errors import InputError
    from calibrefine_cli.sim.simulate import SimConfig, simulate
    from tests.conftest import SMALL

    kept = tmp_path / "kept"
    kept.mkdir()
    (kept / "notes.txt").write_text("the user's")
    dangling, linked = tmp_path / "dangling", tmp_path / "linked"
    dangling.symlink_to(tmp_path / "gone")
    linked.symlink_to(kept)
    config = SimConfig(**{**SMALL, "frames": 2})
    for link in (dangling, linked):
        with pytest.raises(InputError, match="already exists; pass --force"):
            simulate(config, link)
        simulate(config, link, force=True)
        assert not link.is_symlink() and (link / "metadata.yaml").exists()
    assert (kept / "notes.txt").read_text() == "the user's"
    assert not (tmp_path / "gone").exists()


def test_out_ending_in_mcap_is_one_mcap_file_with_its_truth_beside_it(tmp_path: Path) -> None:
    from calibrefine_cli.io.bag import open_bag
    from calibrefine_cli.sim.simulate import SimConfig, find_truth, simulate

    bag = tmp_path / "site.mcap"
    simulate(
        SimConfig(seed=1, frames=3, width=160, height=120, channels=8, azimuth_steps=180, objects=2), bag
    )
    assert bag.is_file() and sorted(p.name for p in tmp_path.iterdir()) == [
        "site.mcap",
        "site.objects.parquet",
        "site.truth.json",
    ]  # not site.mcap/site.mcap.mcap, and no leftover folder
    assert find_truth(bag) == (tmp_path / "site.truth.json", tmp_path / "site.objects.parquet")
    with open_bag(bag) as reader:
        assert {c.topic for c in reader.connections} >= {"/camera/image/compressed", "/lidar/points"}


def test_calib_simulate_takes_the_bag_format_from_the_out_name(tmp_path: Path) -> None:
    """`calib simulate --out site.bag` writes a ROS1 bag file (it used to write an MCAP folder named site.bag,
    which no reader opens as a ROS1 bag); a folder name stays MCAP."""
    from calibrefine_cli.io.bag import open_bag
    from tests.conftest import run_calib

    small = ["--seed", "1", "--frames", "3", "--width", "160", "--height", "120", "--channels", "8"]
    small += ["--azimuth-steps", "180", "--objects", "2", "-q"]
    for name in ("site.bag", "folder"):
        result = run_calib("simulate", "--out", str(tmp_path / name), *small)
        assert result.returncode == 0, result.stderr
    assert (tmp_path / "site.bag").is_file() and (tmp_path / "site.truth.json").is_file()
    assert (tmp_path / "site.bag").read_bytes()[:13] == b"#ROSBAG V2.0\n"
    assert (tmp_path / "folder" / "folder.mcap").is_file()
    for bag in (tmp_path / "site.bag", tmp_path / "folder"):
        with open_bag(bag) as reader:
            assert {c.topic for c in reader.connections} >= {"/camera/image/compressed", "/lidar/points"}


def test_a_bump_pans_then_tilts_the_camera_about_its_own_axes() -> None:
    from calibrefine_cli.sim.simulate import _bumped

    T = np.eye(4)
    T[:3, 3] = [1.0, 2.0, 3.0]
    panned = _bumped(T, 0.5)
    forward = panned[:3, :3] @ np.array([0.0, 0.0, 1.0])  # the optical axis in the old camera's frame
    assert np.isclose(np.degrees(np.arctan2(forward[0], forward[2])), 0.5)
    assert abs(forward[1]) < 1e-12  # a pan keeps the optical axis level
    tilted = _bumped(T, 0.0, 0.35)
    forward = tilted[:3, :3] @ np.array([0.0, 0.0, 1.0])
    assert np.isclose(np.degrees(np.arctan2(forward[1], forward[2])), 0.35)  # down: +y in the optical frame
    assert abs(forward[0]) < 1e-12
    np.testing.assert_array_equal(tilted[:3, 3], T[:3, 3])  # turned in place
