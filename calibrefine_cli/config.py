"""The one typed configuration: every parameter, its default and its unit.

Pixel parameters of the match, coarse and refine stages are stated for a 1920 px wide image and
scale with the actual image width (see `scaled_pixels`).

Each stage reads its own section; a stage's manifest stores the section it ran with, so a result says
how it was made. `calib config dump` prints the whole object as YAML.
"""

from __future__ import annotations

import dataclasses
import math
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, TypeVar

from calibrefine_cli.errors import InputError

if TYPE_CHECKING:
    from _typeshed import DataclassInstance

    Settings = TypeVar("Settings", bound=DataclassInstance)


@dataclass(frozen=True)
class ExtractConfig:
    image_topic: str | None = None  # auto-detected by message type when None
    cloud_topic: str | None = None  # auto-detected by message type when None
    max_dt_s: float = 0.05  # seconds: largest |image stamp - cloud stamp| accepted for a pair
    time_offset_s: float = 0.0  # seconds added to image stamps before pairing (camera clock lag)
    max_frames: int | None = None  # stop after this many pairs (None: all)


@dataclass(frozen=True)
class CameraDetectConfig:
    detector: str = "background"  # background | yolo | import
    weights: str | None = None  # Ultralytics weights file for detector=yolo
    detections_file: str | None = None  # CSV/Parquet of boxes for detector=import
    background_frames: int = 40  # frames sampled over the bag for the median background
    # the background detector learns the empty road from the capture itself; shorter captures are refused (exit 4)
    # before they give misleading boxes. Measured camera precision (recall) on two unseen 10 Hz seeds, 1080p:
    # 6 frames 0.07-0.35 (0.08-0.30), 12 frames 0.36-0.42 (0.44-0.53), 20 frames 0.46-0.71 (0.59-0.78),
    # 32 frames 0.54 (0.70), 120 frames 0.8 (0.8) (docs/short_captures.md)
    min_background_frames: int = 16
    min_background_seconds: float = 1.5  # s of capture (first to last image stamp) the frames must span
    # share of the sampled frames within 16 levels (each channel) of a pixel's median for the median to be its background;
    # below it (traffic covers the spot most of the time) the most populated grey window's median is (0: median)
    background_support: float = 0.5
    scale: float = 0.5  # processing scale of the foreground mask (1.0 = full resolution)
    diff_threshold: float = 28.0  # grey levels (0-255) of brightness-normalized difference
    # the same for a monochrome camera (mono8, grey JPEG): one channel has no colour contrast, so an object near the
    # road's grey needs a finer cut (docs/artifacts.md, "Monochrome cameras")
    mono_diff_threshold: float = 15.0
    min_box_px: int = 12  # pixels at 1920 px width (scaled with the image width): smallest box side
    min_area_px: int = 250  # pixels^2 at 1920 px width (scaled): smallest blob area kept
    crop_px: int = 48  # side of the square crop handed to the matcher
    merge_gap_px: float = (
        24.0  # pixels at 1920 px width: side-by-side fragments this close (same chroma) are one object
    )
    split_chroma: float = (
        6.0  # rg chromaticity x 100: split a blob when its two color clusters lie this far apart (0: never)
    )
    split_min_fraction: float = 0.05  # smallest share of the blob's pixels a split part may have


