"""Label-free bootstrap: the homography the detections agree on, found with no guess and no intrinsics.

1. Hypotheses from two sources, pooled:
   - track pairs: a LiDAR track and a camera track that coexist for several frames; every two of them (a
     random subset when there are more than `hypotheses`) give H by a batched normalized DLT over points
     spread along both tracks, kept if it fits them tightly and keeps them on one side of the horizon;
   - four box pairs of one frame or of nearby frames (match/search.py), kept when a camera above the ground
     could make the homography: no tracks needed, so a few sparse labelled frames suffice.
2. A quick batched score (block coverage of camera detections with a projected LiDAR center within the gate)
   short-lists them; the short list is ranked by `search.assignment_support` (one-to-one matches, box
   heights consistent with the camera H implies, unexplained boxes and unmatched in-view objects count
   against); the best are re-estimated from all their gated matches (RANSAC) and ranked again over all frames.
3. The chosen H comes with its distinct alternatives (refined hypotheses that move the matched points by
   more than the gate): the evidence (match/evidence.py) of how much better H explains the detections.
4. Where that evidence would refuse the result, every refined hypothesis first climbs on the support itself
   (`ascended`), and the climbed result is kept where it is better evidenced (match/run.py).
The final gated matches are pseudo-labels (same); the other pairs of those frames are negatives.
"""

from __future__ import annotations

import dataclasses
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass

import numpy as np

from calibrefine_cli.errors import AmbiguousError, DegenerateError
from calibrefine_cli.geometry.homography import (
    batched_dlt,
    batched_project,
    fit_homography,
    project_in_front,
)
from calibrefine_cli.geometry.sampling import greedy_match
from calibrefine_cli.geometry.tracks import build_tracks
from calibrefine_cli.io.detections import DetectionSet
from calibrefine_cli.match.search import Support, assignment_support, frame_hypotheses


@dataclass(frozen=True)
class BootstrapResult:
    H: np.ndarray  # (3, 3) LiDAR ground -> pixels
    pairs: list[tuple[int, int, int]]  # (frame, camera row, lidar row) pseudo-positive pairs
    support: int  # `search.assignment_support` score of H over all frames
    hypotheses: int  # hypotheses tried (track pairs and four-box assignments)
    candidate_track_pairs: int
    matches: int  # one-to-one matches H explains over all frames
    explained: float  # share of the camera boxes (in frames with LiDAR detections) H explains
    alternatives: list[Alternative]  # H first, then refined hypotheses distinct from every earlier one
    # every refined hypothesis, best first (the alternatives are those distinct from every better one)
    refined: list[Alternative] = dataclasses.field(default_factory=list)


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


def box_gates(det: DetectionSet, camera_rows: np.ndarray, gate: float, box_fraction: float) -> np.ndarray:
    """(C,) pixels: per camera box, max(gate, box_fraction x box height).

    The box center of a large or near object sits farther from the projected ground center (its height,
    a partly seen cluster), so a fixed gate would exclude exactly the large objects."""
    if box_fraction <= 0:
        return np.full(len(camera_rows), float(gate))
    boxes = det.camera_boxes[camera_rows]
    return np.maximum(gate, box_fraction * (boxes[:, 3] - boxes[:, 1]))


def gated_matches(
    H: np.ndarray, det: DetectionSet, gate: float, box_fraction: float = 0.0
) -> list[tuple[int, int, int]]:
    """Greedy matches of every frame under H: (frame, camera row, lidar row).

    A pair is gated at `box_gates` of its camera box (the fixed `gate` when box_fraction is 0), and the
    greedy order is by distance in units of that gate."""
    out = []
    for frame in range(det.frames):
        camera_rows, lidar_rows = det.camera_rows[frame], det.lidar_rows[frame]
        if len(camera_rows) == 0 or len(lidar_rows) == 0:
            continue
        projected = project_in_front(H, det.lidar_xy[lidar_rows])
        distance = np.linalg.norm(projected[:, None, :] - det.camera_uv[camera_rows][None, :, :], axis=2)
        distance = np.where(np.isfinite(distance), distance, np.inf)
        gates = box_gates(det, camera_rows, gate, box_fraction)
        for lidar_index, camera_index in greedy_match(distance / gates[None, :], 1.0):
            out.append((frame, int(camera_rows[camera_index]), int(lidar_rows[lidar_index])))
    return out


