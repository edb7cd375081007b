"""Greedy frame-to-frame tracking of detection centers."""

from __future__ import annotations

import numpy as np

from calibrefine_cli.geometry.sampling import match_points


def build_tracks(positions: list[np.ndarray], gate: float, min_length: int) -> list[list[tuple[int, int]]]:
    """Greedy frame-to-frame tracks; each track is [(frame, index within frame)], length >= min_length."""
    active: list[list[tuple[int, int]]] = []
    finished: list[list[tuple[int, int]]] = []
    for frame, points in enumerate(positions):
        last = (
            np.array([positions[track[-1][0]][track[-1][1]] for track in active])
            if active
            else np.zeros((0, 2))
        )
        pairs = match_points(last, points, gate) if len(points) else []
        continued = set()
        taken = set()
        for track_index, point_index in pairs:
            active[track_index].append((frame, point_index))
            continued.add(track_index)
            taken.add(point_index)
        still = []
        for index, track in enumerate(active):
            if index in continued:
                still.append(track)
            elif len(track) >= min_length:
                finished.append(track)
        active = still + [[(frame, i)] for i in range(len(points)) if i not in taken]
    finished.extend(track for track in active if len(track) >= min_length)
    return finished