@dataclass(frozen=True)
class LidarDetectConfig:
    detector: str = "background"  # background | import
    detections_file: str | None = None  # CSV/Parquet of 3D boxes for detector=import
    background_frames: int = 60  # sweeps sampled over the bag for the range-image background
    azimuth_bins: int = 1800  # range-image columns
    foreground_margin_m: float = 0.5  # m: a point is foreground when this much nearer than background
    ground_margin_m: float = 0.25  # m: points this close to the fitted ground plane are dropped
    min_range_m: float = 1.0  # m: points nearer the sensor are dropped
    max_range_m: float = 80.0  # m: points farther from the sensor are dropped
    eps_m: float = 1.5  # m: DBSCAN neighbourhood radius (in x, y; z is compressed)
    min_points: int = 6  # DBSCAN core-point neighbours
    z_scale: float = 0.1  # z is multiplied by this before DBSCAN (ring gaps are vertical)
    voxel_m: float = (
        0.2  # m (z after z_scale): DBSCAN runs on weighted voxel centroids of this size (0: on points)
    )
    min_cluster_points: int = 8  # smallest cluster kept
    # m: clusters wider than this (x, y footprint) hold several objects and are split (0: off; 2.8 raises LiDAR
    # recall by 5-8 points but moved the calibration by -0.5 to +2 %, see docs/artifacts.md)
    split_width_m: float = 0.0
    split_min_eps_m: float = 0.5  # m: to split them, DBSCAN radii eps_m x 0.7, x 0.7^2, ... down to this
    # m: clusters no longer than this (x, y footprint: a pedestrian or cyclist, never a whole car) that fall into
    # pieces at the tighter radius split_small_eps_m are split (two people walking close; 0: off)
    split_small_length_m: float = 3.0
    split_small_eps_m: float = 0.7  # m: the tighter DBSCAN radius for them
    fragment_merge: bool = True  # join the fragments (side, roof) of a far object; see docs/artifacts.md
    fragment_gap_m: float = 3.0  # m: largest x, y gap between two fragments of one object
    fragment_min_rise_m: float = 0.5  # m: the farther fragment lies at least this much higher (its top)
    fragment_line_min_rise_m: float = 0.1  # m: the same for a one-ring fragment (a roof line)
    fragment_azimuth_overlap: float = 0.5  # share of the narrower fragment's azimuth span the other covers
    fragment_max_width_m: float = 3.0  # m: the joined footprint is no wider than one vehicle
    fragment_max_length_m: float = 13.0  # m: ... and no longer than a bus
    max_cluster_extent_m: float = 16.0  # m: clusters larger than this are structure, not objects
    sample_points: int = 128  # fixed-size point sample per cluster for the matcher
    footprint_completion: bool = (
        True  # extend each cluster's footprint away from the sensor to its track's size
    )
    footprint_size_percentile: float = 75.0  # track size: this percentile of the visible lengths and widths
    parallel_min_frames: int = 100  # bags with this many frames detect LiDAR in a worker process (-1: never)


@dataclass(frozen=True)
class MatchConfig:
    model: str | None = None  # CFD checkpoint; None: label-free bootstrap + train on the bag
    labels: str | None = None  # label table of (frame, camera_id, lidar_id) pairs for training
    threshold: float | None = (
        None  # same-probability needed for a match; None: label_free_threshold in label-free mode,
        # F1-best on validation frames with --labels, 0.5 with --model
    )
    label_free_threshold: float = (
        0.005  # best mean F1 over 4 label-free bags (benchmarks/match_threshold.py); 0.3: -1.9 points
    )
    epochs: int = 12  # CFD training epochs, at most (see max_steps)
    # a long bag trains fewer epochs: as many whole epochs as keep the optimizer steps (batches) within
    # max_steps, at least one. 100 steps = 3 epochs of a 300-sweep bag, 8 of the 120-frame sample, 12 below
    # about 80 frames, and one epoch longer than max_steps stops there (200 -> 100 changed the truth-pair AED by
    # -3.4 % to +0.4 % on 11 bags, docs/models.md)
    max_steps: int = 100
    batch_frames: int = 8  # frames per training batch
    # most camera crops one forward and backward pass of training holds: a batch with more runs as consecutive
    # groups of its frames whose gradients add up before one step, so training memory does not grow with the
    # site's density (a frame with more crops is a group of its own; docs/models.md)
    batch_crops: int = 48
    learning_rate: float = 1e-3  # Adam learning rate of the CFD
    weight_decay: float = 5e-4  # Adam weight decay (L2) of the CFD
    warmup_ratio: float = 0.05  # share of the training steps with a linear learning-rate warm-up
    ema_decay: float = 0.995  # decay of the exponential moving average of the weights that is kept
    seed: int = 0  # seed of the CFD initialisation, batches and the label-free search
    device: str = "cpu"  # cpu, cuda or cuda:N for CFD training and inference
    bootstrap_gate_px: float = 40.0  # pixels: a candidate pair is consistent with a hypothesis within this
    bootstrap_hypotheses: int = 300000  # most track-pair hypotheses tried (all pairs when fewer)
    bootstrap_frame_samples: int = (
        1_000_000  # four-box assignments drawn from nearby frames (no tracks needed)
    )
    support_box_fraction: float = 0.5  # the search's gate per box: max(bootstrap_gate_px, this x box height)
    min_confidence: float = (
        0.25  # refuse (exit 4) a label-free search whose evidence is weaker (match/evidence.py)
    )
    pseudo_positive_px: float = 20.0  # pixels: bootstrap pairs this close are pseudo-positives; farther ones
    # (up to bootstrap_gate_px) are left out of the training loss, neither same nor differ
    prior_gate_px: float = 120.0  # pixels: label-free mode only matches pairs the bootstrap H puts this close
    # size-relative gates: each pixel gate above is widened to this many camera-box heights where that is
    # larger, since the box center of a large or near object sits farther from its projected ground center
    pseudo_positive_box_fraction: float = 0.15
    uncertain_box_fraction: float = 0.7  # bootstrap_gate_px widened: the uncertain (left out) zone
    prior_gate_box_fraction: float = 1.0  # the prior gate widened to this many camera-box heights
    # scores averaged along tracks (match/smoothing.py): each tracked pair's logit becomes track_own_weight x its
    # own + the rest x its track pair's mean over +- track_window_frames (0: off); chosen by mean F1 against
    # truth on the 4 label-free bags of benchmarks/match_threshold.py (93.26 % unsmoothed -> 93.75 %; still the best
    # of 8 settings with the geometric order: 93.53 -> 93.78 %)
    track_window_frames: int = 10
    track_own_weight: float = 0.3
    # one-to-one selection (match/run.py select_pairs): pairs at or above the threshold are taken in order of
    # logit - geometry_weight x min(r / geometry_unit_px, 5), r the pixel distance from the camera center to the
    # LiDAR point mean projected by the model's reference homography; it settles competitions between pairs the
    # CFD scores alike (two boxes wanting one merged cluster). 0 turns it off. Chosen on truth-trained scores of
    # site seeds 101 and 102 (match top-1 +0.05 and +0.3 points at 1.0); label-free mean F1 on the 4 bags of
    # benchmarks/match_threshold.py 93.76 % -> 93.84 %
    geometry_weight: float = 1.0
    geometry_unit_px: float = 38.4  # pixels (0.02 image widths)