_CHUNK = 20000  # hypotheses fitted per batched SVD
_SCORE_CHUNK = 400  # hypotheses scored per batched projection
_SAMPLE = 8  # points taken along each track for the hypothesis fit


def _spread_sample(points: np.ndarray) -> np.ndarray:
    """(_SAMPLE, 2) points evenly spread along a track's (K, 2) points (repeats when K < _SAMPLE)."""
    return points[np.linspace(0, len(points) - 1, _SAMPLE).round().astype(int)]


def _batched_plausible(H: np.ndarray, xy: np.ndarray, uv: np.ndarray, fit_px: float) -> np.ndarray:
    """(B,) bool: H fits its own points tightly and keeps them all on one side of the horizon."""
    pixels, depth = batched_project(H, xy)
    errors = np.linalg.norm(pixels - uv, axis=2)
    errors[~np.isfinite(errors)] = np.inf
    one_side = np.all(depth > 0, axis=1) | np.all(depth < 0, axis=1)
    finite = np.all(np.isfinite(H.reshape(len(H), -1)), axis=1)
    return (
        finite
        & one_side
        & (np.median(errors, axis=1) < fit_px)
        & (np.percentile(errors, 80, axis=1) < 2 * fit_px)
    )


class _QuickScorer:
    """Batched quick score over a fixed frame subset: camera (F, C, 2), lidar (F, L, 2), NaN-padded.

    Only real (camera, LiDAR) pairs of the same frame are evaluated: frame by frame, the (S, C_f, L_f) squared
    distances of its camera points to its projected LiDAR points, reduced to the nearest per camera point, in
    float32. (A padded S x F x C x L x 2 broadcast with a norm over its last axis was ~50x slower on 36-slot frames;
    a flat pair list gathered and reduced with `np.minimum.reduceat` gives the same values 1.3x slower.)"""

    def __init__(
        self, camera: np.ndarray, lidar: np.ndarray, gate: float, block_px: float, cap: float = 3.0
    ) -> None:
        camera_slots = camera.shape[1]
        lidar_slots = lidar.shape[1]
        self.gate, self.cap = gate, cap
        flat_camera = camera.reshape(-1, 2)
        flat_lidar = lidar.reshape(-1, 2)
        camera_points = np.flatnonzero(np.isfinite(flat_camera[:, 0]))  # flat camera slots that hold a point
        lidar_points = np.flatnonzero(np.isfinite(flat_lidar[:, 0]))
        self.lidar_xy = flat_lidar[lidar_points]  # frame-major: each frame's LiDAR points are one slice
        lidar_frame = lidar_points // lidar_slots
        camera_frame = camera_points // camera_slots
        # camera points of frames with no LiDAR point score nothing
        self.has_pairs = np.isin(camera_frame, lidar_frame)
        points = flat_camera[camera_points]
        self.frames: list[tuple[int, int, np.ndarray, np.ndarray]] = []  # LiDAR slice, camera u, v (float32)
        for frame in np.unique(camera_frame[self.has_pairs]):
            first, last = np.searchsorted(lidar_frame, [frame, frame + 1])
            mine = points[camera_frame == frame]
            self.frames.append(
                (int(first), int(last), mine[:, 0].astype(np.float32), mine[:, 1].astype(np.float32))
            )
        blocks = np.floor(points / block_px).astype(np.int64)
        keys = blocks[:, 0] * 1_000_003 + blocks[:, 1]
        _, block_of = np.unique(keys, return_inverse=True)
        block_of = block_of.ravel()[self.has_pairs]
        self.one_hot = np.zeros((len(block_of), int(block_of.max()) + 1 if len(block_of) else 1), np.float32)
        self.one_hot[np.arange(len(block_of)), block_of] = 1.0

    def __call__(self, H: np.ndarray) -> np.ndarray:
        """(S,) block-coverage scores of S homographies (S, 3, 3)."""
        count = len(H)
        if not self.frames:
            return np.zeros(count)
        pixels, depth = batched_project(H, np.broadcast_to(self.lidar_xy, (count, *self.lidar_xy.shape)))
        usable = (depth > 0) & np.isfinite(pixels).all(axis=2)
        far = np.float32(1e9)  # a LiDAR point behind the camera or at infinity matches nothing
        u = np.where(usable, pixels[:, :, 0], far).astype(np.float32)
        v = np.where(usable, pixels[:, :, 1], far).astype(np.float32)
        nearest = []
        for first, last, camera_u, camera_v in self.frames:
            du = u[:, None, first:last] - camera_u[None, :, None]
            dv = v[:, None, first:last] - camera_v[None, :, None]
            du *= du
            dv *= dv
            du += dv  # squared pixel distance of the frame's pairs, (S, C_f, L_f)
            nearest.append(du.min(axis=2))
        distance = np.sqrt(np.concatenate(nearest, axis=1))  # (S, camera points), frame-major
        weights = np.clip(1.0 - distance / np.float32(self.gate), 0.0, 1.0)
        per_block = weights @ self.one_hot
        return np.minimum(per_block, self.cap).sum(axis=1).astype(float)


