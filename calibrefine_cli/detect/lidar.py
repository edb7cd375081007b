"""LiDAR detection: a range-image background over the sweeps, foreground points, DBSCAN clusters.

The background of each (ring, azimuth) cell is a high percentile of its range over sweeps sampled
across the bag; a point nearer than its cell's background by a margin is foreground. The ground
plane z = a x + b y + c is fitted by RANSAC to background points, and foreground points close to it
are dropped before clustering.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from calibrefine_cli.config import LidarDetectConfig
from calibrefine_cli.errors import InputError


@dataclass(frozen=True)
class Clusters:
    centers: np.ndarray  # (N, 3) float64 mean x, y, z of the cluster's points, m (LiDAR frame)
    footprints: np.ndarray  # (N, 2) float64 center of the minimum-area rectangle of x, y, m
    extents: np.ndarray  # (N, 3) float64 sizes along the rectangle's axes and z, m
    counts: np.ndarray  # (N,) int64 points
    intensity: np.ndarray  # (N, 2) float64 mean, std of intensity
    samples: np.ndarray  # (N, P, 4) float32 x, y, z relative to center [m], intensity / 100
    labels: np.ndarray  # (N,) str ('' when unknown)
    scores: np.ndarray  # (N,) float64

    @staticmethod
    def empty(sample_points: int) -> Clusters:
        return Clusters(
            np.zeros((0, 3)),
            np.zeros((0, 2)),
            np.zeros((0, 3)),
            np.zeros(0, np.int64),
            np.zeros((0, 2)),
            np.zeros((0, sample_points, 4), np.float32),
            np.zeros(0, dtype="<U16"),
            np.zeros(0),
        )


def ring_and_azimuth(points: np.ndarray, bins: int, rings: int) -> tuple[np.ndarray, np.ndarray]:
    """Range-image cell of each point: ring (from the field, or elevation bins) and azimuth bin."""
    azimuth = np.arctan2(points[:, 1], points[:, 0])
    column = ((azimuth + np.pi) / (2 * np.pi) * bins).astype(np.int64) % bins
    ring = points[:, 4].astype(np.int64)
    if ring.size and ring.min() < 0:
        elevation = np.arctan2(points[:, 2], np.hypot(points[:, 0], points[:, 1]))
        ring = np.clip(((elevation + 0.6) / 1.2 * rings).astype(np.int64), 0, rings - 1)
    return np.clip(ring, 0, rings - 1), column


def fit_ground(
    points: np.ndarray, rng: np.random.Generator, threshold: float = 0.08, iterations: int = 300
) -> np.ndarray:
    """RANSAC plane z = a x + b y + c (m) through the lowest, mostly ground points; returns (a, b, c)."""
    if len(points) < 50:
        raise InputError(
            "too few background points to fit the ground plane; is the cloud empty or all foreground?"
        )
    candidates = points[rng.choice(len(points), min(len(points), 20000), replace=False), :3]
    best_inliers = np.zeros(len(candidates), bool)
    design = np.column_stack([candidates[:, 0], candidates[:, 1], np.ones(len(candidates))])
    for _ in range(iterations):
        sample = candidates[rng.choice(len(candidates), 3, replace=False)]
        matrix = np.column_stack([sample[:, 0], sample[:, 1], np.ones(3)])
        if abs(np.linalg.det(matrix)) < 1e-6:
            continue
        plane = np.linalg.solve(matrix, sample[:, 2])
        if np.hypot(plane[0], plane[1]) > 0.35:  # steeper than ~19 degrees is not the ground
            continue
        inliers = np.abs(design @ plane - candidates[:, 2]) < threshold
        if inliers.sum() > best_inliers.sum():
            best_inliers = inliers
    if best_inliers.sum() < 30:
        raise InputError("no ground plane found in the LiDAR background; check the cloud topic")
    plane, *_ = np.linalg.lstsq(design[best_inliers], candidates[best_inliers, 2], rcond=None)
    return np.asarray(plane, float)


def nan_percentile(stack: np.ndarray, percent: float) -> np.ndarray:
    """Percentile over axis 0 ignoring NaN, linear interpolation (as np.nanpercentile, which loops
    in Python per cell and is ~50x slower on a range-image stack); NaN where a cell has no value.

    stack: (S, ...) float; returns (...) float of the same dtype."""
    ordered = np.sort(stack, axis=0)  # NaN sorts last
    valid = np.isfinite(ordered).sum(axis=0)
    position = percent / 100.0 * np.maximum(valid - 1, 0)
    lower = np.floor(position).astype(np.int64)
    upper = np.minimum(lower + 1, np.maximum(valid - 1, 0))
    low_value = np.take_along_axis(ordered, lower[None], axis=0)[0]
    high_value = np.take_along_axis(ordered, upper[None], axis=0)[0]
    result = low_value + (high_value - low_value) * (position - lower)
    return np.where(valid > 0, result, np.nan).astype(stack.dtype)


class RangeBackground:
    """Per-cell background range from sampled sweeps, plus the ground plane."""

    def __init__(self, sweeps: list[np.ndarray], config: LidarDetectConfig, seed: int = 0) -> None:
        self.config = config
        nonempty = [sweep for sweep in sweeps if len(sweep)]
        if not nonempty:
            raise InputError("every sampled LiDAR sweep is empty; check the cloud topic")
        rings_present = [int(sweep[:, 4].max()) + 1 for sweep in nonempty if sweep[:, 4].max() >= 0]
        self.rings = max(rings_present) if rings_present else 64
        stack = np.full((len(nonempty), self.rings, config.azimuth_bins), np.nan, np.float32)
        for index, sweep in enumerate(nonempty):
            ring, column = ring_and_azimuth(sweep, config.azimuth_bins, self.rings)
            stack[index, ring, column] = np.linalg.norm(sweep[:, :3], axis=1)
        background = nan_percentile(stack, 90.0)
        background = np.where(np.isfinite(background), background, np.inf).astype(np.float32)
        # the nearest background over +-1 azimuth bins absorbs azimuth jitter at bin edges
        self.background = np.minimum(
            background, np.minimum(np.roll(background, 1, axis=1), np.roll(background, -1, axis=1))
        )
        sample = nonempty[len(nonempty) // 2]
        static = sample[~self._foreground_mask(sample)]
        self.ground = fit_ground(static, np.random.default_rng(seed))

    def _foreground_mask(self, sweep: np.ndarray) -> np.ndarray:
        ring, column = ring_and_azimuth(sweep, self.config.azimuth_bins, self.rings)
        distance = np.linalg.norm(sweep[:, :3], axis=1)
        return distance < self.background[ring, column] - self.config.foreground_margin_m

    def height_above_ground(self, points: np.ndarray) -> np.ndarray:
        a, b, c = self.ground
        return (points[:, 2] - (a * points[:, 0] + b * points[:, 1] + c)) / np.sqrt(1 + a * a + b * b)

    def foreground(self, sweep: np.ndarray) -> np.ndarray:
        """(M, 5) foreground points of a sweep (range-limited, ground removed)."""
        if len(sweep) == 0:
            return sweep
        distance = np.hypot(sweep[:, 0], sweep[:, 1])
        keep = self._foreground_mask(sweep)
        keep &= (distance >= self.config.min_range_m) & (distance <= self.config.max_range_m)
        keep &= self.height_above_ground(sweep) > self.config.ground_margin_m
        return sweep[keep]

    def detect(self, sweep: np.ndarray, rng: np.random.Generator) -> Clusters:
        return cluster_points(self.foreground(sweep), self.config, rng)


def cluster_points(points: np.ndarray, config: LidarDetectConfig, rng: np.random.Generator) -> Clusters:
    """DBSCAN (scikit-learn) over foreground points (or their voxel centroids, weighted by point
    count, when `config.voxel_m` > 0), then per-cluster summaries."""
    from sklearn.cluster import DBSCAN

    if len(points) < config.min_cluster_points:
        return Clusters.empty(config.sample_points)
    # z is compressed so that the vertical gap between rings at long range does not split an object
    scaled = points[:, :3].astype(np.float64) * np.array([1.0, 1.0, config.z_scale])
    if config.voxel_m > 0:
        # DBSCAN over voxel centroids weighted by their point counts: the same clusters (to within a
        # voxel at a cluster's rim) at a fraction of the neighbour queries of a dense car's points
        keys = np.floor(scaled / config.voxel_m).astype(np.int64)
        keys -= keys.min(axis=0)
        span = keys.max(axis=0) + 1
        flat = (keys[:, 0] * span[1] + keys[:, 1]) * span[2] + keys[:, 2]
        _, voxel_of_point, weights = np.unique(flat, return_inverse=True, return_counts=True)
        centroids = np.zeros((len(weights), 3))
        np.add.at(centroids, voxel_of_point, scaled)
        centroids /= weights[:, None]
        labels = weighted_dbscan(centroids, weights, config.eps_m, config.min_points)[voxel_of_point]
    else:
        labels = DBSCAN(eps=config.eps_m, min_samples=config.min_points, algorithm="ball_tree").fit_predict(
            scaled
        )
    groups = [np.flatnonzero(labels == label) for label in range(labels.max() + 1)]
    if config.split_width_m > 0:
        groups = split_merged(scaled, groups, config)
    if config.split_small_length_m > 0:
        groups = split_small(scaled, groups, config)
    if config.fragment_merge:
        groups = merge_fragments(points, groups, config)
    return summarize_clusters(points, groups, config, rng)


def split_merged(scaled: np.ndarray, groups: list[np.ndarray], config: LidarDetectConfig) -> list[np.ndarray]:
    """Split clusters wider than any vehicle (`split_width_m`, the short side of their x, y footprint):
    DBSCAN joins objects less than its radius apart, such as two cars side by side. Such a cluster is
    clustered again at smaller radii (`eps_m` x 0.7, x 0.7^2, ... down to `split_min_eps_m`) until it
    falls apart into pieces of at least `min_cluster_points`; every point goes to its nearest piece, and
    a piece still too wide is split again. A cluster that does not fall apart is kept whole.

    scaled (N, 3) the DBSCAN coordinates (m, z scaled); groups: index arrays into them. Returns the groups."""
    import cv2
    from sklearn.cluster import DBSCAN

    def width(members: np.ndarray) -> float:
        _, (w, h), _ = cv2.minAreaRect(scaled[members, :2].astype(np.float32))
        return float(min(w, h))

    radii = [config.eps_m * 0.7**k for k in range(1, 20) if config.eps_m * 0.7**k >= config.split_min_eps_m]

    def split(members: np.ndarray, level: int) -> list[np.ndarray]:
        if len(members) < 2 * config.min_cluster_points or width(members) <= config.split_width_m:
            return [members]
        for index in range(level, len(radii)):
            labels = DBSCAN(eps=radii[index], min_samples=config.min_points).fit_predict(scaled[members])
            sizes = np.bincount(labels[labels >= 0], minlength=1)
            big = np.flatnonzero(sizes >= config.min_cluster_points)
            if len(big) >= 2:
                owner = nearest_piece(scaled[members], labels, np.isin(labels, big))
                return [part for label in big for part in split(members[owner == label], index + 1)]
        return [members]

    return [part for group in groups for part in split(group, 0)]


def nearest_piece(points: np.ndarray, labels: np.ndarray, kept: np.ndarray) -> np.ndarray:
    """(N,) piece label of every point (N, 3): its own where `kept` (N,) bool, else that of the nearest kept point."""
    from scipy.spatial import cKDTree

    _, nearest = cKDTree(points[kept]).query(points, k=1)
    return np.asarray(labels[kept][nearest])


def split_small(scaled: np.ndarray, groups: list[np.ndarray], config: LidarDetectConfig) -> list[np.ndarray]:
    """Split the clusters of small objects that are two objects close together (two pedestrians walking
    side by side or one behind the other, a pedestrian beside a cyclist): DBSCAN's radius (`eps_m`, 1.5 m)
    joins them. A cluster whose x, y footprint is no longer than `split_small_length_m` (shorter than any
    whole car) is clustered again at the tighter radius `split_small_eps_m`; when that gives two or more
    pieces of at least `min_cluster_points`, every point goes to its nearest piece. One person's or one
    cyclist's points lie closer together than that radius, so they stay whole.

    scaled (N, 3) the DBSCAN coordinates (m, z scaled); groups: index arrays into them. Returns the groups,
    each split cluster's pieces in its place."""
    import cv2
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components
    from scipy.spatial import cKDTree

    def short(members: np.ndarray) -> bool:
        _, (width, length), _ = cv2.minAreaRect(scaled[members, :2].astype(np.float32))
        return max(width, length) <= config.split_small_length_m

    candidates = [i for i, g in enumerate(groups) if len(g) >= 2 * config.min_cluster_points and short(g)]
    if not candidates:
        return groups
    # the tighter clustering of all candidates at once: DBSCAN with min_samples 2 is single linkage, the connected
    # components of the point pairs within the radius (pairs across two clusters left out)
    stacked = np.concatenate([groups[i] for i in candidates])
    owner = np.repeat(np.arange(len(candidates)), [len(groups[i]) for i in candidates])
    pairs = cKDTree(scaled[stacked]).query_pairs(config.split_small_eps_m, output_type="ndarray")
    pairs = pairs[owner[pairs[:, 0]] == owner[pairs[:, 1]]]
    graph = coo_matrix((np.ones(len(pairs)), (pairs[:, 0], pairs[:, 1])), shape=(len(stacked), len(stacked)))
    component = connected_components(graph, directed=False)[1]
    large = np.bincount(component)[component] >= config.min_cluster_points
    pieces_of: dict[int, list[np.ndarray]] = {}
    offset = 0
    for index in candidates:
        members = groups[index]
        own = slice(offset, offset + len(members))
        offset += len(members)
        pieces = np.unique(component[own][large[own]])
        if len(pieces) < 2:
            continue
        piece_of_point = nearest_piece(scaled[members], component[own], large[own])
        pieces_of[index] = [members[piece_of_point == piece] for piece in pieces]
    return [part for index, group in enumerate(groups) for part in pieces_of.get(index, [group])]