@dataclass(frozen=True)
class CoarseConfig:
    ransac_threshold_px: float = 25.0  # pixels: RANSAC inlier threshold
    ransac_iterations: int = 5000  # RANSAC iterations
    block_px: int = 80  # pixels: side of a block in block-based sampling
    block_stride: int = 1  # keep every (stride+1)-th block in each direction (paper: skip one)
    min_sampled: int = 32  # fewer block-sampled pairs than this: keep every block, then all inliers
    min_score: float = 0.9  # matches scored below this stay out of the fit (all are used when fewer than
    # min_sampled reach it, or when their RANSAC inliers fill fewer than min_sampled blocks of block_px: an H of a
    # few blocks is extrapolated over the rest of the view): measured over 5 label-free bags, the confident matches
    # give a 1.1 % lower truth AED
    border_margin_px: float = (
        2.0  # pixels, any image size: a box this close to an image edge is cut by it; its
    )
    # center's coordinate across that edge (v for top and bottom, u for the sides) gets no weight in the robust fit


@dataclass(frozen=True)
class RefineConfig:
    interval_frames: int = 100  # N: recalibrate every N frames
    # after the last frame, passes over the final segment's frames: re-match every frame under the H in force and
    # recalibrate, kept while the fair score improves (0: the paper's online pass only; a capture shorter than N
    # frames is then never recalibrated)
    final_passes: int = 10
    border_margin_px: float = (
        2.0  # pixels (any image size): as coarse.border_margin_px, for the recalibrations
    )
    gate_px: float = 40.0  # pixels: greedy-match distance gate
    score_cap_px: float = 40.0  # pixels: truncation of the fair selection score
    block_px: int = 40  # pixels: blocks of the block-based sampling (per frame and of the accumulated set)
    block_stride: int = 0
    # decalibration monitor (refine/monitor.py): a window's mean residual shift against the baseline field, in
    # spreads of the same statistic measured on the run's own stable baseline, whole image and regions
    monitor_window: int = 20  # frames in the tested window
    monitor_baseline_frames: int = 200  # most frames of the baseline before the window
    monitor_threshold: float = 4.0  # spreads (Mahalanobis, per axis) of the window's shift that flag a change
    monitor_regions: int = 2  # regions x regions parts of the image that must agree on the shift's direction
    monitor_min_shift_px: float = 7.5  # pixels: a smaller window shift never flags; re-convergence threshold
    monitor_persist: int = 15  # frames with matches in a row over the threshold before it flags
    monitor_refit_pairs: int = 40  # pairs gathered after a flag before it is verified (or 3 windows)
    # camera motion from the images (detect/motion.py): a step in the image's shift from the first frame is a
    # decalibration flag at its frame, verified like the monitor's
    image_motion: bool = (
        True  # flag the camera's moves that the images show (false: the residual monitor alone)
    )
    image_motion_frames: int = 5  # frames on each side of a step whose median image shifts are compared
    image_motion_threshold: float = 10.0  # spreads of that step statistic over the run (its stable frames)
    image_motion_min_shift_px: float = (
        3.0  # pixels: the smallest image step that is a move (0.25 deg: about 6)
    )
    image_motion_persist: int = 20  # frames the image's new position must hold
    # seconds: the image-stamp offset measured on the moving matches (refine/clock.py) is a warning, with the
    # --time-offset to rerun with, from this size on and when 4 standard errors from 0 (0: never). On about 60 simulated
    # bags without an offset the estimates lay within 0.033 s; 80 ms offsets read 0.043-0.066 s, 60 ms 0.044-0.052 s
    clock_warning_s: float = 0.05