@dataclass(frozen=True)
class Alternative:
    """A refined hypothesis and its support over all frames (see `search.assignment_support`)."""

    H: np.ndarray  # (3, 3)
    support: Support  # over all frames


class SupportScorer:
    """`search.assignment_support` over the frames of one detection set, its per-frame views built once.

    Gates: max(gate_px, box_fraction x box height) per camera box (`box_gates`); without box sizes the fixed
    gate and no height check."""

    def __init__(self, det: DetectionSet, gate_px: float, box_fraction: float, up: float = 1.0) -> None:
        self.det, self.up, self.block_px = det, up, 2.0 * gate_px
        has_boxes = len(det.camera_boxes) == len(det.camera_uv)
        has_shape = len(det.lidar_shape) == len(det.lidar_xy)
        self.camera_uv = [det.camera_uv[rows] for rows in det.camera_rows]
        self.camera_heights = [
            det.camera_boxes[rows][:, 3] - det.camera_boxes[rows][:, 1]
            if has_boxes
            else np.full(len(rows), np.nan)
            for rows in det.camera_rows
        ]
        self.lidar_xy = [det.lidar_xy[rows] for rows in det.lidar_rows]
        self.lidar_heights = [
            det.lidar_shape[rows][:, 2] if has_shape else np.full(len(rows), np.nan)
            for rows in det.lidar_rows
        ]
        self.gates = [
            box_gates(det, rows, gate_px, box_fraction if has_boxes else 0.0) for rows in det.camera_rows
        ]

    def __call__(self, H: np.ndarray, frames: list[int] | None = None) -> Support:
        """Support of H (3, 3) over `frames` (default: all); pairs as (frame, camera row, lidar row) of the tables."""
        det = self.det
        support = assignment_support(
            H,
            self.camera_uv,
            self.camera_heights,
            self.lidar_xy,
            self.lidar_heights,
            self.gates,
            det.image_size,
            list(range(det.frames)) if frames is None else frames,
            up=self.up,
            block_px=self.block_px,
        )
        pairs = [
            (f, int(det.camera_rows[f][c]), int(det.lidar_rows[f][lidar])) for f, c, lidar in support.pairs
        ]
        return dataclasses.replace(support, pairs=pairs)


def distinct_from(H: np.ndarray, others: list[np.ndarray], xy: np.ndarray, distance_px: float) -> bool:
    """True when H moves the LiDAR points xy (N, 2) by a median of more than `distance_px` pixels from every
    homography in `others` (or maps them to the other side of its horizon)."""
    reference = project_in_front(H, xy)
    for other in others:
        moved = np.linalg.norm(project_in_front(other, xy) - reference, axis=1)
        moved = np.where(np.isfinite(moved), moved, np.inf)
        if np.median(moved) <= distance_px:
            return False
    return True


