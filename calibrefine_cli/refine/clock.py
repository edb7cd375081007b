"""The camera's clock against the LiDAR's, measured on moving objects: are the image stamps off?

A sweep and the image paired with it are taken `gap` seconds apart by their stamps (frames.parquet dt_s, with the
extract stage's --time-offset applied). When the camera's stamps are off by a further `offset` seconds (a driver
that stamps on receipt, a camera on its own clock), every moving object is seen by the camera where the LiDAR
sees it `gap + offset` seconds later: its camera box sits at H (xy + velocity (gap + offset)). A homography alone
absorbs part of that displacement and explains the rest as noise, so the reported AED hides it; the offset is
fitted jointly with H instead:

    uv = H (xy + velocity * (gap + offset)),

over the final matches whose LiDAR object is seen in the sweeps before and after (velocity by central
difference, m/s), by robust least squares (soft-L1, as `fit_homography`). Its standard error is clustered by LiDAR
track: one object's matches over consecutive frames are not independent. Stationary objects carry no
information; a bag without moving matches gets no estimate.

A clock error is not the only thing that puts camera boxes ahead of or behind their LiDAR objects along the way
they move. A low camera sees the near end of a vehicle larger than the far end, so its box center sits toward the
near end, and where the traffic in view mostly drives one way that lead reads as an offset (a 4.5 m camera, turned
away from the LiDAR, with exact stamps: -57 +- 7 ms on its detections and -66 ms on its true pairs). Such a lead
does not grow with speed, a clock error does. So the offset is fitted a second time with a lead along each moving
object's heading beside it, the same for every object whatever its speed (`lead_m`). The warning is the plain
fit's (`warrants_warning`); it is `confirmed` where the fit beside the lead says the same (`confirms`), and an
unconfirmed one says that the boxes, not the clock, may be what it measures. Traffic at one speed cannot tell the
two apart, and is never confirmed. Why not warn only where both agree: over 22 simulated bags with stamps 80 ms late
or 60 ms early, the plain fit warned of 9 and both fits of 5; over about 140 without an offset, the plain fit warned
of 2 and both fits of 1 (docs/short_captures.md). A missed offset costs more (a rerun with it took one bag from
1.48x to 1.02x the floor) than a needless rerun (1.71x to 1.76x on the false warning both fits gave).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from calibrefine_cli.geometry.homography import ground_jacobian, project, projection_jacobian
from calibrefine_cli.io.detections import DetectionSet

# m/s: a LiDAR object's neighbour in the next sweep lies within this speed x the time between the sweeps
MAX_SPEED_MPS = 30.0
# m/s: a pair counts as moving (stationary pairs enter the fit but say nothing of the clock)
MIN_SPEED_MPS = 1.0


@dataclass(frozen=True)
class ClockOffset:
    offset_s: float  # seconds to add to the image stamps (beyond the --time-offset already applied)
    standard_error_s: float  # its standard error, clustered by LiDAR track, s
    moving_pairs: int  # matches whose object moves at MIN_SPEED_MPS or more
    median_speed_mps: float  # of those matches' objects, m/s
    # the offset fitted beside a lead of the boxes along the objects' headings that does not grow with speed (module
    # doc): seconds, its clustered standard error, and the lead, m (positive: boxes ahead of their objects)
    offset_with_lead_s: float
    standard_error_with_lead_s: float
    lead_m: float

    def to_dict(self) -> dict[str, Any]:
        return {
            "offset_s": round(self.offset_s, 4),
            "standard_error_s": round(self.standard_error_s, 4),
            "moving_pairs": self.moving_pairs,
            "median_speed_mps": round(self.median_speed_mps, 2),
            "offset_with_lead_s": round(self.offset_with_lead_s, 4),
            "standard_error_with_lead_s": round(self.standard_error_with_lead_s, 4),
            "lead_m": round(self.lead_m, 3),
        }


def _beyond(offset_s: float, standard_error_s: float, warning_s: float) -> bool:
    """An offset of at least `warning_s` and 4 standard errors (never when `warning_s` is 0)."""
    return bool(warning_s > 0 and abs(offset_s) >= warning_s and abs(offset_s) >= 4 * standard_error_s)


def warrants_warning(estimate: ClockOffset, warning_s: float) -> bool:
    """Whether the image stamps are off by enough, and surely enough, to warn of: the offset fitted with H is at
    least `warning_s` and 4 standard errors; never when `warning_s` is 0."""
    return _beyond(estimate.offset_s, estimate.standard_error_s, warning_s)


def confirms(estimate: ClockOffset, warning_s: float) -> bool:
    """Whether the fit beside a lead of the boxes says the same as a warranted warning: its offset too is at least
    `warning_s` and 4 of its standard errors, of the same sign."""
    return bool(
        warrants_warning(estimate, warning_s)
        and _beyond(estimate.offset_with_lead_s, estimate.standard_error_with_lead_s, warning_s)
        and np.sign(estimate.offset_s) == np.sign(estimate.offset_with_lead_s)
    )


def clock_metrics(estimate: ClockOffset, applied_s: float, warning_s: float) -> dict[str, Any]:
    """The refine metrics' `clock_offset`: the estimate, the --time-offset already applied (s), the total one it
    implies (`suggested_time_offset_s`), whether to warn of it (`significant`, `warrants_warning`) and whether the
    fit beside a lead says the same (`confirmed`, `confirms`)."""
    return {
        **estimate.to_dict(),
        "time_offset_applied_s": applied_s,
        "suggested_time_offset_s": round(applied_s + estimate.offset_s, 3),
        "significant": warrants_warning(estimate, warning_s),
        "confirmed": confirms(estimate, warning_s),
    }


def pair_velocities(
    lidar_xy: np.ndarray,
    lidar_rows: list[np.ndarray],
    cloud_time_s: np.ndarray,
    capture: np.ndarray,
    frames: np.ndarray,
    rows: np.ndarray,
) -> np.ndarray:
    """(N, 2) ground velocity, m/s, of the LiDAR object of each pair (frames (N,), LiDAR rows (N,)): the central
    difference between its nearest detections in the sweeps before and after (NaN where either is missing, is of
    another capture, or lies farther than MAX_SPEED_MPS allows).

    lidar_xy: (Nl, 2) ground centers, m; lidar_rows: the rows of each frame; cloud_time_s: (F,) sweep stamps, s;
    capture: (F,) the capture of each frame (one bag: all 0)."""
    velocity = np.full((len(frames), 2), np.nan)
    count = len(lidar_rows)
    for index, (frame, row) in enumerate(zip(frames, rows, strict=True)):
        if frame < 1 or frame + 1 >= count or not capture[frame - 1] == capture[frame] == capture[frame + 1]:
            continue
        ends = []
        for other in (frame - 1, frame + 1):
            candidates = lidar_rows[other]
            if not len(candidates):
                break
            distance = np.linalg.norm(lidar_xy[candidates] - lidar_xy[row], axis=1)
            nearest = int(np.argmin(distance))
            if distance[nearest] > MAX_SPEED_MPS * abs(cloud_time_s[other] - cloud_time_s[frame]):
                break
            ends.append(lidar_xy[candidates[nearest]])
        if len(ends) == 2:
            velocity[index] = (ends[1] - ends[0]) / (cloud_time_s[frame + 1] - cloud_time_s[frame - 1])
    return velocity


def _clustered_variance(
    design: np.ndarray, residual: np.ndarray, scale_px: float, tracks: np.ndarray
) -> np.ndarray:
    """The sandwich covariance of a soft-L1 fit (its weights, iteratively reweighted least squares at the
    solution), clustered by track: design (2M, P), residual (2M,), tracks (M,); (P, P)."""
    weight = 1.0 / np.sqrt(1.0 + (residual / scale_px) ** 2)
    bread = np.linalg.pinv(design.T @ (design * weight[:, None]))
    score = design * (weight * residual)[:, None]  # (2M, P)
    _, cluster = np.unique(np.repeat(tracks, 2), return_inverse=True)
    summed = np.zeros((cluster.max() + 1, design.shape[1]))
    np.add.at(summed, cluster, score)
    groups = len(summed)
    meat = summed.T @ summed * groups / max(groups - 1, 1)
    return np.asarray(bread @ meat @ bread)


def _fit_offset(
    H: np.ndarray,
    xy: np.ndarray,
    uv: np.ndarray,
    velocity: np.ndarray,
    gap_s: np.ndarray,
    tracks: np.ndarray,
    scale_px: float,
    heading: np.ndarray | None,
) -> tuple[float, float, float]:
    """(offset s, its standard error s, lead m) of uv = H (xy + velocity (gap + offset) + lead heading), fitted
    with H by soft-L1 least squares; heading (N, 2) unit vectors (0 for standing objects), None: no lead."""
    from scipy.optimize import least_squares

    extra = 1 if heading is None else 2
    start = np.concatenate([(H / H[2, 2]).ravel()[:8], np.zeros(extra)])

    def matrix(parameters: np.ndarray) -> np.ndarray:
        return np.append(parameters[:8], 1.0).reshape(3, 3)

    def moved(parameters: np.ndarray) -> np.ndarray:
        points = xy + velocity * (gap_s + parameters[8])[:, None]
        return points if heading is None else points + parameters[9] * heading

    def residuals(parameters: np.ndarray) -> np.ndarray:
        return (project(matrix(parameters), moved(parameters)) - uv).ravel()

    def jacobian(parameters: np.ndarray) -> np.ndarray:
        points = moved(parameters)
        by_ground = ground_jacobian(matrix(parameters), points)
        columns = [
            projection_jacobian(parameters[:8], points),
            np.einsum("nij,nj->ni", by_ground, velocity).ravel(),
        ]
        if heading is not None:
            columns.append(np.einsum("nij,nj->ni", by_ground, heading).ravel())
        return np.column_stack(columns)

    solution = least_squares(
        residuals, start, jac=jacobian, loss="soft_l1", f_scale=scale_px, x_scale="jac", max_nfev=200
    )
    variance = _clustered_variance(jacobian(solution.x), solution.fun, scale_px, tracks)
    lead = float(solution.x[9]) if heading is not None else 0.0
    return float(solution.x[8]), float(np.sqrt(max(float(variance[8, 8]), 0.0))), lead


def estimate_clock_offset(
    H: np.ndarray,
    xy: np.ndarray,
    uv: np.ndarray,
    velocity: np.ndarray,
    gap_s: np.ndarray,
    tracks: np.ndarray,
    scale_px: float,
    min_pairs: int = 30,
) -> ClockOffset | None:
    """The image-stamp offset fitted jointly with H over matched pairs with a measured velocity, alone and beside a
    lead of the boxes along the objects' headings (module doc); None with fewer than `min_pairs` moving pairs or
    fewer than 3 tracks among them.

    H: (3, 3) start (the calibration); xy (N, 2) m, uv (N, 2) px; velocity (N, 2) m/s (NaN: unknown);
    gap_s (N,) image minus sweep stamp, s; tracks (N,) the LiDAR track of each pair; scale_px: the soft-L1 scale."""
    speed = np.linalg.norm(velocity, axis=1)
    usable = np.isfinite(speed)
    moving = usable & (speed >= MIN_SPEED_MPS)
    if moving.sum() < min_pairs or len(np.unique(tracks[moving])) < 3:
        return None
    heading = np.zeros((len(speed), 2))
    heading[moving] = velocity[moving] / speed[moving, None]
    inputs = (H, xy[usable], uv[usable], velocity[usable], gap_s[usable], tracks[usable], scale_px)
    offset, standard_error, _ = _fit_offset(*inputs, heading=None)
    offset_with_lead, standard_error_with_lead, lead = _fit_offset(*inputs, heading=heading[usable])
    return ClockOffset(
        offset_s=offset,
        standard_error_s=standard_error,
        moving_pairs=int(moving.sum()),
        median_speed_mps=float(np.median(speed[moving])),
        offset_with_lead_s=offset_with_lead,
        standard_error_with_lead_s=standard_error_with_lead,
        lead_m=lead,
    )


def clock_offset_of(
    det: DetectionSet,
    H: np.ndarray,
    pairs: list[tuple[int, int, int]],
    cloud_time_s: np.ndarray,
    capture: np.ndarray,
    gap_s: np.ndarray,
    scale_px: float,
) -> ClockOffset | None:
    """`estimate_clock_offset` over the distinct (frame, camera row, LiDAR row) pairs of a calibration.

    cloud_time_s: (F,) sweep stamps, s; capture: (F,) capture index of each frame; gap_s: (F,) image minus sweep
    stamp of each frame (dt_s), s."""
    from calibrefine_cli.match.smoothing import lidar_track_ids

    distinct = np.array(sorted(set(pairs)), np.int64).reshape(-1, 3)
    frames, camera_rows, lidar_rows = distinct.T
    velocity = pair_velocities(det.lidar_xy, det.lidar_rows, cloud_time_s, capture, frames, lidar_rows)
    tracks = lidar_track_ids(det)[lidar_rows]
    return estimate_clock_offset(
        H, det.lidar_xy[lidar_rows], det.camera_uv[camera_rows], velocity, gap_s[frames], tracks, scale_px
    )
