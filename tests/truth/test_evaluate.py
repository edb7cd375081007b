"""Truth-referenced match scoring: which true pairs are ambiguous (a cluster two seen objects share), and
matches scored by pair and by object."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from calibrefine_cli.io.artifacts import write_json, write_table
from calibrefine_cli.truth.evaluate import ambiguous_pairs, score_matches, true_detection_pairs, truth_pairs


def _car_box(u: float) -> list[float]:
    return [u, 400.0, u + 120.0, 480.0]


def _site(
    tmp_path: Path,
    centers: list[tuple[float, float]],
    sizes: list[tuple[float, float]],
    seen: int | None = None,
) -> Path:
    """A one-frame truth of objects (yaw 0) at `centers` with footprints `sizes` (length, width), m; the first
    `seen` (default: all) have a camera box, side by side, and the camera detection of it."""
    work = tmp_path / "site.calib"
    count = len(centers)
    seen = count if seen is None else seen
    write_table(
        work / "extract" / "frames.parquet",
        {"frame": [0], "cloud_stamp_ns": [1000], "image_width": [1920], "image_height": [1080]},
    )
    boxes = [_car_box(100.0 + 300.0 * i) for i in range(seen)] + [[np.nan] * 4] * (count - seen)
    write_table(
        tmp_path / "site.objects.parquet",
        {
            "object_id": list(range(1, count + 1)),
            "class_index": [0] * count,
            "cloud_stamp_ns": [1000] * count,
            **{f"visible_{k}": [b[i] for b in boxes] for i, k in enumerate(("u0", "v0", "u1", "v1"))},
            "visibility": [1.0] * seen + [0.0] * (count - seen),
            "cx": [c[0] for c in centers],
            "cy": [c[1] for c in centers],
            "cz": [0.8] * count,
            "sx": [s[0] for s in sizes],
            "sy": [s[1] for s in sizes],
            "sz": [1.5] * count,
            "yaw": [0.0] * count,
            "hits": [300] * count,
        },
    )
    write_table(
        work / "detect" / "camera.parquet",
        {
            "frame": [0] * seen,
            **{k: [b[i] for b in boxes[:seen]] for i, k in enumerate(("u0", "v0", "u1", "v1"))},
        },
    )
    return work


def test_a_box_matched_to_the_other_fragment_of_its_object_counts_by_object_not_by_pair(
    tmp_path: Path,
) -> None:
    # a 12 m bus at x 20 seen as two fragments (x 16.5 and 23: the truth pairs the bus with the one nearer its
    # center, 23), and a car at x 40 with its own cluster
    work = _site(tmp_path, [(20.0, 0.0), (40.0, 0.0)], [(12.0, 2.5), (4.5, 1.8)])
    write_table(
        work / "detect" / "lidar.parquet",
        {"frame": [0] * 3, "x": [16.5, 23.0, 40.0], "y": [0.0] * 3, "z": [1.5] * 3},
    )
    objects = tmp_path / "site.objects.parquet"
    assert true_detection_pairs(work, objects) == {(0, 1), (1, 2)}
    pairs = tmp_path / "site.calib" / "match" / "pairs.parquet"
    write_table(pairs, {"frame": [0, 0], "camera_row": [0, 1], "lidar_row": [0, 2]})
    scores = score_matches(work, objects)
    assert (scores["top1"], scores["precision"]) == (0.5, 0.5)  # the bus box took the other fragment
    assert (scores["object_top1"], scores["object_precision"]) == (1.0, 1.0)
    # the car's box taking the bus's fragment is wrong either way
    write_table(pairs, {"frame": [0, 0], "camera_row": [0, 1], "lidar_row": [1, 0]})
    scores = score_matches(work, objects)
    assert (scores["top1"], scores["precision"]) == (0.5, 0.5)
    assert (scores["object_top1"], scores["object_precision"]) == (0.5, 0.5)


def test_a_cluster_within_1_m_of_two_seen_objects_is_ambiguous(tmp_path: Path) -> None:
    # one frame, 4.5 x 1.8 m cars (yaw 0): A at y 0 and B at y 2.2 side by side (0.4 m apart), C alone,
    # D with E beside it where the camera has no box of E
    centers = [(10.0, 0.0), (10.0, 2.2), (30.0, 0.0), (50.0, 0.0), (50.0, 2.2)]
    work = _site(tmp_path, centers, [(4.5, 1.8)] * 5, seen=4)
    # clusters: one between A and B (0.1 m from A, 0.3 m from B: the truth gives it to A), one on C, and one
    # between D and E (E unseen by the camera)
    write_table(
        work / "detect" / "lidar.parquet",
        {"frame": [0] * 3, "x": [10.0, 30.0, 50.0], "y": [1.0, 0.0, 1.0], "z": [0.8] * 3},
    )
    objects = tmp_path / "site.objects.parquet"
    true_pairs = true_detection_pairs(work, objects)
    assert true_pairs == {(0, 0), (2, 1), (3, 2)}  # A, C and D have their cluster; B has none
    assert ambiguous_pairs(work, objects, true_pairs) == {(0, 0)}


def test_truth_pairs_can_leave_out_objects_that_stand_still(tmp_path: Path) -> None:
    # three frames: car 1 drives 12 m along x, car 2 stands in a queue (0.1 m of jitter), both seen in every frame
    work = tmp_path / "site.calib"
    stamps = [1000, 2000, 3000]
    write_table(work / "extract" / "frames.parquet", {"frame": [0, 1, 2], "cloud_stamp_ns": stamps})
    write_json(tmp_path / "site.truth.json", {"image_width": 1920, "image_height": 1080})
    moving_x, standing_x = [10.0, 16.0, 22.0], [30.0, 30.1, 30.0]
    write_table(
        tmp_path / "site.objects.parquet",
        {
            "object_id": [1, 2] * 3,
            "cloud_stamp_ns": [s for s in stamps for _ in range(2)],
            "in_image": [True] * 6,
            "visibility": [1.0] * 6,
            "hits": [300] * 6,
            "cx": [x for pair in zip(moving_x, standing_x, strict=True) for x in pair],
            "cy": [0.0, 5.0] * 3,
            **{f"visible_{k}": [100.0 + 50.0 * i] * 6 for i, k in enumerate(("u0", "v0", "u1", "v1"))},
        },
    )
    objects = tmp_path / "site.objects.parquet"
    frames, xy, _ = truth_pairs(work, objects)
    assert len(xy) == 6
    frames, xy, _ = truth_pairs(work, objects, min_travel_m=2.0)
    assert frames.tolist() == [0, 1, 2]
    assert xy[:, 0].tolist() == moving_x