def _spread_frames(frames: list[int], count: int) -> list[int]:
    """Up to `count` of `frames`, spread evenly over them."""
    if not frames:
        return []
    picks = np.unique(np.linspace(0, len(frames) - 1, min(len(frames), count)).round().astype(int))
    return [frames[i] for i in picks]


def _shortlist(
    det: DetectionSet,
    pool: np.ndarray,
    track_count: int,
    score_frames: np.ndarray,
    gate_px: float,
    block: float,
) -> list[int]:
    """Indices into pool (K, 3, 3) of the best 200 by the quick block-coverage score on `score_frames`, and of
    the best 60 of each source (the first track_count are track-pair hypotheses)."""
    camera, lidar, _, _ = _padded(det)
    scorer = _QuickScorer(camera[score_frames], lidar[score_frames], gate_px, block)
    # chunks on two threads (numpy releases the GIL in the array work): the same chunks, so the same scores
    with ThreadPoolExecutor(2) as workers:
        chunks = workers.map(lambda i: scorer(pool[i : i + _SCORE_CHUNK]), range(0, len(pool), _SCORE_CHUNK))
        quick = np.concatenate(list(chunks) or [np.zeros(0)])
    source_track = np.arange(len(pool)) < track_count
    shortlist: list[int] = []
    for mask, count in ((np.ones(len(pool), bool), 200), (source_track, 60), (~source_track, 60)):
        index = np.flatnonzero(mask)
        shortlist.extend(index[np.argsort(-quick[index], kind="stable")[:count]].tolist())
    return sorted(set(shortlist))


def bootstrap(
    det: DetectionSet,
    gate_px: float = 40.0,
    hypotheses: int = 300000,
    seed: int = 0,
    lidar_track_gate_m: float = 2.5,
    camera_track_gate_px: float = 90.0,
    min_track: int = 5,
    block_px: float | None = None,
    frame_samples: int = 1_000_000,
    box_fraction: float = 0.2,
    up: float = 1.0,
) -> BootstrapResult:
    """Find the homography that explains the most detections (see the module doc and match/search.py).

    Hypotheses come from track pairs (when objects are tracked over `min_track` frames) and from four box
    pairs of nearby frames (`frame_samples` candidate assignments; no tracks needed). `block_px` is the side
    of the quick score's coverage blocks (default: 2 x the gate). Deterministic for a given seed."""
    block = 2.0 * gate_px if block_px is None else block_px
    rng = np.random.default_rng(seed)
    track_H, candidate_count, tried = _track_hypotheses(
        det, gate_px, hypotheses, rng, lidar_track_gate_m, camera_track_gate_px, min_track
    )
    frames_with_both = det.paired_frames()
    sampled_frames = _spread_frames(frames_with_both, 64)
    frame_H = frame_hypotheses(
        [det.camera_uv[det.camera_rows[f]] for f in sampled_frames],
        [det.lidar_xy[det.lidar_rows[f]] for f in sampled_frames],
        det.image_size,
        frame_samples,
        rng,
        up=up,
    )
    tried += frame_samples if sampled_frames else 0
    pool = np.concatenate([track_H, frame_H]) if len(track_H) or len(frame_H) else np.zeros((0, 3, 3))
    if len(pool) == 0:
        raise AmbiguousError(
            f"no plausible homography: {len(frames_with_both)} frames with detections in both sensors and "
            f"{candidate_count} tracked object pairs give no camera-like assignment of 4 boxes; record more frames "
            "with more objects in view of both sensors"
        )
    score_frames = np.linspace(0, det.frames - 1, min(det.frames, 80)).round().astype(int)
    shortlist = _shortlist(det, pool, len(track_H), score_frames, gate_px, block)
    subset = sorted({int(f) for f in score_frames})
    support_of = SupportScorer(det, gate_px, box_fraction, up)
    ranked = sorted(shortlist, key=lambda i: (-support_of(pool[i], subset).score, i))
    refined: list[tuple[Support, np.ndarray]] = []
    for candidate in ranked[:12]:
        H, _ = _refine(pool[candidate], det, gate_px)
        refined.append((support_of(H), H))
    return _result([Alternative(H, support) for support, H in refined], det, gate_px, tried, candidate_count)


