"""Track-free hypotheses: homographies from four box pairs of one frame, kept when a camera could make them.

A camera looking at the ground from above makes a homography H = K [r1 r2 t] (K: focal f, principal point
near the image center; r1, r2 orthonormal) that keeps the camera above the ground plane, the image's
horizontal axis near the ground's, and every object it sees in front of it. Four (camera box center, LiDAR
box center) pairs of one frame fix a homography; a random assignment of boxes almost never gives one that
such a camera could make, while the true assignment does (up to the noise of four points). So:

1. Per frame, sample four camera boxes and four distinct LiDAR boxes (ordered): one candidate assignment.
2. Keep it when the triangle orientations of the four points agree on both sides (a homography that keeps
   the points on one side of its horizon preserves them, or reverses all of them), the points are spread,
   and the fitted H decomposes into a plausible camera (`camera_of`: focal, orthogonality of the plane's
   axes, height above the ground, roll, the image's down axis pointing down).
3. The survivors are scored over all frames by the bootstrap's block coverage (match/bootstrap.py).

Cost: one batched 4-point DLT per candidate (about 1 microsecond each on 2 cores); the number of candidates
is fixed by `samples`, never by time, so the result depends only on the input and the seed.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from calibrefine_cli.geometry.homography import batched_dlt, batched_project


@dataclass(frozen=True)
class CameraLimits:
    """What a roadside or vehicle camera looking at the ground may be (loose: four noisy points must pass)."""

    min_focal_widths: float = 0.2  # focal length / image width (a 136 degree horizontal field of view)
    max_focal_widths: float = 5.0  # (11 degrees)
    max_axis_cosine: float = (
        0.6  # |cos| of the angle between the images of the ground's x and y axes (after K)
    )
    max_axis_ratio: float = 1.6  # their length ratio (1 for a pinhole camera)
    min_height_m: float = 0.3  # camera above the plane of the object centers
    max_height_m: float = 150.0
    max_roll_sine: float = 0.45  # the image's horizontal axis against the ground (27 degrees)
    max_down_z: float = -0.1  # the image's down axis must point down (z of its direction, ground frame)


@dataclass(frozen=True)
class CameraEstimate:
    """Per homography (B,): focal [px], axis cosine, axis ratio, camera center (B, 3) [m], roll sine, down z,
    and the scale of K^-1 H (projective depth / depth along the optical axis)."""

    focal_px: np.ndarray
    axis_cosine: np.ndarray
    axis_ratio: np.ndarray
    center: np.ndarray
    roll_sine: np.ndarray
    down_z: np.ndarray
    scale: np.ndarray


def camera_of(H: np.ndarray, image_size: tuple[int, int], up: float = 1.0) -> CameraEstimate:
    """The camera that homographies H (B, 3, 3) (LiDAR ground (x, y) -> pixels, oriented: in-view points at
    positive projective depth) would come from, with the principal point at the image center.

    The focal length is the least-squares solution of the two pinhole constraints on K^-1 H's first two
    columns (orthogonal, equal length); `axis_cosine` and `axis_ratio` say how far they are from holding.
    `up` is +1 when the LiDAR's z axis points away from the ground (-1 for a LiDAR mounted upside down)."""
    width, height = image_size
    shift = np.array([[1.0, 0.0, -width / 2.0], [0.0, 1.0, -height / 2.0], [0.0, 0.0, 1.0]])
    M = shift @ H
    h1, h2 = M[:, :, 0], M[:, :, 1]
    a1 = h1[:, 0] * h2[:, 0] + h1[:, 1] * h2[:, 1]
    b1 = h1[:, 2] * h2[:, 2]
    a2 = h1[:, 0] ** 2 + h1[:, 1] ** 2 - h2[:, 0] ** 2 - h2[:, 1] ** 2
    b2 = h1[:, 2] ** 2 - h2[:, 2] ** 2
    with np.errstate(all="ignore"):
        inverse_square = -(a1 * b1 + a2 * b2) / (a1 * a1 + a2 * a2)  # 1 / f^2
        focal = np.where(inverse_square > 0, 1.0 / np.sqrt(inverse_square), np.nan)
        scale = np.stack([1.0 / focal, 1.0 / focal, np.ones_like(focal)], axis=1)
        g1, g2, g3 = M[:, :, 0] * scale, M[:, :, 1] * scale, M[:, :, 2] * scale
        n1, n2 = np.linalg.norm(g1, axis=1), np.linalg.norm(g2, axis=1)
        cosine = np.sum(g1 * g2, axis=1) / (n1 * n2)
        ratio = n1 / n2
        length = np.sqrt(n1 * n2)
        r1, r2, t = g1 / length[:, None], g2 / length[:, None], g3 / length[:, None]
        r3 = np.cross(r1, r2)
        rotation = np.stack([r1, r2, r3], axis=2)  # columns: the ground's axes in camera coordinates
        center = -np.einsum("bji,bj->bi", rotation, t)  # camera center in ground coordinates
    return CameraEstimate(
        focal_px=focal,
        axis_cosine=cosine,
        axis_ratio=ratio,
        center=center * np.array([1.0, 1.0, up]),
        roll_sine=rotation[:, 0, 2] * up,  # z of the image's right axis
        down_z=rotation[:, 1, 2] * up,  # z of the image's down axis
        scale=length,
    )


