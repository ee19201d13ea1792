"""The fitted scale's IMU route: the visual trajectory's acceleration against the IMU's."""

from __future__ import annotations

import numpy as np

from megovista_core.qc.imu_scale import (
    ImuScaleParams,
    estimate_imu_scale,
    window_system,
)
from megovista_core.recording.reader import ImuData
from tests.qc.conftest import HeadCase


def test_noise_free_scale_is_exact(head_2s_exact: HeadCase) -> None:
    c = head_2s_exact
    e = estimate_imu_scale(c.truth, c.imu, c.calibration)
    assert abs(e.scale - 1.0) < 1e-3 and e.sigma < 2e-3
    # Two seconds are too few blocks for the jackknife to be believed: exact, but inconclusive.
    assert not e.conclusive and "too short" in e.reason
    assert np.allclose(e.gravity, [0.0, 0.0, -9.81], atol=0.01)
    e5 = estimate_imu_scale(c.scaled(1.05, noisy=False), c.imu, c.calibration)
    assert abs(e5.scale - 1.05) < 1e-3


def test_noisy_scale_and_a_five_percent_gauge_error(head_8s: HeadCase) -> None:
    c = head_8s
    e = estimate_imu_scale(c.visual, c.imu, c.calibration)
    assert e.conclusive, e.reason
    assert abs(e.scale - 1.0) < 0.008 and e.sigma < 0.006
    assert abs(e.scale - 1.0) < 4 * e.sigma + 1e-3  # the uncertainty is honest
    e5 = estimate_imu_scale(c.scaled(1.05), c.imu, c.calibration)
    assert e5.conclusive and abs(e5.scale - 1.05) < 0.01
    # The ratio of the two is the gauge error (same noise in both).
    assert abs(e5.scale / e.scale - 1.05) < 2e-3
    # The accelerometer bias is found to within its drift over the episode.
    assert np.linalg.norm(e.bias) < 0.2


def test_time_offset_is_applied(head_2s_exact: HeadCase) -> None:
    import dataclasses
    c = head_2s_exact
    offset = 7_000_000  # the IMU clock runs 7 ms behind the cameras
    imu = ImuData(c.imu.timestamps_ns - offset, c.imu.angular_velocity, c.imu.linear_acceleration)
    cal = dataclasses.replace(c.calibration, time_offset_ns=offset)
    assert abs(estimate_imu_scale(c.truth, imu, cal).scale - 1.0) < 1e-3
    # Ignoring the offset costs accuracy.
    wrong = estimate_imu_scale(c.truth, imu, c.calibration)
    assert abs(wrong.scale - 1.0) > abs(estimate_imu_scale(c.truth, imu, cal).scale - 1.0)


def test_gaps_and_missing_imu(head_2s_exact: HeadCase) -> None:
    c = head_2s_exact
    keep = np.ones(len(c.truth), bool)
    keep[40:50] = False  # frames without a head pose: windows across the gap are skipped
    A, _, _ = window_system(c.truth.subset(keep), c.imu, c.calibration)
    A0, _, _ = window_system(c.truth, c.imu, c.calibration)
    assert 0 < len(A) < len(A0)
    assert abs(estimate_imu_scale(c.truth.subset(keep), c.imu, c.calibration).scale - 1.0) < 2e-3
    e = estimate_imu_scale(c.truth, None, c.calibration)
    assert not e.conclusive and e.reason == "no IMU" and np.isnan(e.scale)
    few = estimate_imu_scale(c.truth.subset(np.arange(20)), c.imu, c.calibration)
    assert not few.conclusive


def test_a_still_head_is_inconclusive(head_2s_exact: HeadCase) -> None:
    from megovista_core.labels.trajectory import PoseTrajectory
    c = head_2s_exact
    T = len(c.truth)
    still = PoseTrajectory(c.truth.timestamps_ns, np.repeat(c.truth.R[:1], T, 0), np.repeat(c.truth.t[:1], T, 0))
    rng = np.random.default_rng(0)
    n = len(c.imu)
    f = np.tile(c.calibration.imu_from_rig.R @ c.truth.R[0].T @ np.array([0, 0, 9.81]), (n, 1))
    imu = ImuData(c.imu.timestamps_ns, np.zeros((n, 3)), f + rng.normal(0, 0.02, (n, 3)))
    e = estimate_imu_scale(still, imu, c.calibration, ImuScaleParams())
    assert not e.conclusive and "excitation" in e.reason
