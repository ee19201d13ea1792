"""IMU streams of foreign rigs into the recording contract (DESIGN 4.1).

The contract's IMU sample is ``(timestamp_ns, angular_velocity rad/s, linear_acceleration
m/s²)`` in the IMU's own frame, whose pose is the calibration's ``imu_from_rig``; the
accelerometer reports specific force (a resting IMU reads +9.81 m/s² along its up axis);
timestamps are integer nanoseconds on the IMU's clock, ``time_offset_ns`` added to them gives
the camera clock. EuRoC/ASL, TUM-VI and Aria already report specific force in their IMU
frame, so conversion is: seconds or other units to ns and SI, a fixed axis change when a
format needs one, sorting, and dropping the samples the contract cannot hold (repeated or
decreasing timestamps, non-finite values).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from megovista_core.recording.reader import ImuData

Array = NDArray[np.float64]
GRAVITY = 9.81


@dataclass(frozen=True)
class ImuCleanup:
    """What :func:`clean_imu` removed.

    Attributes:
        non_finite: samples with NaN/inf values.
        duplicate_or_unsorted: samples whose timestamp repeats an earlier one (after sorting).
        negative_time: samples before t = 0 ns (the contract's timestamps are unsigned).
    """

    non_finite: int = 0
    duplicate_or_unsorted: int = 0
    negative_time: int = 0

    @property
    def total(self) -> int:
        return self.non_finite + self.duplicate_or_unsorted + self.negative_time


def clean_imu(timestamps_ns: NDArray[np.int64], angular_velocity: Array,
              linear_acceleration: Array) -> tuple[ImuData, ImuCleanup]:
    """Sort samples by time and drop those the contract cannot hold.

    Args:
        timestamps_ns: (N,) integer ns.
        angular_velocity: (N, 3) rad/s.
        linear_acceleration: (N, 3) m/s² (specific force).

    Returns:
        (samples with strictly increasing non-negative timestamps, what was dropped).
    """
    t = np.asarray(timestamps_ns, dtype=np.int64).reshape(-1)
    w = np.asarray(angular_velocity, dtype=np.float64).reshape(len(t), 3)
    a = np.asarray(linear_acceleration, dtype=np.float64).reshape(len(t), 3)
    finite = np.isfinite(w).all(1) & np.isfinite(a).all(1)
    nonneg = t >= 0
    keep = finite & nonneg
    t, w, a = t[keep], w[keep], a[keep]
    order = np.argsort(t, kind="stable")
    t, w, a = t[order], w[order], a[order]
    first = np.ones(len(t), bool)
    first[1:] = np.diff(t) > 0
    dup = int((~first).sum())
    return (ImuData(t[first], w[first], a[first]),
            ImuCleanup(int((~finite).sum()), dup, int((finite & ~nonneg).sum())))


def rotate_imu(data: ImuData, R_dst_from_src: Array) -> ImuData:
    """Express the samples in another frame rigidly attached to the IMU (rotation only: the
    accelerometer's lever arm does not change by re-labelling axes).

    Args:
        data: samples in the source axes.
        R_dst_from_src: (3, 3) rotation.
    """
    R = np.asarray(R_dst_from_src, dtype=np.float64).reshape(3, 3)
    return ImuData(data.timestamps_ns, data.angular_velocity @ R.T, data.linear_acceleration @ R.T)


def window(data: ImuData, start_ns: int, stop_ns: int) -> ImuData:
    """Samples with ``start_ns <= t <= stop_ns``."""
    m = (data.timestamps_ns >= start_ns) & (data.timestamps_ns <= stop_ns)
    return ImuData(data.timestamps_ns[m], data.angular_velocity[m], data.linear_acceleration[m])


def rate_hz(data: ImuData) -> float | None:
    """Sample rate from the median period (None with fewer than two samples)."""
    if len(data) < 2:
        return None
    return 1e9 / float(np.median(np.diff(data.timestamps_ns)))


def up_axis_check(data: ImuData, R_world_from_imu: Array, up_world: Array = (0.0, 0.0, 1.0)
                  ) -> dict[str, float]:
    """How well the accelerometer's mean specific force points up in a world frame.

    Over a stretch of motion the mean of ``R_world_from_imu(t) · a(t)`` is gravity's reaction
    plus the mean acceleration (small over seconds): a contract-conform IMU gives about
    ``+9.81 · up``. A sign-flipped accelerometer gives ``−9.81 · up``.

    Args:
        data: N samples.
        R_world_from_imu: (N, 3, 3) IMU orientation at each sample.
        up_world: the world's up direction.

    Returns:
        ``{"mean_specific_force_up": m/s², "angle_to_up_deg": degrees}``.
    """
    f = np.einsum("nij,nj->ni", np.asarray(R_world_from_imu, np.float64), data.linear_acceleration)
    m = f.mean(axis=0)
    up = np.asarray(up_world, np.float64)
    up = up / np.linalg.norm(up)
    ang = float(np.degrees(np.arccos(np.clip(m @ up / max(np.linalg.norm(m), 1e-12), -1, 1))))
    return {"mean_specific_force_up": float(m @ up), "angle_to_up_deg": ang}
