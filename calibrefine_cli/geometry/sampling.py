"""The paper's block-based sampling and greedy bipartite matching."""

from __future__ import annotations

from collections.abc import Iterator

import numpy as np


def block_sample(
    pixels: np.ndarray, image_size: tuple[int, int], block_px: int, stride: int = 1
) -> np.ndarray:
    """Indices of pairs kept by block-based sampling.

    The image (width, height) is cut into block_px x block_px blocks; per block the pair whose camera
    point (N, 2) is nearest the block center is kept; then only blocks at intervals of `stride` skipped
    blocks in both directions are retained (stride 0 keeps every block, 1 skips one between kept blocks).
    """
    if len(pixels) == 0:
        return np.zeros(0, np.int64)
    block_x, block_y, block = _blocks(pixels, image_size, block_px)
    centers = np.column_stack([(block_x + 0.5) * block_px, (block_y + 0.5) * block_px])
    distance = np.linalg.norm(pixels - centers, axis=1)
    order = np.lexsort((distance, block))
    first = np.ones(len(order), bool)
    first[1:] = block[order][1:] != block[order][:-1]
    kept = order[first]
    step = stride + 1
    on_grid = (block_x[kept] % step == 0) & (block_y[kept] % step == 0)
    return np.sort(kept[on_grid])


def block_balance_weights(pixels: np.ndarray, image_size: tuple[int, int], block_px: int) -> np.ndarray:
    """(N,) weights 1 / (pairs in the same block_px block) of camera points (N, 2) px: every occupied
    block weighs the same in total, as block-based sampling does, without dropping pairs."""
    if len(pixels) == 0 or block_px <= 0:
        return np.ones(len(pixels))
    _, inverse, counts = np.unique(
        _blocks(pixels, image_size, block_px)[2], return_inverse=True, return_counts=True
    )
    return 1.0 / counts[inverse]


def _blocks(
    pixels: np.ndarray, image_size: tuple[int, int], block_px: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Block column, row and flat index (each (N,) int64) of points (N, 2) px in block_px blocks."""
    width, height = image_size
    columns = max(1, int(np.ceil(width / block_px)))
    block_x = np.clip((pixels[:, 0] // block_px).astype(np.int64), 0, columns - 1)
    block_y = np.clip(
        (pixels[:, 1] // block_px).astype(np.int64), 0, max(1, int(np.ceil(height / block_px))) - 1
    )
    return block_x, block_y, block_y * columns + block_x


def greedy_match(cost: np.ndarray, gate: float) -> list[tuple[int, int]]:
    """Greedy bipartite matching: lowest-cost pairs first, each row/column once, cost <= gate.

    Unlike the Hungarian algorithm it never forces unmatchable objects into pairs.
    """
    if cost.size == 0:
        return []
    flat = np.flatnonzero(cost.ravel() <= gate)
    order = flat[np.argsort(cost.ravel()[flat], kind="stable")]
    used_rows = np.zeros(cost.shape[0], bool)
    used_cols = np.zeros(cost.shape[1], bool)
    pairs = []
    for index in order:
        row, col = divmod(int(index), cost.shape[1])
        if used_rows[row] or used_cols[col]:
            continue
        used_rows[row] = used_cols[col] = True
        pairs.append((row, col))
    return pairs


def match_points(projected: np.ndarray, camera: np.ndarray, gate_px: float) -> list[tuple[int, int]]:
    """Greedy matches (lidar index, camera index) of projected LiDAR points to camera points by distance."""
    if len(projected) == 0 or len(camera) == 0:
        return []
    cost = np.linalg.norm(projected[:, None, :] - camera[None, :, :], axis=2)
    cost = np.where(np.isfinite(cost), cost, np.inf)
    return greedy_match(cost, gate_px)


def frame_resamples(frames: np.ndarray, replicates: int, seed: int = 0) -> Iterator[np.ndarray]:
    """Row indices of `replicates` bootstrap resamples of the frames (N,) (or of any other grouping of the rows, such as
    objects): each draws as many frames as there are, with replacement, and brings every row of each frame drawn.
    None with fewer than 2 frames."""
    unique = np.unique(frames)
    if len(unique) < 2:
        return
    rng = np.random.default_rng(seed)
    for _ in range(replicates):
        chosen = rng.choice(unique, len(unique), replace=True)
        yield np.concatenate([np.flatnonzero(frames == f) for f in chosen])