def _result(
    refined: list[Alternative], det: DetectionSet, gate_px: float, tried: int, candidate_count: int
) -> BootstrapResult:
    """The search's result from its refined hypotheses: the best by support, and its distinct alternatives."""
    refined = sorted(refined, key=lambda a: -a.support.score)  # stable: ties keep their order
    best = refined[0]
    matched_xy = det.lidar_xy[[p[2] for p in best.support.pairs]] if best.support.pairs else det.lidar_xy
    alternatives = [best]
    for candidate in refined[1:]:
        if distinct_from(candidate.H, [a.H for a in alternatives], matched_xy, gate_px):
            alternatives.append(candidate)
    return BootstrapResult(
        best.H,
        gated_matches(best.H, det, gate_px),
        round(best.support.score),
        tried,
        candidate_count,
        best.support.matches,
        best.support.explained,
        alternatives,
        refined,
    )


def ascended(
    result: BootstrapResult,
    det: DetectionSet,
    gate_px: float,
    box_fraction: float,
    up: float = 1.0,
    steps: int = 20,
) -> BootstrapResult:
    """The search's result after an ascent of every refined hypothesis on the support itself: refit to its own
    one-to-one matches (RANSAC at half the gate) while that raises its support, at most `steps` times.

    The search refines each hypothesis from its gated matches, not from the matches the support counts, so one
    can stop short of the support's optimum: a rival that is a partial copy of H then reads as a distinct
    hypothesis almost as good (seed 916, 1.0 deg bump: a rival 82.5 px from H refused it; climbed, it lands on H).
    """
    support_of = SupportScorer(det, gate_px, box_fraction, up)
    climbed: list[Alternative] = []
    for candidate in result.refined or result.alternatives:
        H, support = candidate.H, candidate.support
        for _ in range(steps):
            if len(support.pairs) < 8:
                break
            xy = det.lidar_xy[[p[2] for p in support.pairs]]
            uv = det.camera_uv[[p[1] for p in support.pairs]]
            try:
                refit = fit_homography(xy, uv, threshold_px=gate_px * 0.5).H
            except DegenerateError:
                break
            refit_support = support_of(refit)
            if refit_support.score <= support.score:
                break
            H, support = refit, refit_support
        climbed.append(Alternative(H, support))
    return _result(climbed, det, gate_px, result.hypotheses, result.candidate_track_pairs)


