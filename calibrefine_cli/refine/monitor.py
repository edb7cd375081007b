"""Decalibration monitor: a windowed change test on the residuals of new matches, calibrated on the run's own
stable frames.

Residuals r = uv - H xy of a homography vary over the image (each place has its own bias: box centers sit
above ground footprints, lens distortion, the model's error), so each new residual is compared with the
median residual of its nearest matches in the baseline, the frames under the same H up to one window before the
tested window (`gap_windows`):
d = r - expected(p). A frame's shift is the median d of its matches; the window's shift m_t is the mean of
the last `window` frames' shifts.

How large m_t gets on a stable camera is measured, not assumed: consecutive frames see the same objects, the
traffic's mix (trucks, pedestrians) changes the residual field over time, and so no formula for its standard
error holds. The monitor computes m_t at every frame under the H in force, exactly as it tests it, and the
values of earlier windows (those ending at least one window before the tested one) are its null sample: the
spread per axis is their median absolute value / 0.6745 (the scale of a zero-mean normal). A window whose
shift lies over `threshold` spreads from zero (Mahalanobis norm, per axis), at least `min_shift_px` away, and is
shared by the image's parts (of its `regions` x `regions` parts, at least two have a window's worth of matches and
shift at least half as far the same way: a moved camera moves the whole image, traffic that biases one part's
residuals does not; a scene too sparse for two parts never flags here), for
`persist` frames with matches in a row, is a change. With fewer than `null_windows` windows of history nothing
is tested.

Measured on stable simulated recordings, the traffic alone moves the window shift by up to ~5 px (1080p) for
tens of frames (a group of tall vehicles); a 0.25 deg pan moves the image by ~6 px, 0.5 deg by ~12 px.
"""

from __future__ import annotations

from bisect import bisect_left, bisect_right
from dataclasses import dataclass, field

import numpy as np

NEIGHBOURS = 7  # baseline matches whose median residual is the expected residual at a place


@dataclass(frozen=True)
class MonitorSettings:
    window: int  # frames in the tested window
    baseline_frames: int  # most frames of the baseline (the latest before the window)
    threshold: float  # test statistic (spreads) that signals a change
    min_shift_px: float  # and the smallest mean shift that does, pixels
    regions: int  # the image is also tested in regions x regions parts
    persist: int  # frames with matches in a row that must show the change
    null_windows: int = 3  # windows' worth of history (frames / window) needed to calibrate a spread
    gap_windows: int = 0  # windows between the baseline's end and the tested window


@dataclass
class Entry:
    frame: int
    points: np.ndarray  # (K, 2) camera points of the frame's matches, pixels
    residuals: np.ndarray  # (K, 2) uv - H xy, pixels


@dataclass
class Verdict:
    statistic: float  # the largest test statistic over the image and its regions (spreads)
    shift: np.ndarray  # (2,) mean shift of the window where the statistic is largest, pixels
    region: int  # -1: the whole image, else the region index (row-major)
    tested: bool  # False while the history is too short to calibrate a spread
    global_shift: np.ndarray = field(default_factory=lambda: np.zeros(2))  # (2,) the whole image's shift, px