@dataclass(frozen=True)
class AttentionConfig:
    enabled: bool = False  # run the attention refinement after the iterative one (--attention)
    image_size: int = 224  # pixels: square side the image is resized to for the ViT
    patch: int = 16  # pixels: ViT patch side (divides image_size)
    width: int = 64  # token dimension d
    depth: int = 2  # self-attention blocks
    heads: int = 4  # attention heads (divide width)
    tokens: int = 256  # max image points (queries) and LiDAR points (keys) per frame
    # cross-attention distance bias (normalized image units: u and v each span -1..1; 0: off) and the scale of the attended
    # offset o_i; chosen on the two tuning bags (frame-wise against iterative, truth-pair AED, seed 401 / sample):
    # no bias, scale 10: -4.2 / -7.7 %; 0.05, 100: -4.7 / -10.4 %; 0.05, 300: -4.6 / -11.7 %; 0.025, 300: -4.5 / -11.9 %
    locality: float = 0.05
    offset_scale: float = 300.0
    # training epochs; chosen on the two tuning bags (frame-wise against iterative, truth-pair AED, sample /
    # seed 401): 30: -4.6 / +0.5 %, 60: -7.7 / -1.5 %, 100: -7.7 / -4.2 %, 150: -7.3 / -5.6 % (1.5x the time)
    epochs: int = 100
    batch_size: int = 8
    learning_rate: float = 5e-4
    gate_px: float = 40.0  # pixels: pairs used by the self-supervised loss
    balance_block_px: int = 40  # pixels: pairs weigh 1 / (pairs in their block) in loss and judge; 0: 1
    holdout_every: int = 5  # every k-th frame is held out to decide whether H* is kept
    keep_margin: float = 0.01  # H* is kept only if it lowers the held-out AED by at least this fraction
    # frame-wise H_delta averaged over +- this many frames before it is judged and applied (0: off); chosen by
    # truth-pair AED on the distorted seed-401 bag, none of the Table VII seeds (at attention OFFSET_SCALE 50:
    # 0: +0.8 %, 5: -0.6 %, 10: -0.8 %)
    smooth_window_frames: int = 10
    every_k_frames: int = 0  # 0: one update at the end; K>0: an update every K frames (and at monitor flags)
    seed: int = 0  # seed of the attention model initialisation and batches
    device: str = "cpu"  # cpu, cuda or cuda:N for the attention model


@dataclass(frozen=True)
class Config:
    extract: ExtractConfig = field(default_factory=ExtractConfig)
    camera: CameraDetectConfig = field(default_factory=CameraDetectConfig)
    lidar: LidarDetectConfig = field(default_factory=LidarDetectConfig)
    match: MatchConfig = field(default_factory=MatchConfig)
    coarse: CoarseConfig = field(default_factory=CoarseConfig)
    refine: RefineConfig = field(default_factory=RefineConfig)
    attention: AttentionConfig = field(default_factory=AttentionConfig)


def narrowed(cls: type[Settings], section: object) -> Settings:
    """A `cls` (a model's or a training loop's settings) from the same-named fields of a configuration section;
    its other fields keep their defaults."""
    return cls(
        **{f.name: getattr(section, f.name) for f in dataclasses.fields(cls) if hasattr(section, f.name)}
    )


def to_dict(obj: Any) -> dict[str, Any]:
    """A plain-dict view of a config dataclass (for manifests and `config dump`)."""
    return dataclasses.asdict(obj)


def with_updates(section: Any, **updates: Any) -> Any:
    """A copy of a frozen config section with the non-None updates applied."""
    kept = {key: value for key, value in updates.items() if value is not None}
    return dataclasses.replace(section, **kept)


PIXEL_FIELDS = {
    "MatchConfig": ("bootstrap_gate_px", "pseudo_positive_px", "prior_gate_px", "geometry_unit_px"),
    "CoarseConfig": ("ransac_threshold_px", "block_px"),
    "RefineConfig": (
        "gate_px",
        "score_cap_px",
        "block_px",
        "monitor_min_shift_px",
        "image_motion_min_shift_px",
    ),
    "AttentionConfig": ("gate_px", "balance_block_px"),
}


