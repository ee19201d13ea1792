"""IMU synthesis consistent with the head motion: gyro and specific force in the IMU frame.

gyro  = ω_imu + b_g(t) + n_g,      accel = R_imu_from_world (a_world − g) + b_a(t) + n_a,
with g = (0, 0, −9.81) m/s² in the z-up world, so a resting IMU reads +9.81 along its up
axis. Biases start at a random offset and random-walk; noise is white, with densities of a
consumer MEMS IMU (BMI088 / ICM-42688 class).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from megovista_core.geometry.se3 import Rigid3
from megovista_core.sim.motion import HeadMotion

GRAVITY = 9.81


@dataclass(frozen=True)
class ImuNoise:
    """Noise model (continuous-time densities).

    Attributes:
        gyro_density: rad/s/√Hz. accel_density: m/s²/√Hz.
        gyro_bias_walk: rad/s²/√Hz. accel_bias_walk: m/s³/√Hz.
        gyro_bias0: rad/s (σ of the initial bias). accel_bias0: m/s².
    """

    gyro_density: float = 7e-5
    accel_density: float = 1.2e-3
    gyro_bias_walk: float = 2e-5
    accel_bias_walk: float = 3e-4
    gyro_bias0: float = 3e-3
    accel_bias0: float = 0.03


def synthesize_imu(motion: HeadMotion, head_from_imu: Rigid3, t: NDArray, rng: np.random.Generator,
                   noise: ImuNoise = ImuNoise()) -> tuple[NDArray, NDArray]:
    """Gyro and accelerometer readings at times ``t``.

    Args:
        motion: the head motion.
        head_from_imu: the IMU's pose on the head.
        t: (N,) sample times, seconds (uniform).
        rng: random generator.
        noise: noise model.

    Returns:
        (gyro (N, 3) rad/s, accel (N, 3) m/s²) in the IMU frame.
    """
    R_wh = motion.rotation(t)
    R_wi = R_wh @ head_from_imu.R
    w_world = motion.angular_velocity_world(t)
    a_world = motion.point_acceleration_world(t, head_from_imu.t)
    f_world = a_world - np.array([0.0, 0.0, -GRAVITY])
    gyro = np.einsum("nji,nj->ni", R_wi, w_world)
    accel = np.einsum("nji,nj->ni", R_wi, f_world)
    dt = float(np.median(np.diff(t))) if len(t) > 1 else 0.002
    n = len(t)
    bg = rng.normal(0, noise.gyro_bias0, 3) + np.cumsum(
        rng.normal(0, noise.gyro_bias_walk * np.sqrt(dt), (n, 3)), axis=0)
    ba = rng.normal(0, noise.accel_bias0, 3) + np.cumsum(
        rng.normal(0, noise.accel_bias_walk * np.sqrt(dt), (n, 3)), axis=0)
    gyro += bg + rng.normal(0, noise.gyro_density / np.sqrt(dt), (n, 3))
    accel += ba + rng.normal(0, noise.accel_density / np.sqrt(dt), (n, 3))
    return gyro, accel