class ChangeMonitor:
    """The change test over a log of per-frame matches under the H in force (see module doc)."""

    def __init__(self, settings: MonitorSettings, image_size: tuple[int, int]) -> None:
        self.settings = settings
        self.image_size = image_size
        self.history: dict[int, dict[int, np.ndarray]] = {}  # frame -> region -> (2,) window shift
        # the whole image's window shifts of the history, in its order: frames (n,) and shifts (n, 2), px
        self.whole_frames = np.zeros(0, np.int64)
        self.whole_shifts = np.zeros((0, 2))
        self.wholes = 0  # rows of whole_frames and whole_shifts in use (their length is the capacity)

    def reset(self) -> None:
        """Forget the history (the H in force changed, or its log was rebuilt)."""
        self.history = {}
        self.wholes = 0

    def remember(self, frame: int, shifts: dict[int, np.ndarray]) -> None:
        """Add a frame's window shifts to the history (a new frame, after every frame already there)."""
        assert frame not in self.history, frame
        self.history[frame] = shifts
        if -1 not in shifts:
            return
        if self.wholes == len(self.whole_frames):  # grow by doubling: amortized O(1) per frame
            capacity = max(64, 2 * self.wholes)
            self.whole_frames = np.resize(self.whole_frames, capacity)
            self.whole_shifts = np.resize(self.whole_shifts, (capacity, 2))
        self.whole_frames[self.wholes] = frame
        self.whole_shifts[self.wholes] = shifts[-1]
        self.wholes += 1

    def region_of(self, points: np.ndarray) -> np.ndarray:
        """(K,) region index (row-major over regions x regions cells of the image) of (K, 2) pixel points."""
        count = self.settings.regions
        width, height = self.image_size
        column = np.clip((points[:, 0] / width * count).astype(np.int64), 0, count - 1)
        row = np.clip((points[:, 1] / height * count).astype(np.int64), 0, count - 1)
        return np.asarray(row * count + column, np.int64)

    def test(self, log: list[Entry], frame: int) -> Verdict:
        """The verdict on the window ending at `frame`; the log holds the frames under the H in force, one entry
        per frame in frame order, and is only extended between calls (`reset` when it is rebuilt): the frames it
        gained since the last call are tested first, in order, so that each has its place in the history."""
        untested_frames: list[int] = []
        for entry in reversed(log):  # the frames added since the last call are at the end
            if entry.frame in self.history:
                break
            if entry.frame < frame:
                untested_frames.append(entry.frame)
        for earlier in reversed(untested_frames):
            self.remember(earlier, self.window_shifts(log, earlier))
        current = self.window_shifts(log, frame)
        self.remember(frame, current)
        window = self.settings.window
        untested = Verdict(0.0, np.zeros(2), -1, False)
        whole = current.get(-1)
        past = self.whole_shifts[: self.wholes][self.whole_frames[: self.wholes] <= frame - window]
        if whole is None or len(past) < self.settings.null_windows * window:
            return untested
        spread = np.maximum(np.median(np.abs(past), axis=0) / 0.6745, 0.25)  # px floor: identical residuals
        statistic = float(np.hypot(*(whole / spread)))
        magnitude = float(np.hypot(*whole))
        # a moved camera moves every part of the image: two regions with a window's worth of matches must agree in
        # direction (traffic that shifts the residuals of one part of the image, a queue of trucks, does not). Where
        # fewer regions have them (a sparse scene: two or three vehicles make a window), the residuals cannot tell a
        # moved camera from traffic and do not flag; the moves the images show still do (detect/motion.py)
        direction = whole / max(magnitude, 1e-9)
        parts = [shift for region, shift in current.items() if region >= 0]
        agreeing = sum(float(shift @ direction) >= 0.5 * magnitude for shift in parts)
        if magnitude < self.settings.min_shift_px or agreeing < min(2, self.settings.regions**2):
            statistic = min(statistic, self.settings.threshold)  # too small or too local to be a moved camera
        return Verdict(statistic, whole, -1, True, whole)

    def window_shifts(self, log: list[Entry], frame: int) -> dict[int, np.ndarray]:
        """Per region (-1: the whole image) with enough matches, the window's mean shift (2,) in pixels: the
        frames in (frame - window, frame] against the baseline before them."""
        window = self.settings.window
        current = [e for e in entries_between(log, frame - window, frame) if len(e.points)]
        # the baseline ends `gap_windows` windows before the tested one (0: right before it). A gap keeps a bump's
        # shift visible longer (the shifted frames join the baseline later) but also an older baseline, against
        # which traffic excursions stand out more: with 1, a stable 300-sweep bag (seed 801) raised a flag
        end = frame - (1 + self.settings.gap_windows) * window
        baseline = [
            e for e in entries_between(log, end - self.settings.baseline_frames, end) if len(e.points)
        ]
        if len(current) < window // 2 or len(baseline) < 2 * window:
            return {}
        reference_points = np.vstack([e.points for e in baseline])
        reference_residuals = np.vstack([e.residuals for e in baseline])
        regions = [-1, *range(self.settings.regions**2)]
        places = np.vstack([e.points for e in current])
        # the window's matches against the baseline at once (a k-d tree: the same nearest matches, up to ties in
        # distance, as the full distance matrix, without its (K, M) cost at every frame)
        from scipy.spatial import cKDTree

        neighbours = min(NEIGHBOURS, len(reference_points))
        _, nearest = cKDTree(reference_points).query(places, k=neighbours)
        nearest = np.asarray(nearest).reshape(len(places), neighbours)
        expected = np.median(reference_residuals[nearest], axis=1)  # (K, 2) the baseline's residual there
        difference = np.vstack([e.residuals for e in current]) - expected
        region = self.region_of(places)
        out = {}
        for r in regions:
            chosen = difference if r < 0 else difference[region == r]
            if len(chosen) >= window:  # the median of the window's matches: a few objects cannot move it far
                out[r] = np.median(chosen, axis=0)
        return out


def entries_between(log: list[Entry], after: int, through: int) -> list[Entry]:
    """The entries of a log in frame order whose frame lies in (after, through]."""
    return log[bisect_right(log, after, key=entry_frame) : bisect_right(log, through, key=entry_frame)]


def entries_from(log: list[Entry], first: int) -> list[Entry]:
    """The entries of a log in frame order from frame `first` on."""
    return log[bisect_left(log, first, key=entry_frame) :]


def entry_frame(entry: Entry) -> int:
    return entry.frame
