"""Row-wise .npy files: streamed writes, reads by rows, standard files, nothing half-written left behind."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from calibrefine_cli.errors import ArtifactError
from calibrefine_cli.io.arrays import MemoryRows, NpyRows, NpyRowWriter


def _rows(count: int, seed: int = 0) -> np.ndarray:
    return np.random.default_rng(seed).integers(0, 255, size=(count, 6, 6, 3), dtype=np.uint8)


def test_streamed_rows_make_a_standard_npy_that_reads_back_by_any_index(tmp_path: Path) -> None:
    expected = _rows(1000)
    target = tmp_path / "crops.npy"
    with NpyRowWriter(target, (6, 6, 3), np.uint8) as writer:
        for start in range(0, 1000, 37):
            writer.append(expected[start : start + 37])
        writer.append(expected[:0])
        np.testing.assert_array_equal(writer[[5, 999, 3]], expected[[5, 999, 3]])  # readable while written
        assert not target.exists()
        writer.commit()
    np.testing.assert_array_equal(np.load(target), expected)  # numpy's own reader agrees
    rows = NpyRows(target)
    assert rows.shape == expected.shape and len(rows) == 1000 and rows.dtype == np.uint8
    for index in (
        7,
        -1,
        slice(10, 20),
        slice(None, None, 3),
        np.array([9, 2, 2, 500]),
        expected[:, 0, 0, 0] > 128,
    ):
        np.testing.assert_array_equal(rows[index], expected[index])
    assert rows[[]].shape == (0, 6, 6, 3)
    with pytest.raises(IndexError):
        rows[np.array([1000])]


def test_a_writer_left_without_commit_leaves_no_file_and_no_temporary(tmp_path: Path) -> None:
    target = tmp_path / "points.npy"
    with pytest.raises(RuntimeError), NpyRowWriter(target, (4, 4), np.float32) as writer:
        writer.append(np.ones((3, 4, 4), np.float32))
        raise RuntimeError("the stage failed")
    assert list(tmp_path.iterdir()) == []


def test_an_empty_writer_commits_zero_rows(tmp_path: Path) -> None:
    target = tmp_path / "points.npy"
    with NpyRowWriter(target, (128, 4), np.float32) as writer:
        writer.commit()
    assert np.load(target).shape == (0, 128, 4)
    assert NpyRows(target)[:].shape == (0, 128, 4)


def test_a_truncated_or_foreign_file_is_an_artifact_error_naming_it(tmp_path: Path) -> None:
    target = tmp_path / "crops.npy"
    np.save(target, _rows(50))
    with open(target, "r+b") as stream:
        stream.truncate(target.stat().st_size - 100)
    with pytest.raises(ArtifactError, match=r"crops\.npy: shorter than its 50 rows"):
        NpyRows(target)
    target.write_bytes(b"not an array")
    with pytest.raises(ArtifactError, match=r"crops\.npy: not a readable \.npy"):
        NpyRows(target)
    with pytest.raises(ArtifactError, match="missing"):
        NpyRows(tmp_path / "absent.npy")


def test_memory_rows_gather_appended_rows() -> None:
    expected = _rows(20)
    rows = MemoryRows((6, 6, 3), np.uint8)
    assert rows.shape == (0, 6, 6, 3)
    rows.append(expected[:5])
    rows.append(expected[5:])
    assert len(rows) == 20
    np.testing.assert_array_equal(rows[[3, 19]], expected[[3, 19]])
    np.testing.assert_array_equal(rows.array(), expected)
