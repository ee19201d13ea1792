"""Fixtures for the camera tests: realistic random fisheye calibrations and a reference rig."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import assume
from hypothesis import strategies as st

from megovista_core.camera.kannala_brandt import KannalaBrandt
from megovista_core.camera.rig import CameraCalibration, RigCalibration
from megovista_core.geometry.se3 import Rigid3
from megovista_core.geometry.so3 import so3_exp


@st.composite
def fisheye_cameras(draw: st.DrawFn) -> KannalaBrandt:
    """A realistic 180–200° Kannala–Brandt fisheye on a 300–1000 px image.

    fx in [150, 400] px, fy within 1 % of fx, principal point within 5 % of the image centre,
    k1 ∈ [-0.05, 0.1], k2 ∈ [-0.02, 0.02], k3 ∈ [-0.005, 0.005], k4 ∈ [-0.001, 0.001], and
    the lens valid (no fold-back) at least up to half its field of view.
    """
    w = draw(st.integers(300, 1000))
    h = draw(st.integers(300, 1000))
    fx = draw(st.floats(150.0, 400.0))
    fy = fx * (1.0 + draw(st.floats(-0.01, 0.01)))
    cx = (w - 1) / 2 + draw(st.floats(-0.05, 0.05)) * w
    cy = (h - 1) / 2 + draw(st.floats(-0.05, 0.05)) * h
    k = np.array([draw(st.floats(-0.05, 0.1)), draw(st.floats(-0.02, 0.02)),
                  draw(st.floats(-0.005, 0.005)), draw(st.floats(-0.001, 0.001))])
    fov = math.radians(draw(st.floats(180.0, 200.0)))
    cam = KannalaBrandt(w, h, fx, fy, cx, cy, k)
    # Realistic lenses are monotone over their own field of view.
    assume(cam.theta_max >= fov / 2)
    return cam


@pytest.fixture(scope="session")
def fisheye_strategy() -> st.SearchStrategy[KannalaBrandt]:
    """The hypothesis strategy :func:`fisheye_cameras` (draw it with ``st.data()``)."""
    return fisheye_cameras()


@pytest.fixture(scope="session")
def fisheye() -> KannalaBrandt:
    """A fixed 190° fisheye, 640×480."""
    return KannalaBrandt(640, 480, 250.0, 251.0, 320.3, 239.7, [0.02, -0.005, 0.001, -0.0002])


@pytest.fixture(scope="session")
def foldback() -> KannalaBrandt:
    """A lens whose r(θ) = θ(1 - 0.3θ²) folds back at θ_max = 1/√0.9 rad."""
    return KannalaBrandt(640, 480, 250.0, 250.0, 320.0, 240.0, [-0.3, 0.0, 0.0, 0.0])


def make_rig(with_imu: bool = True, names: tuple[str, ...] = ("mid", "left", "right"),
             ) -> RigCalibration:
    """A three-camera head rig (side cameras yawed ±60°, 6–7 cm baseline) with an IMU."""
    mid = KannalaBrandt(640, 480, 250.0, 251.0, 320.3, 239.7, [0.02, -0.005, 0.001, -0.0002])
    left = KannalaBrandt(800, 600, 300.0, 300.5, 401.0, 298.0, [0.01, -0.002, 0.0005, -0.0001])
    right = KannalaBrandt(800, 600, 299.0, 299.2, 398.5, 301.5, [0.015, -0.003, 0.0002, 0.0])
    poses = {
        "mid": Rigid3.identity(),
        "left": Rigid3(so3_exp(np.array([0.02, -1.05, 0.01])), np.array([0.065, 0.004, -0.01])),
        "right": Rigid3(so3_exp(np.array([-0.01, 1.04, 0.03])), np.array([-0.062, 0.002, -0.012])),
    }
    models = {"mid": mid, "left": left, "right": right}
    cams = {n: CameraCalibration(n, models[n], poses[n]) for n in names}
    imu = Rigid3(so3_exp(np.array([0.5, -0.2, 0.1])), np.array([0.01, -0.03, 0.02])) if with_imu else None
    return RigCalibration(cams, imu, 1_234_567 if with_imu else 0)


@pytest.fixture()
def rig() -> RigCalibration:
    """The reference three-camera rig with an IMU (see :func:`make_rig`)."""
    return make_rig()


@pytest.fixture()
def rig_factory():
    """:func:`make_rig` itself, for variants."""
    return make_rig