def scaled_pixels(section: Any, image_width: int) -> Any:
    """A copy of a config section with its pixel parameters scaled from 1920 px to `image_width`."""
    factor = image_width / 1920.0
    updates = {}
    for name in PIXEL_FIELDS.get(type(section).__name__, ()):
        value = getattr(section, name)
        updates[name] = type(value)(round(value * factor)) if isinstance(value, int) else value * factor
    return dataclasses.replace(section, **updates)


# keys older versions had, with what to do instead (a config file or a metrics.json block may still hold them)
REMOVED_KEYS = {
    "match.time_budget_s": "training now runs exactly match.epochs epochs, whatever the machine's speed; delete the key",
    "attention.time_budget_s": "training now runs exactly attention.epochs epochs, whatever the machine's speed; delete the key",
    "refine.monitor_z": "the monitor's test is now calibrated on the run's own frames: use refine.monitor_threshold (spreads)",
    "refine.monitor_cell_px": "the monitor now measures its spread on the run's own frames; delete the key",
}


@dataclass(frozen=True)
class Limit:
    """The valid values of one parameter: a closed or open numeric range, or a set of names."""

    low: float = -math.inf
    high: float = math.inf
    low_open: bool = False
    high_open: bool = False
    choices: tuple[str, ...] = ()
    pattern: str | None = None  # a regular expression the whole value matches (e.g. cuda:1)

    def allows(self, value: Any) -> bool:
        if self.choices or self.pattern:
            return isinstance(value, str) and (
                value in self.choices
                or (self.pattern is not None and re.fullmatch(self.pattern, value) is not None)
            )
        if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
            return False
        above = value > self.low if self.low_open else value >= self.low
        below = value < self.high if self.high_open else value <= self.high
        return above and below

    def describe(self, integer: bool) -> str:
        if self.choices or self.pattern:
            names = list(self.choices) + ([self.pattern_hint] if self.pattern else [])
            return "one of " + ", ".join(names)
        kind = "an integer" if integer else "a number"
        if math.isfinite(self.low) and math.isfinite(self.high) and not (self.low_open or self.high_open):
            return f"{kind} from {self.low:g} to {self.high:g}"
        low = f"{'>' if self.low_open else '>='} {self.low:g}" if math.isfinite(self.low) else ""
        high = f"{'<' if self.high_open else '<='} {self.high:g}" if math.isfinite(self.high) else ""
        return f"{kind} {' and '.join(part for part in (low, high) if part)}".rstrip()

    @property
    def pattern_hint(self) -> str:
        return "cuda:N" if self.pattern and "cuda" in self.pattern else str(self.pattern)


def _positive() -> Limit:
    return Limit(0.0, low_open=True)


def _at_least(low: float) -> Limit:
    return Limit(low)


def _share() -> Limit:
    return Limit(0.0, 1.0)


DEVICE = Limit(choices=("cpu", "cuda", "mps"), pattern=r"cuda:\d+")
PIXELS = _positive()
METRES = _positive()
COUNT = _at_least(1)
NON_NEGATIVE = _at_least(0)

