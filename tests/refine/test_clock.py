"""The image-stamp offset measured on moving matches: recovered on a synthetic intersection whose camera stamps
are off, near zero where they are not, no estimate without moving objects, and no warning where camera boxes lead
their objects by a length that does not grow with speed (a box's perspective, not the clock)."""

from typing import Any

import numpy as np
import pytest

from calibrefine_cli.geometry.homography import fit_homography, project
from calibrefine_cli.io.detections import DetectionSet
from calibrefine_cli.refine.clock import (
    ClockOffset,
    clock_offset_of,
    confirms,
    pair_velocities,
    warrants_warning,
)
from calibrefine_cli.report.render import clock_warning
from tests.detections import detection_set

H_TRUE = np.array([[631.4, -516.0, 1270.5], [109.4, 23.2, 4576.7], [0.52, 0.11, 1.0]])
SWEEP_S = 0.1  # a 10 Hz LiDAR
IMAGE_S = 1 / 15  # and a 15 Hz camera


def intersection(
    offset_s: float,
    rng: np.random.Generator,
    frames: int = 150,
    speed: float = 10.0,
    jitter_m: float = 0.05,
    lane_speeds: tuple[float, float, float, float] | None = None,
    lead_m: float = 0.0,
) -> tuple[DetectionSet, list[tuple[int, int, int]], np.ndarray, np.ndarray]:
    """Objects 13 m apart on straight lanes both ways (speed m/s, or one per lane), seen by the LiDAR at each sweep
    (centers off by jitter_m) and by the camera at its own times, their boxes `lead_m` ahead along the lane, paired
    by stamps that are `offset_s` off the camera's capture time: (detections, the true pairs, sweep times (F,) s,
    stamp gaps (F,) s)."""
    lanes = [(np.array([5.0, -22.0]), np.array([0.3, 1.0])), (np.array([40.0, 22.0]), np.array([-0.3, -1.0]))]
    lanes += [
        (np.array([6.0, 4.0]), np.array([1.0, 0.05])),
        (np.array([48.0, -3.0]), np.array([-1.0, -0.05])),
    ]
    starts = [
        (index, lane, float(t0)) for index, lane in enumerate(lanes) for t0 in np.arange(-4.0, 15.0, 1.3)
    ]
    sweep_times = np.arange(frames) * SWEEP_S
    image_stamps = np.arange(0.013, frames * SWEEP_S + 1, IMAGE_S)
    uv_all, xy_all, pairs = [], [], []
    gaps = np.zeros(frames)
    lidar_count = camera_count = 0
    for frame, sweep in enumerate(sweep_times):
        stamp = image_stamps[np.argmin(np.abs(image_stamps - sweep))]
        gaps[frame] = stamp - sweep
        capture = stamp + offset_s
        xy, uv = [], []
        for lane_index, (origin, direction), t0 in starts:
            unit = direction / np.linalg.norm(direction)
            lane_speed = speed if lane_speeds is None else lane_speeds[lane_index]
            here = origin + unit * (lane_speed * sweep - 10.0 * t0)
            there = origin + unit * (lane_speed * capture - 10.0 * t0 + (lead_m if lane_speed else 0.0))
            if not (6 < here[0] < 50 and -24 < here[1] < 24):
                continue
            xy.append(here + rng.normal(0, jitter_m, 2))
            uv.append(project(H_TRUE, there[None])[0] + rng.normal(0, 2.0, 2))
        for index in range(len(xy)):
            pairs.append((frame, camera_count + index, lidar_count + index))
        lidar_count += len(xy)
        camera_count += len(uv)
        xy_all.append(np.array(xy).reshape(-1, 2))
        uv_all.append(np.array(uv).reshape(-1, 2))
    return detection_set(uv_all, xy_all), pairs, sweep_times, gaps


def fitted(offset_s: float, seed: int = 0, **scene: Any) -> ClockOffset | None:
    rng = np.random.default_rng(seed)
    det, pairs, times, gaps = intersection(offset_s, rng, **scene)
    rows = np.array(pairs)
    # the calibration a homography alone gives (it absorbs part of the displacement)
    H = fit_homography(det.lidar_xy[rows[:, 2]], det.camera_uv[rows[:, 1]], 20.0).H
    return clock_offset_of(det, H, pairs, times, np.zeros(len(times), np.int64), gaps, 10.0)


def estimate(
    offset_s: float, seed: int = 0, speed: float = 10.0, jitter_m: float = 0.05
) -> dict[str, float] | None:
    found = fitted(offset_s, seed, speed=speed, jitter_m=jitter_m)
    return None if found is None else found.to_dict()


MIXED_SPEEDS = (5.0, 13.0, 8.0, 15.0)  # m/s, one per lane


@pytest.mark.parametrize("offset_s", [-0.08, 0.05])
def test_an_offset_of_the_image_stamps_is_recovered_within_10_ms(offset_s: float) -> None:
    found = estimate(offset_s)
    assert found is not None
    assert found["offset_s"] == pytest.approx(offset_s, abs=0.01)
    assert 0 < found["standard_error_s"] < 0.01
    assert found["median_speed_mps"] == pytest.approx(10.0, abs=0.5)


