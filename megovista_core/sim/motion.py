"""Head motion: rotation-dominated, C²-smooth, with analytic-quality derivatives.

The head turns in hold-and-sweep yaw (to ±60°, bursts to ~200°/s), pitch (±30°) and a
little roll, pivoting about the neck (so rotation moves the cameras by centimetres), over a
torso that sways by centimetres and drifts slowly. ``world_from_head(t)`` is evaluated in
closed form; angular velocity and acceleration come from central differences of that closed
form with small steps (truncation error far below any IMU noise).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from megovista_core.sim.signals import MinJerkPath, SineSum, Signal, random_sweeps

Array = NDArray[np.float64]


def euler_zyx(yaw: Array, pitch: Array, roll: Array) -> Array:
    """``Rz(yaw) Ry(pitch) Rx(roll)`` for arrays of angles (radians); positive pitch is nose down.

    Returns:
        (..., 3, 3).
    """
    cy, sy = np.cos(yaw), np.sin(yaw)
    cp, sp = np.cos(pitch), np.sin(pitch)
    cr, sr = np.cos(roll), np.sin(roll)
    R = np.empty(np.shape(yaw) + (3, 3))
    R[..., 0, 0] = cy * cp
    R[..., 0, 1] = cy * sp * sr - sy * cr
    R[..., 0, 2] = cy * sp * cr + sy * sr
    R[..., 1, 0] = sy * cp
    R[..., 1, 1] = sy * sp * sr + cy * cr
    R[..., 1, 2] = sy * sp * cr - cy * sr
    R[..., 2, 0] = -sp
    R[..., 2, 1] = cp * sr
    R[..., 2, 2] = cp * cr
    return R


@dataclass(frozen=True)
class HeadMotion:
    """A head trajectory ``world_from_head(t)``, t in seconds from the first frame."""

    yaw: Signal
    pitch: Signal
    roll: Signal
    torso: tuple[Signal, Signal, Signal]
    torso_origin: Array
    heading: float
    neck_in_head: Array  # the pivot, head frame

    def rotation(self, t: Array) -> Array:
        """(..., 3, 3) ``R_world_from_head``."""
        return euler_zyx(self.heading + self.yaw.value(t), self.pitch.value(t), self.roll.value(t))

    def torso_position(self, t: Array) -> Array:
        """(..., 3) world position of the neck pivot."""
        t = np.asarray(t, dtype=np.float64)
        return self.torso_origin + np.stack([s.value(t) for s in self.torso], -1)

    def position(self, t: Array) -> Array:
        """(..., 3) world position of the head frame's origin."""
        R = self.rotation(t)
        return self.torso_position(t) - np.einsum("...ij,j->...i", R, self.neck_in_head)

    def pose(self, t: Array) -> tuple[Array, Array]:
        return self.rotation(t), self.position(t)

    def angular_velocity_world(self, t: Array, h: float = 1e-5) -> Array:
        """(..., 3) ω in the world frame, rad/s, from ``Ṙ Rᵀ``."""
        R0 = self.rotation(np.asarray(t) - h)
        R1 = self.rotation(np.asarray(t) + h)
        R = self.rotation(t)
        W = (R1 - R0) / (2 * h) @ np.swapaxes(R, -1, -2)
        return 0.5 * np.stack([W[..., 2, 1] - W[..., 1, 2], W[..., 0, 2] - W[..., 2, 0],
                               W[..., 1, 0] - W[..., 0, 1]], -1)

    def point_acceleration_world(self, t: Array, point_in_head: Array, h: float = 1e-3) -> Array:
        """(..., 3) world acceleration, m/s², of a point fixed in the head frame."""
        t = np.asarray(t, dtype=np.float64)

        def pos(tt: Array) -> Array:
            R, p = self.pose(tt)
            return p + np.einsum("...ij,j->...i", R, point_in_head)

        return (pos(t + h) - 2 * pos(t) + pos(t - h)) / (h * h)


def make_head_motion(rng: np.random.Generator, duration: float, calibration_capture: bool,
                     head_height: float = 1.25, origin_xy: Array | None = None,
                     heading: float = 0.0) -> HeadMotion:
    """Sample a head motion for an episode.

    Args:
        rng: random generator.
        duration: episode length, seconds.
        calibration_capture: a hand-eye capture: large rotations about all three axes.
        head_height: neck pivot height above the floor, metres.
        origin_xy: world (x, y) of the wearer.
        heading: the torso's yaw in the world, radians.
    """
    d = np.radians
    if calibration_capture:
        yaw = random_sweeps(rng, duration, d(-50), d(50), (d(40), d(120)), (0.2, 0.6))
        pitch = random_sweeps(rng, duration, d(-35), d(35), (d(30), d(90)), (0.2, 0.6))
        roll = random_sweeps(rng, duration, d(-25), d(25), (d(20), d(60)), (0.2, 0.6))
        sway = 0.05
    else:
        yaw = random_sweeps(rng, duration, d(-60), d(60), (d(40), d(120)), (0.4, 2.5),
                            burst_prob=0.2, burst_speed=d(200))
        pitch = random_sweeps(rng, duration, d(-10), d(30), (d(20), d(60)), (0.5, 2.5),
                              start=d(10), burst_prob=0.05, burst_speed=d(120))
        roll = random_sweeps(rng, duration, d(-6), d(6), (d(5), d(15)), (0.5, 3.0))
        sway = 0.02
    jitter = lambda amp: SineSum.random(rng, 3, amp, 0.15, 1.2)  # noqa: E731
    drift = lambda amp: random_sweeps(rng, duration, -amp, amp, (0.01, 0.03), (1.0, 4.0))  # noqa: E731
    torso = (Signal(drift(0.06), SineSum.random(rng, 3, sway, 0.1, 0.6)),
             Signal(drift(0.04), SineSum.random(rng, 3, sway, 0.1, 0.6)),
             Signal(drift(0.02), SineSum.random(rng, 3, 0.5 * sway, 0.1, 0.6)))
    xy = np.array([1.6, 2.0]) if origin_xy is None else np.asarray(origin_xy, dtype=np.float64)
    return HeadMotion(
        yaw=Signal(yaw, jitter(d(1.5))), pitch=Signal(pitch, jitter(d(1.0))),
        roll=Signal(roll, jitter(d(0.7))), torso=torso,
        torso_origin=np.array([xy[0], xy[1], head_height - 0.12]), heading=heading,
        neck_in_head=np.array([-0.07, 0.0, -0.12]))


__all__ = ["HeadMotion", "MinJerkPath", "euler_zyx", "make_head_motion"]