# every numeric or named parameter's valid values, checked once (`validate_config`) for config files and options
LIMITS: dict[str, Limit] = {
    "extract.max_dt_s": Limit(0.0, 10.0, low_open=True),
    "extract.time_offset_s": Limit(-3600.0, 3600.0),
    "extract.max_frames": COUNT,
    "camera.detector": Limit(choices=("background", "yolo", "import")),
    "camera.background_frames": COUNT,
    "camera.min_background_frames": COUNT,
    "camera.min_background_seconds": NON_NEGATIVE,
    "camera.background_support": _share(),
    "camera.scale": Limit(0.0, 1.0, low_open=True),
    "camera.diff_threshold": Limit(0.0, 255.0, low_open=True),
    "camera.mono_diff_threshold": Limit(0.0, 255.0, low_open=True),
    "camera.min_box_px": COUNT,
    "camera.min_area_px": COUNT,
    "camera.crop_px": Limit(8, 512),
    "camera.merge_gap_px": NON_NEGATIVE,
    "camera.split_chroma": NON_NEGATIVE,
    "camera.split_min_fraction": Limit(0.0, 0.5),
    "lidar.detector": Limit(choices=("background", "import")),
    "lidar.background_frames": COUNT,
    "lidar.azimuth_bins": Limit(16, 100_000),
    "lidar.foreground_margin_m": NON_NEGATIVE,
    "lidar.ground_margin_m": NON_NEGATIVE,
    "lidar.min_range_m": NON_NEGATIVE,
    "lidar.max_range_m": METRES,
    "lidar.eps_m": METRES,
    "lidar.min_points": COUNT,
    "lidar.z_scale": NON_NEGATIVE,
    "lidar.voxel_m": NON_NEGATIVE,
    "lidar.min_cluster_points": COUNT,
    "lidar.split_width_m": NON_NEGATIVE,
    "lidar.split_min_eps_m": METRES,
    "lidar.split_small_length_m": NON_NEGATIVE,
    "lidar.split_small_eps_m": METRES,
    "lidar.fragment_gap_m": NON_NEGATIVE,
    "lidar.fragment_min_rise_m": NON_NEGATIVE,
    "lidar.fragment_line_min_rise_m": NON_NEGATIVE,
    "lidar.fragment_azimuth_overlap": _share(),
    "lidar.fragment_max_width_m": METRES,
    "lidar.fragment_max_length_m": METRES,
    "lidar.max_cluster_extent_m": METRES,
    "lidar.sample_points": Limit(1, 4096),
    "lidar.footprint_size_percentile": Limit(0.0, 100.0),
    "lidar.parallel_min_frames": _at_least(-1),
    "match.threshold": _share(),
    "match.label_free_threshold": _share(),
    "match.epochs": COUNT,
    "match.max_steps": COUNT,
    "match.batch_frames": COUNT,
    "match.batch_crops": COUNT,
    "match.learning_rate": Limit(0.0, 1.0, low_open=True),
    "match.weight_decay": _share(),
    "match.warmup_ratio": _share(),
    "match.ema_decay": Limit(0.0, 1.0, high_open=True),
    "match.seed": Limit(0, 2**32 - 1),
    "match.device": DEVICE,
    "match.bootstrap_gate_px": PIXELS,
    "match.bootstrap_hypotheses": COUNT,
    "match.bootstrap_frame_samples": COUNT,
    "match.support_box_fraction": NON_NEGATIVE,
    "match.min_confidence": _share(),
    "match.pseudo_positive_px": PIXELS,
    "match.prior_gate_px": PIXELS,
    "match.pseudo_positive_box_fraction": NON_NEGATIVE,
    "match.uncertain_box_fraction": NON_NEGATIVE,
    "match.prior_gate_box_fraction": NON_NEGATIVE,
    "match.track_window_frames": NON_NEGATIVE,
    "match.track_own_weight": _share(),
    "match.geometry_weight": NON_NEGATIVE,
    "match.geometry_unit_px": PIXELS,
    "coarse.ransac_threshold_px": PIXELS,
    "coarse.ransac_iterations": COUNT,
    "coarse.block_px": COUNT,
    "coarse.block_stride": NON_NEGATIVE,
    "coarse.min_sampled": _at_least(4),
    "coarse.min_score": _share(),
    "coarse.border_margin_px": NON_NEGATIVE,
    "refine.border_margin_px": NON_NEGATIVE,
    "refine.interval_frames": COUNT,
    "refine.final_passes": NON_NEGATIVE,
    "refine.gate_px": PIXELS,
    "refine.score_cap_px": PIXELS,
    "refine.block_px": COUNT,
    "refine.block_stride": NON_NEGATIVE,
    "refine.monitor_window": _at_least(2),
    "refine.monitor_baseline_frames": _at_least(20),
    "refine.monitor_threshold": _positive(),
    "refine.monitor_regions": Limit(1, 8),
    "refine.monitor_min_shift_px": NON_NEGATIVE,
    "refine.monitor_persist": COUNT,
    "refine.monitor_refit_pairs": _at_least(4),
    "refine.image_motion_frames": COUNT,
    "refine.image_motion_threshold": _positive(),
    "refine.image_motion_min_shift_px": NON_NEGATIVE,
    "refine.image_motion_persist": COUNT,
    "refine.clock_warning_s": NON_NEGATIVE,
    "attention.image_size": Limit(16, 2048),
    "attention.patch": COUNT,
    "attention.width": COUNT,
    "attention.depth": COUNT,
    "attention.heads": COUNT,
    "attention.tokens": COUNT,
    "attention.locality": NON_NEGATIVE,
    "attention.offset_scale": _positive(),
    "attention.epochs": COUNT,
    "attention.batch_size": COUNT,
    "attention.learning_rate": Limit(0.0, 1.0, low_open=True),
    "attention.gate_px": PIXELS,
    "attention.balance_block_px": NON_NEGATIVE,
    "attention.holdout_every": _at_least(2),
    "attention.keep_margin": _share(),
    "attention.smooth_window_frames": NON_NEGATIVE,
    "attention.every_k_frames": NON_NEGATIVE,
    "attention.seed": Limit(0, 2**32 - 1),
    "attention.device": DEVICE,
}

