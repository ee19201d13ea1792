"""The head's rotation between frames, from the gyroscope — for predicting where a hand moves.

Between two frames a head-worn camera turns much faster than the hands move in the world:
a track's crop predicted from its previous landmarks falls behind when the head turns. The
gyroscope gives that turn exactly: integrated between the two frames' capture times (on the
camera clock: the calibration's ``time_offset_ns`` applied) and carried into the camera
frame through ``imu_from_rig`` (the rig frame is MID's), it rotates the previous landmarks'
rays to where a world-fixed hand would now be seen.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from megovista_core.geometry.so3 import so3_exp

Array = NDArray[np.float64]


def camera_turns(frame_ns: NDArray[np.int64], imu_ns: NDArray[np.int64], gyro: Array,
                 imu_from_cam: Array) -> Array:
    """``cam_now_from_cam_prev`` for every frame (identity for the first).

    Args:
        frame_ns: (F,) the camera's capture times, ns, camera clock.
        imu_ns: (N,) gyroscope times, ns, already on the camera clock.
        gyro: (N, 3) angular velocity, rad/s, IMU frame.
        imu_from_cam: (3, 3) rotation, camera frame -> IMU frame.

    Returns:
        (F, 3, 3): the rotation taking a direction fixed in the world, as seen from the camera
        at frame f - 1, to how it is seen at frame f.
    """
    frame_ns = np.asarray(frame_ns, dtype=np.int64)
    imu_ns = np.asarray(imu_ns, dtype=np.int64)
    gyro = np.asarray(gyro, dtype=np.float64)
    if gyro.shape != (len(imu_ns), 3):
        raise ValueError(f"gyro must be ({len(imu_ns)}, 3), got {gyro.shape}")
    Rc = np.asarray(imu_from_cam, dtype=np.float64)
    out = np.tile(np.eye(3), (len(frame_ns), 1, 1))
    if len(imu_ns) < 2:
        return out
    for f in range(1, len(frame_ns)):
        t0, t1 = int(frame_ns[f - 1]), int(frame_ns[f])
        if t1 <= t0:
            continue
        # piecewise-constant rates on [t0, t1]: the sample at or before each instant
        cuts = np.concatenate([[t0], imu_ns[(imu_ns > t0) & (imu_ns < t1)], [t1]])
        idx = np.clip(np.searchsorted(imu_ns, cuts[:-1], side="right") - 1, 0, len(imu_ns) - 1)
        R = np.eye(3)                               # imu_prev_from_imu_now, accumulated
        for k, dt in zip(idx, np.diff(cuts) * 1e-9):
            R = R @ so3_exp(gyro[k] * dt)
        cam_prev_from_cam_now = Rc.T @ R @ Rc
        out[f] = cam_prev_from_cam_now.T
    return out


__all__ = ["camera_turns"]
