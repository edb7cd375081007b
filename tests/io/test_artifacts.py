"""Table helpers shared by the stages."""

from __future__ import annotations

import numpy as np

from calibrefine_cli.io.artifacts import rows_by_frame


def test_rows_by_frame_keeps_each_frames_rows_in_table_order_and_gives_empty_frames_none() -> None:
    groups = rows_by_frame(np.array([2, 0, 2, 1, 0]), 4)
    assert [g.tolist() for g in groups] == [[1, 4], [3], [0, 2], []]
    assert [len(g) for g in rows_by_frame(np.zeros(0, np.int64), 3)] == [0, 0, 0]