def merge_fragments(
    points: np.ndarray, groups: list[np.ndarray], config: LidarDetectConfig
) -> list[np.ndarray]:
    """Join clusters that are two fragments of one far object: at long range a few rings hit an
    object, the lower ones on its near side and the upper ones on its top, farther away, and the two
    can lie more than the DBSCAN radius apart. Two clusters are joined when they overlap in azimuth
    (`fragment_azimuth_overlap` of the narrower one's span), lie within `fragment_gap_m` in x, y, the
    farther one's median height is at least `fragment_min_rise_m` above the nearer one's, and their
    joined footprint fits one vehicle (`fragment_max_width_m` x `fragment_max_length_m`). Two objects
    one behind the other rarely pass: the far one's visible part is not above the near one's.
    A farther fragment whose points all come from one ring (the line one ring draws along a roof, often less
    than `fragment_min_rise_m` above the body's median) need only rise `fragment_line_min_rise_m`.

    points (N, 5) x, y, z [m], intensity, ring (-1: unknown); groups: index arrays into points. Returns the
    joined groups (unions of groups)."""
    import cv2
    from scipy.spatial import cKDTree

    if len(groups) < 2:
        return groups
    xy = [points[g, :2].astype(np.float64) for g in groups]
    low = np.array([c.min(axis=0) for c in xy])
    high = np.array([c.max(axis=0) for c in xy])
    gap_limit = config.fragment_gap_m
    # bounding boxes more than the gap apart on an axis, for every pair at once: (G, G), [i, j] = low[i] - high[j]
    apart = (low[:, None, :] - high[None, :, :] > gap_limit).any(axis=2)
    candidates = np.argwhere(np.triu(~(apart | apart.T), 1))  # (i, j), i < j, in row order
    if not len(candidates):
        return groups
    # the other summaries only of the clusters in a candidate pair (most are not)
    direction = np.zeros((len(groups), 2))
    distance, height = np.zeros(len(groups)), np.zeros(len(groups))
    one_ring = np.zeros(len(groups), bool)
    rings = points[:, 4].astype(np.int64)
    for k in np.unique(candidates).tolist():
        cluster_xy, members = xy[k], groups[k]
        direction[k] = cluster_xy.mean(axis=0)
        distance[k] = middle_value(np.hypot(cluster_xy[:, 0], cluster_xy[:, 1]))
        height[k] = middle_value(points[members, 2])
        one_ring[k] = rings[members[0]] >= 0 and bool(np.all(rings[members] == rings[members[0]]))
    direction /= np.maximum(np.linalg.norm(direction, axis=1, keepdims=True), 1e-9)
    parent = list(range(len(groups)))

    def root(index: int) -> int:
        while parent[index] != index:
            parent[index] = parent[parent[index]]
            index = parent[index]
        return index

    for i, j in candidates.tolist():
        near, far = (i, j) if distance[i] <= distance[j] else (j, i)
        least_rise = config.fragment_line_min_rise_m if one_ring[far] else config.fragment_min_rise_m
        if height[far] - height[near] < least_rise:
            continue
        # azimuth spans measured from the near fragment's direction (no wrap-around)
        reference = direction[near]
        spans = []
        for k in (near, far):
            angle = np.arctan2(reference[0] * xy[k][:, 1] - reference[1] * xy[k][:, 0], xy[k] @ reference)
            spans.append((angle.min(), angle.max()))
        shared = min(spans[0][1], spans[1][1]) - max(spans[0][0], spans[1][0])
        narrower = max(min(spans[0][1] - spans[0][0], spans[1][1] - spans[1][0]), 1e-4)
        if shared / narrower < config.fragment_azimuth_overlap:
            continue
        gap, _ = cKDTree(xy[near]).query(xy[far], k=1)
        if gap.min() >= gap_limit:
            continue
        members = np.concatenate([xy[near], xy[far]]).astype(np.float32)
        _, (w, h), _ = cv2.minAreaRect(members)
        if min(w, h) > config.fragment_max_width_m or max(w, h) > config.fragment_max_length_m:
            continue
        parent[root(i)] = root(j)
    joined: dict[int, list[np.ndarray]] = {}
    for index, group in enumerate(groups):
        joined.setdefault(root(index), []).append(group)
    return [np.sort(np.concatenate(parts)) for parts in joined.values()]