# parameters that name files the user gives (checked to exist; `default` names the shipped CFD)
FILE_KEYS = (
    "camera.weights",
    "camera.detections_file",
    "lidar.detections_file",
    "match.labels",
    "match.model",
)


def field_kind(section: object, key: str) -> tuple[type, bool]:
    """(the field's base type, whether it may be None) from a config section's annotation."""
    annotation = next(f.type for f in dataclasses.fields(section) if f.name == key)  # type: ignore[arg-type]
    text = str(annotation)
    base = {"int": int, "float": float, "str": str, "bool": bool}[text.split("|")[0].strip()]
    return base, "None" in text


def value_problem(key: str, value: Any, config: Config | None = None) -> str | None:
    """Why `value` is not valid for the parameter `key` ("section.name"), or None when it is."""
    section_name, name = key.split(".", 1)
    section = getattr(config or Config(), section_name)
    base, optional = field_kind(section, name)
    if value is None:
        return None if optional else f"must be {_kind_text(key, base)}, not null"
    integer = base is int
    if base is bool:
        return None if isinstance(value, bool) else "must be true or false"
    if base is str:
        if not isinstance(value, str):
            return f"must be a name (text), not {value!r}"
    elif (
        isinstance(value, bool)
        or not isinstance(value, int | float)
        or (integer and not isinstance(value, int))
    ):
        return f"must be {_kind_text(key, base)}, not {value!r}"
    limit = LIMITS.get(key)
    if limit is not None and not limit.allows(value):
        return f"must be {limit.describe(integer)}, not {value!r}"
    return None


def _kind_text(key: str, base: type) -> str:
    limit = LIMITS.get(key)
    if limit is not None:
        return limit.describe(base is int)
    return {int: "an integer", float: "a number", str: "a name (text)", bool: "true or false"}[base]


def config_problems(config: Config) -> list[tuple[str, str]]:
    """(key, why) for every invalid parameter of `config`, including the ones that only fail together."""
    problems = []
    for section_field in dataclasses.fields(config):
        section = getattr(config, section_field.name)
        for item in dataclasses.fields(section):
            key = f"{section_field.name}.{item.name}"
            problem = value_problem(key, getattr(section, item.name), config)
            if problem:
                problems.append((key, problem))
    if not problems:
        if config.lidar.min_range_m >= config.lidar.max_range_m:
            problems.append(
                ("lidar.max_range_m", f"must be larger than lidar.min_range_m ({config.lidar.min_range_m:g})")
            )
        if config.attention.image_size % config.attention.patch:
            problems.append(
                ("attention.patch", f"must divide attention.image_size ({config.attention.image_size})")
            )
        if config.attention.width % config.attention.heads:
            problems.append(("attention.heads", f"must divide attention.width ({config.attention.width})"))
        if config.camera.detector == "import" and config.camera.detections_file is None:
            problems.append(("camera.detections_file", "must name a box file when camera.detector is import"))
        if config.lidar.detector == "import" and config.lidar.detections_file is None:
            problems.append(("lidar.detections_file", "must name a box file when lidar.detector is import"))
    for key in FILE_KEYS:
        section_name, name = key.split(".")
        value = getattr(getattr(config, section_name), name)
        if isinstance(value, str) and not (key == "match.model" and value == "default"):
            path = Path(value)
            if not path.exists():
                problems.append((key, f"names {value}, which does not exist"))
            elif path.is_dir():
                problems.append((key, f"names {value}, a directory, not a file"))
    return problems