def _track_hypotheses(
    det: DetectionSet,
    gate_px: float,
    hypotheses: int,
    rng: np.random.Generator,
    lidar_track_gate_m: float,
    camera_track_gate_px: float,
    min_track: int,
) -> tuple[np.ndarray, int, int]:
    """Plausible homographies (S, 3, 3) from pairs of coexisting LiDAR / camera tracks, the number of
    candidate track pairs and of hypotheses tried (none when too few objects are tracked)."""
    camera_tracks = build_tracks([det.camera_uv[r] for r in det.camera_rows], camera_track_gate_px, min_track)
    lidar_tracks = build_tracks([det.lidar_xy[r] for r in det.lidar_rows], lidar_track_gate_m, min_track)
    camera_by_frame = [dict(track) for track in camera_tracks]
    lidar_by_frame = [dict(track) for track in lidar_tracks]
    # per candidate (a LiDAR and a camera track seen together): both track ids and _SAMPLE points spread along each
    # (only the samples are kept: a long bag has tens of thousands of candidates)
    candidates: list[tuple[int, int, np.ndarray, np.ndarray]] = []
    for li, lidar_track in enumerate(lidar_by_frame):
        for ci, camera_track in enumerate(camera_by_frame):
            common = sorted(set(lidar_track) & set(camera_track))
            if len(common) < min_track:
                continue
            xy = np.array([det.lidar_xy[det.lidar_rows[f][lidar_track[f]]] for f in common])
            uv = np.array([det.camera_uv[det.camera_rows[f][camera_track[f]]] for f in common])
            if np.ptp(xy, axis=0).max() < 1.0 or np.ptp(uv, axis=0).max() < 10.0:
                continue  # a still object constrains nothing
            candidates.append((li, ci, _spread_sample(xy), _spread_sample(uv)))
    if len(candidates) < 2:
        return np.zeros((0, 3, 3)), len(candidates), 0
    xy_samples = np.stack([c[2] for c in candidates])
    uv_samples = np.stack([c[3] for c in candidates])
    lidar_ids = np.array([c[0] for c in candidates])
    camera_ids = np.array([c[1] for c in candidates])
    candidate_count = len(candidates)
    del candidates
    first, second = distinct_track_pairs(lidar_ids, camera_ids, hypotheses, rng)

    def plausible(begin: int) -> np.ndarray:
        a, b = first[begin : begin + _CHUNK], second[begin : begin + _CHUNK]
        xy = np.concatenate([xy_samples[a], xy_samples[b]], axis=1)
        uv = np.concatenate([uv_samples[a], uv_samples[b]], axis=1)
        with np.errstate(all="ignore"):
            H = batched_dlt(xy, uv)
            _, depth = batched_project(H, xy)
            H *= np.where(np.median(depth, axis=1) < 0, -1.0, 1.0)[:, None, None]  # in-view points in front
            keep = _batched_plausible(H, xy, uv, fit_px=gate_px / 2)
        return H[keep]

    with ThreadPoolExecutor(2) as workers:  # independent chunks, in order: the same hypotheses as one by one
        kept = list(workers.map(plausible, range(0, len(first), _CHUNK)))
    return (np.concatenate(kept) if kept else np.zeros((0, 3, 3))), candidate_count, len(first)


def distinct_track_pairs(
    lidar_ids: np.ndarray, camera_ids: np.ndarray, most: int, rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray]:
    """(first, second) candidate indices i < j of the pairs of (LiDAR track, camera track) candidates that share
    neither track, in row-major order: all of them, or `most` drawn without replacement when there are more.

    The same pairs as filtering np.triu_indices(N, 1) and drawing from it with rng.choice, without holding
    its N^2 / 2 pairs: a long bag has tens of thousands of candidates (3,000 sweeps: ~7 GB that way)."""
    count = len(lidar_ids)
    # per row i, the pairs (i, j > i) sharing no track: the later candidates less those sharing either track
    # (none shares both: each (LiDAR track, camera track) is one candidate)
    per_row = np.zeros(count, np.int64)
    later_lidar: dict[int, int] = {}
    later_camera: dict[int, int] = {}
    for i in range(count - 1, -1, -1):
        lidar, camera = int(lidar_ids[i]), int(camera_ids[i])
        per_row[i] = count - 1 - i - later_lidar.get(lidar, 0) - later_camera.get(camera, 0)
        later_lidar[lidar] = later_lidar.get(lidar, 0) + 1
        later_camera[camera] = later_camera.get(camera, 0) + 1
    total = int(per_row.sum())
    chosen = (
        np.sort(rng.choice(total, most, replace=False)) if total > most else np.arange(total, dtype=np.int64)
    )
    row_end = np.cumsum(per_row)
    rows = np.searchsorted(row_end, chosen, side="right")
    first, second = rows.astype(np.int64), np.empty(len(chosen), np.int64)
    for row in np.unique(rows):
        at = np.flatnonzero(rows == row)
        partners = np.flatnonzero(
            (lidar_ids[row + 1 :] != lidar_ids[row]) & (camera_ids[row + 1 :] != camera_ids[row])
        )
        second[at] = partners[chosen[at] - (row_end[row] - per_row[row])] + row + 1
    return first, second


def _refine(
    H: np.ndarray, det: DetectionSet, gate_px: float
) -> tuple[np.ndarray, list[tuple[int, int, int]]]:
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
