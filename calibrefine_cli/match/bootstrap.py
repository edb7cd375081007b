"""Label-free bootstrap: the homography most frames agree on, found with no guess and no intrinsics.

1. Track objects over frames in each sensor (greedy nearest neighbour, gated).
2. Candidate track pairs: a LiDAR track and a camera track that coexist for several frames.
3. Hypotheses: two candidate track pairs of different objects that coexist; a normalized DLT over
   their per-frame center pairs gives H, kept only if it fits them tightly, keeps the tracks on one
   side of the horizon and is not degenerate.
4. Score: over all frames, the camera detections that have a projected LiDAR center within the gate
   (soft count). The best hypotheses are re-estimated from all their gated greedy matches (RANSAC).
The final gated matches are pseudo-labels (same); the other pairs of those frames are negatives.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from calibrefine_cli.errors import DegenerateError
from calibrefine_cli.geometry.homography import (
    dlt,
    fit_homography,
    project,
    projective_depth,
    reprojection_errors,
)
from calibrefine_cli.geometry.sampling import match_points
from calibrefine_cli.match.frames import DetectionSet


def build_tracks(positions: list[np.ndarray], gate: float, min_length: int) -> list[list[tuple[int, int]]]:
    """Greedy frame-to-frame tracks; each track is [(frame, index within frame)], length >= min_length."""
    active: list[list[tuple[int, int]]] = []
    finished: list[list[tuple[int, int]]] = []
    for frame, points in enumerate(positions):
        last = np.array([positions[track[-1][0]][track[-1][1]] for track in active]) if active else np.zeros((0, 2))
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


@dataclass(frozen=True)
class BootstrapResult:
    H: np.ndarray  # (3, 3) LiDAR ground -> pixels
    pairs: list[tuple[int, int, int]]  # (frame, camera row, lidar row) pseudo-positive pairs
    support: int  # camera detections explained by H over all frames
    hypotheses: int  # hypotheses scored
    candidate_track_pairs: int


def _padded(det: DetectionSet) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    frames = det.frames
    max_camera = max([len(r) for r in det.camera_rows] + [1])
    max_lidar = max([len(r) for r in det.lidar_rows] + [1])
    camera = np.full((frames, max_camera, 2), np.nan)
    lidar = np.full((frames, max_lidar, 2), np.nan)
    for f in range(frames):
        camera[f, : len(det.camera_rows[f])] = det.camera_uv[det.camera_rows[f]]
        lidar[f, : len(det.lidar_rows[f])] = det.lidar_xy[det.lidar_rows[f]]
    return camera, lidar, np.isfinite(camera[..., 0]), np.isfinite(lidar[..., 0])


def support_score(H: np.ndarray, camera: np.ndarray, lidar: np.ndarray, gate: float) -> float:
    """Soft count of camera detections with a projected LiDAR center within `gate` pixels."""
    flat = lidar.reshape(-1, 2)
    valid = np.isfinite(flat[:, 0])
    projected = np.full(flat.shape, np.nan)
    if valid.any():
        depth = projective_depth(H, flat[valid])
        points = project(H, flat[valid])
        points[depth <= 0] = np.nan
        projected[valid] = points
    projected = projected.reshape(lidar.shape)
    distance = np.linalg.norm(camera[:, :, None, :] - projected[:, None, :, :], axis=3)
    nearest = np.nanmin(np.where(np.isfinite(distance), distance, np.inf), axis=2)
    return float(np.clip(1.0 - nearest / gate, 0.0, 1.0).sum())


def project_in_front(H: np.ndarray, xy: np.ndarray) -> np.ndarray:
    """(N, 2) pixels of LiDAR points (N, 2); points behind the camera (beyond the horizon) become NaN."""
    projected = project(H, xy)
    projected[projective_depth(H, xy) <= 0] = np.nan
    return projected


def one_to_one_support(H: np.ndarray, det: DetectionSet, frames: list[int], gate: float) -> float:
    """Soft count of greedy one-to-one matches within `gate` over `frames`."""
    total = 0.0
    for frame in frames:
        camera_rows, lidar_rows = det.camera_rows[frame], det.lidar_rows[frame]
        if len(camera_rows) == 0 or len(lidar_rows) == 0:
            continue
        projected = project_in_front(H, det.lidar_xy[lidar_rows])
        uv = det.camera_uv[camera_rows]
        for lidar_index, camera_index in match_points(projected, uv, gate):
            total += 1.0 - float(np.linalg.norm(projected[lidar_index] - uv[camera_index])) / gate
    return total


def gated_matches(H: np.ndarray, det: DetectionSet, gate: float) -> list[tuple[int, int, int]]:
    """Greedy matches of every frame under H: (frame, camera row, lidar row)."""
    out = []
    for frame in range(det.frames):
        camera_rows, lidar_rows = det.camera_rows[frame], det.lidar_rows[frame]
        if len(camera_rows) == 0 or len(lidar_rows) == 0:
            continue
        projected = project_in_front(H, det.lidar_xy[lidar_rows])
        for lidar_index, camera_index in match_points(projected, det.camera_uv[camera_rows], gate):
            out.append((frame, int(camera_rows[camera_index]), int(lidar_rows[lidar_index])))
    return out


def _plausible(H: np.ndarray, xy: np.ndarray, uv: np.ndarray, fit_px: float) -> bool:
    if not np.all(np.isfinite(H)):
        return False
    depth = projective_depth(H, xy)
    if not (np.all(depth > 0) or np.all(depth < 0)):
        return False
    errors = reprojection_errors(H, xy, uv)
    return bool(np.median(errors) < fit_px and np.percentile(errors, 80) < 2 * fit_px)


def bootstrap(
    det: DetectionSet, gate_px: float = 40.0, hypotheses: int = 4000, seed: int = 0,
    lidar_track_gate_m: float = 2.5, camera_track_gate_px: float = 90.0, min_track: int = 5,
) -> BootstrapResult:
    """Find the homography consistent with the most frames' candidate pairs (see module doc)."""
    rng = np.random.default_rng(seed)
    camera_tracks = build_tracks([det.camera_uv[r] for r in det.camera_rows], camera_track_gate_px, min_track)
    lidar_tracks = build_tracks([det.lidar_xy[r] for r in det.lidar_rows], lidar_track_gate_m, min_track)
    if not camera_tracks or not lidar_tracks:
        raise DegenerateError(
            f"too few objects to bootstrap: {len(camera_tracks)} camera and {len(lidar_tracks)} LiDAR tracks of "
            f">= {min_track} frames; record more frames with moving objects in view"
        )
    camera_by_frame = [dict(track) for track in camera_tracks]
    lidar_by_frame = [dict(track) for track in lidar_tracks]
    candidates = []  # (lidar track, camera track, frames, xy (K,2), uv (K,2))
    for li, lidar_track in enumerate(lidar_by_frame):
        for ci, camera_track in enumerate(camera_by_frame):
            common = sorted(set(lidar_track) & set(camera_track))
            if len(common) < min_track:
                continue
            xy = np.array([det.lidar_xy[det.lidar_rows[f][lidar_track[f]]] for f in common])
            uv = np.array([det.camera_uv[det.camera_rows[f][camera_track[f]]] for f in common])
            if np.ptp(xy, axis=0).max() < 1.0 or np.ptp(uv, axis=0).max() < 10.0:
                continue  # a still object constrains nothing
            candidates.append((li, ci, set(common), xy, uv))
    if len(candidates) < 2:
        raise DegenerateError(
            f"only {len(candidates)} LiDAR/camera track pairs coexist long enough; the bag needs more moving objects in view"
        )
    camera, lidar, _, _ = _padded(det)
    score_frames = np.linspace(0, det.frames - 1, min(det.frames, 80)).round().astype(int)
    camera_subset, lidar_subset = camera[score_frames], lidar[score_frames]
    scored: list[tuple[float, np.ndarray]] = []
    tried = 0
    attempts = 0
    while tried < hypotheses and attempts < hypotheses * 5:
        attempts += 1
        first, second = rng.choice(len(candidates), 2, replace=False)
        a, b = candidates[first], candidates[second]
        if a[0] == b[0] or a[1] == b[1]:
            continue
        xy = np.vstack([a[3], b[3]])
        uv = np.vstack([a[4], b[4]])
        try:
            H = dlt(xy, uv)
        except (DegenerateError, np.linalg.LinAlgError):
            continue
        tried += 1
        if not _plausible(H, xy, uv, fit_px=gate_px / 2):
            continue
        scored.append((support_score(H, camera_subset, lidar_subset, gate_px), H))
    if not scored:
        raise DegenerateError(
            f"no plausible homography among {tried} hypotheses; the objects seen by both sensors are too few or too still"
        )
    scored.sort(key=lambda item: -item[0])
    # the quick score lets a collapsing H count one LiDAR point for many boxes: re-rank one-to-one
    subset = [int(f) for f in score_frames]
    reranked = sorted(scored[:60], key=lambda item: -one_to_one_support(item[1], det, subset, gate_px))
    best_H, best_support, best_pairs = None, -1.0, []
    for _, H in reranked[:8]:
        refined, pairs = _refine(H, det, gate_px)
        support = one_to_one_support(refined, det, list(range(det.frames)), gate_px)
        if support > best_support:
            best_H, best_support, best_pairs = refined, support, pairs
    assert best_H is not None
    return BootstrapResult(best_H, best_pairs, int(round(best_support)), tried, len(candidates))


def _refine(H: np.ndarray, det: DetectionSet, gate_px: float) -> tuple[np.ndarray, list[tuple[int, int, int]]]:
    pairs = gated_matches(H, det, gate_px * 1.5)
    for gate in (gate_px * 1.5, gate_px, gate_px):
        if len(pairs) < 8:
            break
        xy = det.lidar_xy[[p[2] for p in pairs]]
        uv = det.camera_uv[[p[1] for p in pairs]]
        try:
            H = fit_homography(xy, uv, threshold_px=gate * 0.5).H
        except DegenerateError:
            break
        pairs = gated_matches(H, det, gate)
    return H, pairs
