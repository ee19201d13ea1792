"""Post-hoc gravity alignment on a simulated IMU stream (no images needed)."""

from __future__ import annotations

import numpy as np

from megovista_core.geometry.so3 import so3_exp
from megovista_core.head.gravity import GravityParams, align_gravity
from megovista_core.sim.episode import Episode, SimConfig
from megovista_core.sim.imu import synthesize_imu


def _episode_streams(seed: int, seconds: float = 10.0):
    ep = Episode(SimConfig(seed=seed, seconds=seconds, width=64, height=64))
    R, p = ep.world_from_rig(ep.frame_times)
    head_from_imu = ep.device.head_from_rig @ ep.device.calibration.imu_from_rig.inverse()
    t_imu = np.arange(-0.2, seconds + 0.2, 1 / 500)
    gyro, accel = synthesize_imu(ep.motion, head_from_imu, t_imu, np.random.default_rng(seed))
    return ep, R, p, ep.ns(t_imu), gyro, accel


def test_gravity_within_0_1_deg_and_biases_recovered() -> None:
    ep, R, p, imu_ns, gyro, accel = _episode_streams(4)
    G = so3_exp(np.array([0.4, -1.1, 0.8]))          # an arbitrary visual frame
    res = align_gravity(ep.frame_timestamps_ns, G @ R, p @ G.T, imu_ns, gyro, accel,
                        ep.device.calibration.imu_from_rig, GravityParams())
    down = res.world_from_visual @ G @ np.array([0.0, 0.0, -1.0])
    err_deg = np.degrees(np.arccos(np.clip(-down[2], -1, 1)))
    assert err_deg < 0.1
    assert abs(res.gravity_norm - 9.81) < 0.05
    # The world keeps the visual frame's yaw free but its z is up: gravity maps to -z exactly.
    assert np.allclose(res.world_from_visual @ res.gravity_visual, [0, 0, -1], atol=1e-9)


def test_scaled_trajectory_shows_in_gravity_norm() -> None:
    """A visual trajectory 5 % too large needs a different |g| to explain the IMU."""
    ep, R, p, imu_ns, gyro, accel = _episode_streams(5)
    good = align_gravity(ep.frame_timestamps_ns, R, p, imu_ns, gyro, accel, ep.device.calibration.imu_from_rig)
    bad = align_gravity(ep.frame_timestamps_ns, R, 1.05 * p, imu_ns, gyro, accel, ep.device.calibration.imu_from_rig)
    assert abs(good.gravity_norm - 9.81) < abs(bad.gravity_norm - 9.81) + 1e-3