def middle_value(values: np.ndarray) -> np.floating:
    """The median of a non-empty (N,) float array without NaN, in its dtype: `np.median(values)`, to the bit, at a
    fraction of its cost on the few hundred points of a cluster."""
    half = len(values) // 2
    if len(values) % 2:
        return np.partition(values, half)[half]
    low, high = np.partition(values, (half - 1, half))[half - 1 : half + 1]
    return (low + high) / 2


def point_sample(picked: np.ndarray, center: np.ndarray) -> np.ndarray:
    """(P, 4) float32 sample of picked (P, >= 4) points: x, y, z relative to `center` (3,), m, and intensity / 100."""
    sample = np.empty((len(picked), 4), np.float32)
    sample[:, :3] = picked[:, :3] - center
    sample[:, 3] = picked[:, 3] / 100.0
    return sample


def weighted_dbscan(points: np.ndarray, weights: np.ndarray, eps: float, min_samples: int) -> np.ndarray:
    """(N,) DBSCAN labels (-1 noise) of points (N, D) with sample weights (N,): the labels of
    scikit-learn's DBSCAN(eps, min_samples, algorithm="ball_tree").fit_predict(points, sample_weight=weights).

    scikit-learn sums the weights of each neighbourhood in a Python loop (half its run time on ~500
    voxels); here the sums are one vectorized reduction and scikit-learn's own cluster expansion
    (`dbscan_inner`) does the rest. Without that internal function, scikit-learn's DBSCAN is used."""
    from sklearn.cluster import DBSCAN

    try:
        from sklearn.cluster._dbscan_inner import dbscan_inner
        from sklearn.neighbors import BallTree
    except ImportError:  # pragma: no cover - depends on the installed scikit-learn
        return DBSCAN(eps=eps, min_samples=min_samples, algorithm="ball_tree").fit_predict(
            points, sample_weight=weights
        )
    neighborhoods = BallTree(points).query_radius(points, r=eps)
    sizes = np.fromiter(map(len, neighborhoods), dtype=np.int64, count=len(neighborhoods))
    starts = np.concatenate([[0], np.cumsum(sizes)[:-1]])  # every point is its own neighbour: sizes >= 1
    weighted = np.add.reduceat(np.asarray(weights, np.float64)[np.concatenate(neighborhoods)], starts)
    core = np.asarray(weighted >= min_samples, dtype=np.uint8)
    labels = np.full(len(points), -1, dtype=np.intp)
    dbscan_inner(core, neighborhoods, labels)
    return labels


