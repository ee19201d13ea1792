"""Fixtures for the QC tests: simulated head motion with a consistent IMU, and the wearer's
hands, straight from the simulator's time functions (no rendering)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pytest

from megovista_core.camera.rig import RigCalibration
from megovista_core.geometry.so3 import so3_exp
from megovista_core.labels.hands_table import HandsTable, HandTrack
from megovista_core.labels.trajectory import PoseTrajectory
from megovista_core.recording.reader import ImuData
from megovista_core.sim.episode import Episode, SimConfig
from megovista_core.sim.imu import ImuNoise, synthesize_imu

NO_NOISE = ImuNoise(0.0, 0.0, 0.0, 0.0, 0.0, 0.0)


@dataclass
class HeadCase:
    """An episode's exact head trajectory, a noisy copy (head-stage-like) and its IMU."""

    episode: Episode
    calibration: RigCalibration
    truth: PoseTrajectory
    visual: PoseTrajectory
    imu: ImuData

    def scaled(self, s: float, noisy: bool = True) -> PoseTrajectory:
        """The trajectory a head stage with a gauge error ``s`` would report (positions × s)."""
        tr = self.visual if noisy else self.truth
        return PoseTrajectory(tr.timestamps_ns, tr.R, tr.t[0] + s * (tr.t - tr.t[0]))


def make_head_case(seed: int, seconds: float, imu_noise: ImuNoise | None = None,
                   pos_sigma_m: float = 5e-4, rot_sigma_deg: float = 0.05) -> HeadCase:
    ep = Episode(SimConfig(seed=seed, day=0, seconds=seconds, fps=60.0))
    cal = ep.device.calibration
    imu_t = np.arange(-0.5, seconds + 0.5, 1.0 / 500.0)
    head_from_imu = ep.device.head_from_rig @ cal.imu_from_rig.inverse()
    gyro, acc = synthesize_imu(ep.motion, head_from_imu, imu_t, np.random.default_rng([seed, 77]),
                               imu_noise or ImuNoise())
    R, p = ep.world_from_rig(ep.frame_times)
    rng = np.random.default_rng([seed, 5])
    Rn = R @ so3_exp(rng.normal(0, np.radians(rot_sigma_deg), (len(R), 3)))
    pn = p + rng.normal(0, pos_sigma_m, p.shape)
    ts = ep.frame_timestamps_ns
    return HeadCase(ep, cal, PoseTrajectory(ts, R, p), PoseTrajectory(ts, Rn, pn),
                    ImuData(ep.ns(imu_t), gyro, acc))


@pytest.fixture(scope="session")
def head_2s_exact() -> HeadCase:
    """2 s, noise-free IMU and trajectory."""
    return make_head_case(0, 2.0, NO_NOISE, 0.0, 0.0)


@pytest.fixture(scope="session")
def head_8s() -> HeadCase:
    """8 s (not rendered: the IMU route needs seconds of excitation), realistic noise."""
    return make_head_case(1, 8.0)


@pytest.fixture(scope="session")
def wearer_hands() -> tuple[Episode, HandsTable]:
    """The wearer's hands at 60 fps for 4 s (world frame), as a label table."""
    ep = Episode(SimConfig(seed=2, day=0, seconds=4.0, fps=60.0))
    st = ep.hand_states(ep.frame_times)["wearer"]
    ts = ep.frame_timestamps_ns
    return ep, {s: HandTrack(ts, np.ones(len(ts), bool), h.joints.copy()) for s, h in st.items()}