def descriptions() -> dict[str, str]:
    """'section.key' -> what the parameter does, with its unit: the comments beside and above each field in
    this module's source (a comment block above fields without their own comment describes the group)."""
    import ast
    import inspect
    import io
    import tokenize

    source = inspect.getsource(__import__(__name__, fromlist=["_"]))
    comments: dict[int, str] = {}
    for token in tokenize.generate_tokens(io.StringIO(source).readline):
        if token.type == tokenize.COMMENT:
            comments[token.start[0]] = token.string.lstrip("# ").strip()
    lines = source.splitlines()
    section_of = {type(getattr(Config(), f.name)).__name__: f.name for f in dataclasses.fields(Config)}
    out: dict[str, str] = {}
    for node in ast.parse(source).body:
        if not isinstance(node, ast.ClassDef) or node.name not in section_of:
            continue
        fields = [item for item in node.body if isinstance(item, ast.AnnAssign)]
        own = {
            f.lineno: " ".join(
                comments[n] for n in range(f.lineno, (f.end_lineno or f.lineno) + 1) if n in comments
            )
            for f in fields
        }
        group = ""
        for index, item in enumerate(fields):
            name = getattr(item.target, "id", "")
            previous_end = (fields[index - 1].end_lineno or 0) if index else node.lineno
            between = [
                comments[n]
                for n in range(previous_end + 1, item.lineno)
                if n in comments and not lines[n - 1].strip().startswith(("@", "def "))
            ]
            text = own[item.lineno]
            if between and not text:
                group = " ".join(between)  # a block above a field without its own comment: the group's text
            elif between and index:
                # below a commented field and above another: the earlier comment's continuation
                previous = f"{section_of[node.name]}.{getattr(fields[index - 1].target, 'id', '')}"
                out[previous] = f"{out[previous]} {' '.join(between)}".strip()
                group = ""
            if text:
                group = ""  # a field with its own comment ends the group above it
            out[f"{section_of[node.name]}.{name}"] = text or group
        tail = []
        for number in range((fields[-1].end_lineno or 0) + 1 if fields else len(lines) + 1, len(lines) + 1):
            if number not in comments:
                break
            tail.append(comments[number])
        if fields and tail:
            last = f"{section_of[node.name]}.{getattr(fields[-1].target, 'id', '')}"
            out[last] = f"{out[last]} {' '.join(tail)}".strip()
    return out


def described_yaml(config: Config) -> str:
    """`calib config dump --describe`: the YAML of `config`, each parameter under a comment saying what it does
    (`descriptions`); still a file `calib --config` reads."""
    import textwrap

    import yaml

    text = descriptions()
    out: list[str] = []
    for section, values in to_dict(config).items():
        out.append(f"{section}:")
        for key, value in values.items():
            for line in textwrap.wrap(text.get(f"{section}.{key}", ""), 100):
                out.append(f"  # {line}")
            dumped = yaml.safe_dump({key: value}, default_flow_style=True, width=10_000).strip()
            out.append("  " + dumped[1:-1] if dumped.startswith("{") else "  " + dumped)
    return "\n".join(out) + "\n"


def read_config_file(path: Path) -> Config:
    """Defaults updated by a YAML file shaped like `calib config dump` (any subset of its keys).

    Unknown sections or keys and invalid values are errors naming the file, the key and the valid range."""
    import yaml

    try:
        text = path.read_text()
    except IsADirectoryError as error:
        raise InputError(f"{path}: is a directory, not a config file; give a YAML file") from error
    except OSError as error:
        raise InputError(f"{path}: cannot read the config file ({error.strerror})") from error
    except UnicodeDecodeError as error:
        raise InputError(
            f"{path}: not a text file, so not a YAML config; start from `calib config dump`"
        ) from error
    try:
        document = yaml.safe_load(text)
    except yaml.YAMLError as error:
        mark = getattr(error, "problem_mark", None)
        where = f" at line {mark.line + 1}, column {mark.column + 1}" if mark is not None else ""
        problem = getattr(error, "problem", None) or "cannot be parsed"
        raise InputError(
            f"{path}: not valid YAML{where} ({problem}); start from `calib config dump`"
        ) from error
    config = Config()
    if document is None:
        return config
    if not isinstance(document, dict):
        raise InputError(f"{path}: expected sections such as 'lidar:' at the top; see `calib config dump`")
    sections = {}
    for name, values in document.items():
        if name not in {field.name for field in dataclasses.fields(Config)}:
            raise InputError(f"{path}: unknown section '{name}'; see `calib config dump` for the sections")
        section = getattr(config, name)
        if not isinstance(values, dict):
            raise InputError(f"{path}: section '{name}' must hold key: value lines")
        known = {field.name for field in dataclasses.fields(section)}
        for key, value in values.items():
            if f"{name}.{key}" in REMOVED_KEYS:
                raise InputError(f"{path}: '{name}.{key}' was removed: {REMOVED_KEYS[f'{name}.{key}']}")
            if key not in known:
                raise InputError(f"{path}: unknown key '{name}.{key}'; see `calib config dump`")
            problem = value_problem(f"{name}.{key}", value)
            if problem:
                raise InputError(f"{path}: '{name}.{key}' {problem}")
        sections[name] = dataclasses.replace(section, **values)
    return dataclasses.replace(config, **sections)