def summarize_clusters(
    points: np.ndarray,
    groups: list[np.ndarray],
    config: LidarDetectConfig,
    rng: np.random.Generator,
    labels: list[str] | None = None,
    scores: list[float] | None = None,
) -> Clusters:
    import cv2

    kept = []
    for index, members in enumerate(groups):
        if len(members) < config.min_cluster_points:
            continue
        cluster = points[members]
        (fx, fy), (w, h), _ = cv2.minAreaRect(cluster[:, :2].astype(np.float32))
        height = float(cluster[:, 2].max() - cluster[:, 2].min())
        if max(w, h) > config.max_cluster_extent_m:
            continue
        center = cluster[:, :3].mean(axis=0)
        choice = rng.choice(len(cluster), config.sample_points, replace=len(cluster) < config.sample_points)
        sample = point_sample(cluster[choice], center)
        kept.append(
            (
                center,
                (fx, fy),
                (max(w, h), min(w, h), height),
                len(cluster),
                (cluster[:, 3].mean(), cluster[:, 3].std()),
                sample,
                labels[index] if labels else "",
                scores[index] if scores else 1.0,
            )
        )
    if not kept:
        return Clusters.empty(config.sample_points)
    return Clusters(
        np.array([k[0] for k in kept], float),
        np.array([k[1] for k in kept], float),
        np.array([k[2] for k in kept], float),
        np.array([k[3] for k in kept], np.int64),
        np.array([k[4] for k in kept], float),
        np.stack([k[5] for k in kept]),
        np.array([k[6] for k in kept], dtype="<U16"),
        np.array([k[7] for k in kept], float),
    )