def camera_violations(camera: CameraEstimate, width: float, limits: CameraLimits) -> dict[str, np.ndarray]:
    """Per limit of `limits`, (B,) bool: the cameras (`camera_of`) of an image `width` px wide that break it
    (an undefined value breaks it)."""
    ratio = camera.axis_ratio
    with np.errstate(invalid="ignore"):
        return {
            "focal": ~(
                np.isfinite(camera.focal_px)
                & (camera.focal_px >= limits.min_focal_widths * width)
                & (camera.focal_px <= limits.max_focal_widths * width)
            ),
            "axes": ~(
                (np.abs(camera.axis_cosine) <= limits.max_axis_cosine)
                & (ratio <= limits.max_axis_ratio)
                & (ratio >= 1.0 / limits.max_axis_ratio)
            ),
            "height": ~(
                (camera.center[:, 2] >= limits.min_height_m) & (camera.center[:, 2] <= limits.max_height_m)
            ),
            "roll": ~(np.abs(camera.roll_sine) <= limits.max_roll_sine),
            "down": ~(camera.down_z <= limits.max_down_z),
        }


def plausible_cameras(
    H: np.ndarray, image_size: tuple[int, int], limits: CameraLimits, up: float = 1.0
) -> np.ndarray:
    """(B,) bool: homographies H (B, 3, 3) a camera within `limits` could make (see `camera_of`)."""
    violations = camera_violations(camera_of(H, image_size, up), float(image_size[0]), limits)
    return ~np.logical_or.reduce(list(violations.values()))


def camera_problem(
    H: np.ndarray, image_size: tuple[int, int], up: float = 1.0, limits: CameraLimits | None = None
) -> str | None:
    """Why no camera within `limits` (default: `CameraLimits()`) makes the oriented homography H (3, 3), in words
    (the first limit it breaks); None when one could."""
    limits = limits or CameraLimits()
    camera = camera_of(H[None], image_size, up)
    broken = [name for name, bad in camera_violations(camera, float(image_size[0]), limits).items() if bad[0]]
    if not broken:
        return None
    focal, cosine, ratio = camera.focal_px[0], camera.axis_cosine[0], camera.axis_ratio[0]
    if broken[0] == "focal":
        if not np.isfinite(focal):
            return "no focal length maps the ground's two axes to perpendicular directions of one length"
        return (
            f"its focal length would be {focal / image_size[0]:.2f} image widths "
            f"(a camera's is {limits.min_focal_widths:g}-{limits.max_focal_widths:g})"
        )
    if broken[0] == "axes":
        angle = float(np.degrees(np.arccos(np.clip(cosine, -1.0, 1.0))))
        return (
            f"the ground's two axes would meet at {angle:.0f} deg with a length ratio of {ratio:.2f} "
            "(90 deg and 1 for a camera)"
        )
    if broken[0] == "height":
        return f"the camera would stand {camera.center[0, 2]:.1f} m from the ground plane"
    if broken[0] == "roll":
        return f"the image would be rolled {np.degrees(np.arcsin(np.clip(camera.roll_sine[0], -1, 1))):.0f} deg against the ground"
    return "the image's down axis would point up, away from the ground"