def test_synchronized_stamps_give_an_estimate_near_zero() -> None:
    found = estimate(0.0, seed=1)
    assert found is not None
    assert abs(found["offset_s"]) < 0.01


@pytest.mark.parametrize("offset_s", [-0.08, 0.06])
def test_an_offset_is_warned_of_where_objects_move_at_different_speeds(offset_s: float) -> None:
    found = fitted(offset_s, lane_speeds=MIXED_SPEEDS)
    assert found is not None
    assert found.offset_s == pytest.approx(offset_s, abs=0.01)
    assert found.offset_with_lead_s == pytest.approx(offset_s, abs=0.015)
    assert abs(found.lead_m) < 0.1
    assert warrants_warning(found, 0.05) and confirms(found, 0.05)
    assert not warrants_warning(found, 0.0) and not confirms(found, 0.0)  # a warning level of 0 turns it off


def test_boxes_that_lead_their_objects_by_a_length_are_not_a_clock_error() -> None:
    # exact stamps, every camera box 0.7 m ahead of its object along the lane, at any speed: as a clock error this
    # reads 50-140 ms (0.7 m at 5-15 m/s), and beside a lead it reads none
    found = fitted(0.0, lane_speeds=MIXED_SPEEDS, lead_m=0.7)
    assert found is not None
    assert found.offset_s > 0.05 and found.offset_s > 4 * found.standard_error_s  # what the plain fit says
    assert abs(found.offset_with_lead_s) < 0.01
    assert 0.5 < found.lead_m < 0.8  # the homography takes up a little of it
    assert warrants_warning(found, 0.05) and not confirms(found, 0.05)  # warned of, as maybe the boxes


def test_the_refine_metrics_warn_by_the_plain_fit_and_say_whether_the_lead_fit_confirms_it() -> None:
    """`clock_metrics` (what the refine stage writes): `significant` by the plain fit, `confirmed` where the fit
    beside a lead says the same; the warning of an unconfirmed offset says the boxes may be the cause."""
    from calibrefine_cli.refine.clock import clock_metrics
    from calibrefine_cli.report.render import clock_warning

    lead = fitted(0.0, lane_speeds=MIXED_SPEEDS, lead_m=0.7)
    clock = fitted(-0.08, lane_speeds=MIXED_SPEEDS)
    assert lead is not None and clock is not None
    boxes = clock_metrics(lead, 0.0, 0.05)
    assert boxes["significant"] and not boxes["confirmed"]
    text = clock_warning(boxes)
    assert (
        text is not None and "may be the boxes, not the clock" in text and "check the camera's stamps" in text
    )
    late = clock_metrics(clock, 0.02, 0.05)
    assert late["significant"] and late["confirmed"]
    assert late["suggested_time_offset_s"] == pytest.approx(0.02 + clock.offset_s, abs=1e-3)
    assert late["time_offset_applied_s"] == 0.02 and late["lead_m"] == round(clock.lead_m, 3)
    text = clock_warning(late)
    assert text is not None and text.endswith(
        f"rerun with --time-offset {late['suggested_time_offset_s']:g}."
    )
    assert "boxes" not in text


def test_traffic_at_one_speed_cannot_tell_a_clock_error_from_a_lead_and_gets_no_warning() -> None:
    found = fitted(-0.08)  # every lane at 10 m/s: an offset is a lead of 0.8 m
    assert found is not None
    assert found.offset_s == pytest.approx(-0.08, abs=0.01)
    assert not confirms(found, 0.05)


def test_standing_objects_give_no_estimate() -> None:
    assert estimate(-0.08, speed=0.0, jitter_m=0.02) is None  # their place says nothing of the clock


def test_velocity_is_left_unknown_across_captures_and_at_the_ends() -> None:
    xy = np.array([[0.0, 0.0], [1.0, 0.0], [2.0, 0.0]])
    rows = [np.array([0]), np.array([1]), np.array([2])]
    times = np.array([0.0, 0.1, 0.2])
    one_capture = pair_velocities(
        xy, rows, times, np.zeros(3, np.int64), np.array([0, 1, 2]), np.array([0, 1, 2])
    )
    assert np.isnan(one_capture[[0, 2]]).all()
    assert one_capture[1] == pytest.approx([10.0, 0.0])
    two_captures = pair_velocities(xy, rows, times, np.array([0, 0, 1]), np.array([1]), np.array([1]))
    assert np.isnan(two_captures).all()


def test_the_warning_names_the_time_offset_to_rerun_with() -> None:
    clock = {
        "offset_s": -0.066,
        "standard_error_s": 0.004,
        "moving_pairs": 1042,
        "median_speed_mps": 7.7,
        "suggested_time_offset_s": -0.066,
        "significant": True,
    }
    line = clock_warning(clock)
    assert line is not None and "66 ms late" in line and "--time-offset -0.066" in line
    assert clock_warning({**clock, "significant": False}) is None
    assert clock_warning(None) is None
