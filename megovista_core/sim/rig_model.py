"""The simulated device: camera rig, IMU and marker cluster, fixed per capture day.

Frames: the *head* frame has x forward, y left, z up; the rig frame is the MID camera frame
(OpenCV axes: x right, y down, z forward), tilted down by ``mid_tilt_deg``. The device's
nominal geometry is fixed (one headset); every capture day re-mounts it with small offsets
(side cameras rotate by ~0.3°, shift by ~0.5 mm; intrinsics shift slightly) and re-attaches
the mocap marker cluster (``cluster_from_rig`` changes by centimetres and degrees).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from megovista_core.camera.kannala_brandt import KannalaBrandt
from megovista_core.camera.rig import CameraCalibration, RigCalibration
from megovista_core.geometry.se3 import Rigid3
from megovista_core.geometry.so3 import so3_exp

DEVICE_SEED = 20260907
FOV_HALF_DEG = 95.0  # 190° lens: the image circle ends here


def _rz(deg: float) -> np.ndarray:
    a = np.radians(deg)
    return np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1.0]])


def head_from_camera_rotation(tilt_deg: float, yaw_deg: float) -> np.ndarray:
    """Rotation of a camera looking forward, tilted down by ``tilt_deg``, yawed left by ``yaw_deg``.

    Returns:
        (3, 3) ``R_head_from_cam`` (columns: camera x, y, z axes in the head frame).
    """
    t = np.radians(tilt_deg)
    z = np.array([np.cos(t), 0.0, -np.sin(t)])
    x = np.array([0.0, -1.0, 0.0])
    y = np.cross(z, x)
    return _rz(yaw_deg) @ np.stack([x, y, z], axis=1)


@dataclass(frozen=True)
class SimDevice:
    """One capture day of the simulated headset.

    Attributes:
        calibration: the factory calibration written into recordings (exact for the sim).
        head_from_rig: pose of the MID camera in the head frame.
        cluster_from_rig: the mocap marker cluster's constant offset for the day.
    """

    calibration: RigCalibration
    head_from_rig: Rigid3
    cluster_from_rig: Rigid3


def make_intrinsics(rng: np.random.Generator, width: int, height: int) -> KannalaBrandt:
    """A 190° Kannala–Brandt lens whose 95° circle fills ~97 % of the shorter side."""
    k = np.array([0.03, -0.008, 0.002, -0.0003]) + rng.normal(0, [0.003, 0.001, 3e-4, 5e-5])
    theta = np.radians(FOV_HALF_DEG)
    t2 = theta * theta
    r = theta * (1 + t2 * (k[0] + t2 * (k[1] + t2 * (k[2] + t2 * k[3]))))
    f = 0.485 * min(width, height) / r * (1 + rng.normal(0, 0.003))
    cx = (width - 1) / 2 + rng.normal(0, 0.004 * width)
    cy = (height - 1) / 2 + rng.normal(0, 0.004 * height)
    return KannalaBrandt(width, height, f * (1 + rng.normal(0, 5e-4)), f, cx, cy, k)


def make_device(day: int, width: int, height: int, cameras: tuple[str, ...] = ("mid", "left", "right"),
                with_imu: bool = True) -> SimDevice:
    """Build the rig of one capture day.

    Args:
        day: capture day; fixes mounting offsets, intrinsics and ``cluster_from_rig``.
        width, height: image size of every camera, pixels.
        cameras: which cameras the rig has (``mid`` plus one or both sides).
        with_imu: whether the rig carries an IMU.

    Returns:
        The device for that day.
    """
    dev = np.random.default_rng(DEVICE_SEED)
    lateral = dev.uniform(0.06, 0.08)
    toe_out = dev.uniform(25.0, 35.0)
    tilt = 30.0 + dev.uniform(-2, 2)
    rng = np.random.default_rng([DEVICE_SEED, day])

    mid_in_head = np.array([0.09, 0.0, 0.03])
    R_head_mid = head_from_camera_rotation(tilt, 0.0)
    head_from_rig = Rigid3(R_head_mid, mid_in_head)

    cams: dict[str, CameraCalibration] = {}
    for name in cameras:
        model = make_intrinsics(np.random.default_rng([DEVICE_SEED, day, ("mid", "left", "right").index(name)]),
                                width, height)
        if name == "mid":
            cams[name] = CameraCalibration(name, model, Rigid3.identity())
            continue
        side = 1.0 if name == "left" else -1.0
        R_head_cam = head_from_camera_rotation(tilt, side * toe_out)
        R_head_cam = so3_exp(rng.normal(0, np.radians(0.3), 3)) @ R_head_cam
        p_head = mid_in_head + np.array([-0.005, side * lateral, 0.0]) + rng.normal(0, 0.0005, 3)
        rig_from_cam = head_from_rig.inverse() @ Rigid3(R_head_cam, p_head)
        cams[name] = CameraCalibration(name, model, rig_from_cam.inverse())

    imu_from_rig = None
    if with_imu:
        R_head_imu = so3_exp(np.radians([0.8, -0.5, 1.2]))  # IMU axes ≈ head axes
        head_from_imu = Rigid3(R_head_imu, np.array([0.04, 0.01, 0.05]))
        imu_from_rig = head_from_imu.inverse() @ head_from_rig

    R_cluster = so3_exp(rng.normal(0, 1.0, 3))
    cluster_in_head = np.array([0.0, 0.0, 0.13]) + rng.normal(0, 0.01, 3)
    head_from_cluster = Rigid3(R_cluster, cluster_in_head)
    cluster_from_rig = head_from_cluster.inverse() @ head_from_rig
    calib = RigCalibration(cams, imu_from_rig, 0)
    return SimDevice(calib, head_from_rig, cluster_from_rig)