def _orientation(points: np.ndarray, a: int, b: int, c: int) -> np.ndarray:
    """(B,) sign of the triangle (a, b, c) of points (B, 4, 2)."""
    first = points[:, b] - points[:, a]
    second = points[:, c] - points[:, a]
    return np.sign(first[:, 0] * second[:, 1] - first[:, 1] * second[:, 0])


TRIANGLES = ((0, 1, 2), (0, 1, 3), (0, 2, 3), (1, 2, 3))


def orientation_consistent(xy: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """(B,) bool: the four triangles of xy (B, 4, 2) and uv (B, 4, 2) all keep or all reverse their orientation."""
    agreement = np.stack([_orientation(xy, *t) * _orientation(uv, *t) for t in TRIANGLES], axis=1)
    return np.all(agreement == 1, axis=1) | np.all(agreement == -1, axis=1)


def spread_enough(points: np.ndarray, minimum: float) -> np.ndarray:
    """(B,) bool: every two of the four points (B, 4, 2) lie at least `minimum` apart."""
    distance = np.linalg.norm(points[:, :, None, :] - points[:, None, :, :], axis=3)
    distance[:, np.arange(4), np.arange(4)] = np.inf
    return distance.min(axis=(1, 2)) >= minimum


def _sample_pairs(
    camera_counts: np.ndarray, lidar_counts: np.ndarray, count: int, window: int, rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """`count` samples of four (frame, camera index, LiDAR index) pairs, frames (count, 4) drawn from a window
    of `window` consecutive usable frames; returns frames, camera and LiDAR indices, each (count, 4)."""
    frames = len(camera_counts)
    base = rng.integers(0, max(1, frames - window + 1), count)
    frame = np.minimum(base[:, None] + rng.integers(0, window, (count, 4)), frames - 1)
    camera = (rng.random((count, 4)) * camera_counts[frame]).astype(np.int64)
    lidar = (rng.random((count, 4)) * lidar_counts[frame]).astype(np.int64)
    return frame, camera, lidar


def _distinct(frame: np.ndarray, index: np.ndarray) -> np.ndarray:
    """(B,) bool: the four (frame, index) of each row name four different detections."""
    key = frame * 100_000 + index
    ordered = np.sort(key, axis=1)
    return np.all(ordered[:, 1:] != ordered[:, :-1], axis=1)


def frame_hypotheses(
    camera_uv: list[np.ndarray],
    lidar_xy: list[np.ndarray],
    image_size: tuple[int, int],
    samples: int,
    rng: np.random.Generator,
    limits: CameraLimits | None = None,
    up: float = 1.0,
    window: int = 6,
    chunk: int = 50000,
) -> np.ndarray:
    """Plausible homographies (S, 3, 3) from four box pairs of nearby frames.

    camera_uv: per frame, (C, 2) camera box centers [px]; lidar_xy: per frame, (L, 2) LiDAR box centers
    [m]. `samples` candidate assignments are drawn: half take their four pairs from one frame, half from a
    window of `window` consecutive frames that have detections on both sides (an object that moved between
    them gives two distinct points, so sparse frames add up without tracks). Deterministic for a given
    generator state."""
    limits = limits or CameraLimits()
    usable = [f for f in range(len(camera_uv)) if len(camera_uv[f]) >= 1 and len(lidar_xy[f]) >= 1]
    if not usable or samples <= 0:
        return np.zeros((0, 3, 3))
    camera_counts = np.array([len(camera_uv[f]) for f in usable])
    lidar_counts = np.array([len(lidar_xy[f]) for f in usable])
    camera_offsets = np.concatenate([[0], np.cumsum(camera_counts)[:-1]])
    lidar_offsets = np.concatenate([[0], np.cumsum(lidar_counts)[:-1]])
    all_uv = np.concatenate([camera_uv[f] for f in usable])
    all_xy = np.concatenate([lidar_xy[f] for f in usable])
    min_px = 0.01 * image_size[0]
    kept: list[np.ndarray] = []
    for begin in range(0, samples, chunk):
        size = min(chunk, samples - begin)
        span = 1 if (begin // chunk) % 2 == 0 else window
        frame, camera, lidar = _sample_pairs(camera_counts, lidar_counts, size, span, rng)
        camera_rows, lidar_rows = camera_offsets[frame] + camera, lidar_offsets[frame] + lidar
        good = _distinct(frame, camera) & _distinct(frame, lidar)
        uv, xy = all_uv[camera_rows[good]], all_xy[lidar_rows[good]]
        good = orientation_consistent(xy, uv) & spread_enough(xy, 0.5) & spread_enough(uv, min_px)
        if not good.any():
            continue
        xy, uv = xy[good], uv[good]
        with np.errstate(all="ignore"):
            H = batched_dlt(xy, uv)
            _, depth = batched_project(H, xy)
            H *= np.where(np.median(depth, axis=1) < 0, -1.0, 1.0)[:, None, None]
            in_front = np.all(batched_project(H, xy)[1] > 0, axis=1)
        finite = np.all(np.isfinite(H.reshape(len(H), -1)), axis=1) & in_front
        H = H[finite]
        kept.append(H[plausible_cameras(H, image_size, limits, up)])
    return np.concatenate(kept) if kept else np.zeros((0, 3, 3))


def height_consistency(ratio: np.ndarray) -> np.ndarray:
    """(N,) weight in [0, 1] of observed / predicted box heights: 1 within a factor 2, 0 beyond a factor 4."""
    with np.errstate(divide="ignore", invalid="ignore"):
        factor = np.abs(np.log2(np.where(ratio > 0, ratio, np.nan)))
    return np.where(np.isfinite(factor), np.clip(2.0 - factor, 0.0, 1.0), 1.0)


@dataclass(frozen=True)
class Support:
    """How well one homography explains the detections of a set of frames."""

    score: float  # sum of match weights minus the miss penalty (the quantity hypotheses are ranked by)
    matches: int  # one-to-one matches within the gate
    explained: float  # share of the camera boxes (in frames with LiDAR detections) matched
    misses: int  # LiDAR objects projected well inside the image with no camera box left to match
    pairs: list[tuple[int, int, int]]  # (frame, camera row, lidar row)
    coverage: (
        float  # matches counted per image block with a cap (a static false box counts once, not per frame)
    )
    # (F, 2) float64: each scored frame (with LiDAR detections) and its share of `score`, in frame order
    frame_scores: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))


def _frame_matches(
    H: np.ndarray,
    uv: np.ndarray,
    xy: np.ndarray,
    camera_heights: np.ndarray,
    lidar_heights: np.ndarray,
    gates: np.ndarray,
    image_size: tuple[int, int],
    camera: tuple[float, float],
) -> tuple[np.ndarray, np.ndarray, np.ndarray, int]:
    """One frame of `assignment_support`: (K,) weights of the kept matches, their LiDAR and camera indices, and
    the LiDAR objects projected inside the image that no box explains. camera: (focal px, scale) of H."""
    from calibrefine_cli.geometry.homography import project, projective_depth
    from calibrefine_cli.geometry.sampling import greedy_match

    focal, scale = camera
    width, height = image_size
    depth = projective_depth(H, xy)
    projected = project(H, xy)
    projected[depth <= 0] = np.nan
    inside = (
        (projected[:, 0] > 0.05 * width)
        & (projected[:, 0] < 0.95 * width)
        & (projected[:, 1] > 0.05 * height)
        & (projected[:, 1] < 0.95 * height)
    )
    if len(uv) == 0:
        empty = np.zeros(0, np.int64)
        return np.zeros(0), empty, empty, int(inside.sum())
    distance = np.linalg.norm(projected[:, None, :] - uv[None, :, :], axis=2)
    distance = np.where(np.isfinite(distance), distance, np.inf)
    relative = distance / gates[None, :]
    matched = np.array(greedy_match(relative, 1.0), np.int64).reshape(-1, 2)
    lidar_index, camera_index = matched[:, 0], matched[:, 1]
    weight = 1.0 - relative[lidar_index, camera_index]  # matched pairs are in front: depth > 0
    if np.isfinite(focal):
        predicted = focal * scale * lidar_heights[lidar_index] / depth[lidar_index]
        with np.errstate(divide="ignore", invalid="ignore"):
            weight = weight * height_consistency(camera_heights[camera_index] / predicted)
    kept = weight > 0
    matched_lidar = np.zeros(len(xy), bool)
    matched_lidar[lidar_index[kept]] = True
    return weight[kept], lidar_index[kept], camera_index[kept], int((inside & ~matched_lidar).sum())


def assignment_support(
    H: np.ndarray,
    camera_uv: list[np.ndarray],
    camera_heights: list[np.ndarray],
    lidar_xy: list[np.ndarray],
    lidar_heights: list[np.ndarray],
    gates: list[np.ndarray],
    image_size: tuple[int, int],
    frames: list[int],
    miss_weight: float = 0.25,
    unexplained_weight: float = 0.5,
    up: float = 1.0,
    block_px: float = 80.0,
    block_cap: int = 3,
) -> Support:
    """Support of H (3, 3) over `frames`: greedy one-to-one matches of projected LiDAR centers to camera box
    centers within each box's gate (pixels), each weighted by closeness (1 - d / gate) and by how well the
    box height (pixels) agrees with the object's height (m) seen by the camera H implies; minus
    `miss_weight` per LiDAR object projected inside the image (a 5 % margin) that no box explains and
    `unexplained_weight` per camera box (in a frame with LiDAR detections) that no LiDAR object explains.
    `coverage` counts the matched boxes per block_px x block_px image block, at most `block_cap` per block
    over all frames: a false box and a cluster that stand in one place count once, moving objects all over.

    Per frame f: camera_uv[f] (C, 2), camera_heights[f] (C,), gates[f] (C,), lidar_xy[f] (L, 2), lidar_heights[f] (L,).
    Rows in the returned pairs are positions within each frame's arrays."""
    camera = camera_of(H[None], image_size, up)
    focal, scale = float(camera.focal_px[0]), float(camera.scale[0])
    matched_weight = 0.0
    matches = misses = boxes = 0
    pairs: list[tuple[int, int, int]] = []
    matched_uv: list[np.ndarray] = []
    frame_scores: list[tuple[int, float]] = []
    for frame in frames:
        uv, xy = camera_uv[frame], lidar_xy[frame]
        if len(xy) == 0:
            continue
        boxes += len(uv)
        weight, lidar_index, camera_index, missed = _frame_matches(
            H, uv, xy, camera_heights[frame], lidar_heights[frame], gates[frame], image_size, (focal, scale)
        )
        frame_scores.append(
            (
                frame,
                float(weight.sum()) - miss_weight * missed - unexplained_weight * (len(uv) - len(weight)),
            )
        )
        matched_weight += float(weight.sum())
        matches += len(weight)
        misses += missed
        pairs.extend((frame, int(c), int(lidar)) for c, lidar in zip(camera_index, lidar_index, strict=True))
        matched_uv.extend(uv[camera_index])
    total = matched_weight - miss_weight * misses - unexplained_weight * (boxes - matches)
    return Support(
        total,
        matches,
        matches / boxes if boxes else 0.0,
        misses,
        pairs,
        block_coverage(matched_uv, block_px, block_cap),
        np.array(sorted(frame_scores), float).reshape(-1, 2),
    )


def block_coverage(points: list[np.ndarray], block_px: float, cap: int) -> float:
    """Points (each (2,) px) counted per block_px image block, at most `cap` per block."""
    if not points:
        return 0.0
    blocks = np.floor(np.array(points) / block_px).astype(np.int64)
    _, counts = np.unique(blocks, axis=0, return_counts=True)
    return float(np.minimum(counts, cap).sum())
