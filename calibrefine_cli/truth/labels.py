"""Training labels from the simulator's truth: the true (camera row, lidar row) pairs and class indices."""

from __future__ import annotations

from pathlib import Path

from calibrefine_cli.io.artifacts import read_table
from calibrefine_cli.match.train import TrainingData
from calibrefine_cli.truth.evaluate import detection_truth_ids, locate_truth


def truth_labels(work: Path, data: TrainingData, objects: Path | None = None) -> None:
    """Fill positives and class labels from the simulator truth beside the bag."""
    _, objects_path = locate_truth(work, objects)
    camera_ids, lidar_ids = detection_truth_ids(work, objects_path)
    table = read_table(objects_path)
    class_of = {int(i): int(c) for i, c in zip(table["object_id"], table["class_index"], strict=True)}
    det = data.detections
    for frame in range(det.frames):
        lidar_of = {int(lidar_ids[r]): int(r) for r in det.lidar_rows[frame] if lidar_ids[r] >= 0}
        for r in det.camera_rows[frame]:
            if camera_ids[r] >= 0 and int(camera_ids[r]) in lidar_of:
                data.positives.add((int(r), lidar_of[int(camera_ids[r])]))
    data.camera_class[:] = [class_of.get(int(i), -1) if i >= 0 else -1 for i in camera_ids]
    data.lidar_class[:] = [class_of.get(int(i), -1) if i >= 0 else -1 for i in lidar_ids]