def clusters_from_boxes(
    points: np.ndarray,
    boxes: list[tuple[np.ndarray, np.ndarray, float, str, float]],
    sample_points: int,
    rng: np.random.Generator,
) -> Clusters:
    """Bring-your-own LiDAR boxes as detections, however few points fall inside them.

    points: (N, >= 4) x, y, z [m], intensity of the sweep; boxes: (center (3,) m, size (3,) m, yaw rad,
    label, score). The center, footprint and size come from the box; the point features (intensity, the
    point sample) from whatever points lie inside it (none: zero intensity and an all-zero sample)."""
    if not boxes:
        return Clusters.empty(sample_points)
    centers, footprints, extents, counts, intensity, samples = [], [], [], [], [], []
    for center, size, yaw, _, _ in boxes:
        members = points[points_in_box(points, center, size, yaw)]
        centers.append(np.asarray(center, float))
        footprints.append(np.asarray(center[:2], float))
        extents.append((max(size[0], size[1]), min(size[0], size[1]), float(size[2])))
        counts.append(len(members))
        if len(members):
            intensity.append((float(members[:, 3].mean()), float(members[:, 3].std())))
            choice = rng.choice(len(members), sample_points, replace=len(members) < sample_points)
            samples.append(point_sample(members[choice], center))
        else:
            intensity.append((0.0, 0.0))
            samples.append(np.zeros((sample_points, 4), np.float32))
    return Clusters(
        np.array(centers, float),
        np.array(footprints, float),
        np.array(extents, float),
        np.array(counts, np.int64),
        np.array(intensity, float),
        np.stack(samples),
        np.array([b[3] for b in boxes], dtype="<U16"),
        np.array([b[4] for b in boxes], float),
    )


def points_in_box(points: np.ndarray, center: np.ndarray, size: np.ndarray, yaw: float) -> np.ndarray:
    """Indices of points inside an oriented 3D box (center (3,), size (3,), yaw rad about z)."""
    relative = points[:, :3] - center
    c, s = np.cos(yaw), np.sin(yaw)
    local_x = c * relative[:, 0] + s * relative[:, 1]
    local_y = -s * relative[:, 0] + c * relative[:, 1]
    inside = (
        (np.abs(local_x) <= size[0] / 2)
        & (np.abs(local_y) <= size[1] / 2)
        & (np.abs(relative[:, 2]) <= size[2] / 2)
    )
    return np.flatnonzero(inside)
