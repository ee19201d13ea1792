"""A synthetic episode with a mocap-like reference and its labels, for the eval tests.

The episode is built here from closed-form smooth motion (sums of sines), so every quantity
is known exactly: ``mocap_from_rig`` at the reference's 120 Hz, a random ``cluster_from_rig``
X, a random gauge ``world_from_mocap``, two wearer hands in front of the MID camera at the
rig frames (60 fps, on every second reference sample so that interpolation is exact), and
the label files a perfect pipeline would write.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from megovista_core.camera.kannala_brandt import KannalaBrandt
from megovista_core.camera.rig import CameraCalibration, RigCalibration
from megovista_core.eval.hands import rest_hand
from megovista_core.geometry.se3 import Rigid3
from megovista_core.geometry.so3 import so3_exp
from megovista_core.labels.hands_table import HandsTable, HandTrack, write_hands_csv
from megovista_core.labels.trajectory import PoseTrajectory, write_tum

T0_NS = 1_700_000_000_000_000_000
REF_HZ = 120.0


def make_calibration(width: int = 640, height: int = 480) -> RigCalibration:
    """A MID + LEFT rig with a mild Kannala–Brandt fisheye."""
    mid = KannalaBrandt(width, height, 180.0, 180.0, (width - 1) / 2, (height - 1) / 2,
                        np.array([0.02, -0.005, 0.001, 0.0]))
    left = replace(mid)
    cams = {"mid": CameraCalibration("mid", mid, Rigid3.identity()),
            "left": CameraCalibration("left", left, Rigid3(np.eye(3), [0.06, 0.0, 0.0]))}
    return RigCalibration(cams)


def random_rigid(rng: np.random.Generator, t_scale: float) -> Rigid3:
    return Rigid3(so3_exp(rng.normal(size=3) * 1.0), rng.normal(size=3) * t_scale)


def _sines(rng: np.random.Generator, t: np.ndarray, dims: int, amp: float,
           freq: tuple[float, float]) -> np.ndarray:
    out = np.zeros((len(t), dims))
    for _ in range(3):
        a = rng.uniform(0.3, 1.0, dims) * amp
        w = 2 * np.pi * rng.uniform(*freq, dims)
        ph = rng.uniform(0, 2 * np.pi, dims)
        out += a * np.sin(w * t[:, None] + ph)
    return out


@dataclass
class Episode:
    """A synthetic episode (all poses COLMAP-style ``b_from_a``)."""

    calibration: RigCalibration
    cluster_from_rig: Rigid3
    gauge: Rigid3  # world_from_mocap
    ref_ts: np.ndarray  # (N,) 120 Hz
    mocap_from_rig_ref: PoseTrajectory  # at ref_ts
    frames: np.ndarray  # (F,) rig frames
    mocap_from_rig_frames: PoseTrajectory  # the truth at the rig frames
    ref_hands: HandsTable  # mocap frame, ref_ts
    hands_mid: HandsTable  # frames
    hands_world: HandsTable  # frames

    @property
    def world_from_rig(self) -> PoseTrajectory:
        m = self.mocap_from_rig_frames
        return PoseTrajectory(m.timestamps_ns, self.gauge.R @ m.R, m.t @ self.gauge.R.T + self.gauge.t)

    @property
    def mocap_from_cluster(self) -> PoseTrajectory:
        Xi = self.cluster_from_rig.inverse()
        m = self.mocap_from_rig_ref
        return PoseTrajectory(m.timestamps_ns, m.R @ Xi.R, m.t + m.R @ Xi.t)

    def write_reference(self, root: Path) -> Path:
        ref = root / "reference"
        ref.mkdir(parents=True, exist_ok=True)
        write_tum(ref / "head_cluster.tum", self.mocap_from_cluster)
        write_hands_csv(ref / "hands.csv", self.ref_hands, with_confidence=False)
        return ref

    def write_labels(self, root: Path, head: PoseTrajectory | None = None,
                     hands_mid: HandsTable | None = None, hands_world: HandsTable | None = None,
                     with_hands: bool = True) -> Path:
        lab = root / "labels"
        lab.mkdir(parents=True, exist_ok=True)
        write_tum(lab / "head_trajectory.tum", head if head is not None else self.world_from_rig)
        if with_hands:
            write_hands_csv(lab / "hands_mid.csv", hands_mid or self.hands_mid)
            write_hands_csv(lab / "hands_world.csv", hands_world or self.hands_world)
        return lab


def make_episode(seed: int = 0, seconds: float = 12.0,
                 left_gap_s: tuple[float, float] = (3.0, 4.0), frame_phase: int = 0) -> Episode:
    """Build a synthetic episode; the left hand is absent during ``left_gap_s``.

    The motion is evaluated on a 240 Hz grid: the reference takes its even samples (120 Hz),
    the rig frames every fourth sample (60 fps) — on reference samples for ``frame_phase``
    0, half-way between two for 1 (then the reference's interpolation is exercised).
    """
    rng = np.random.default_rng(seed)
    n = 2 * int(seconds * REF_HZ) + 1
    k = np.arange(n)
    fine_ts = T0_NS + np.round(k * 1e9 / (2 * REF_HZ)).astype(np.int64)
    t = (fine_ts - T0_NS) * 1e-9
    # Head: a walk about the room with a pivoting head.
    pos = np.array([1.0, 2.0, 1.6]) + _sines(rng, t, 3, 0.25, (0.05, 0.4))
    rv = _sines(rng, t, 3, 0.35, (0.1, 0.6))
    R = so3_exp(np.array([1.2, -0.4, 0.3])) @ so3_exp(rv)
    X = random_rigid(rng, 0.08)
    G = Rigid3(so3_exp(np.array([0.0, 0.0, rng.uniform(-np.pi, np.pi)])), rng.normal(size=3))
    ref_idx = np.arange(0, n, 2)
    frame_idx = np.arange(4 + frame_phase, n - 4, 4)  # strictly inside the reference
    ref_ts, frames = fine_ts[ref_idx], fine_ts[frame_idx]

    ref_hands: HandsTable = {}
    hands_mid: HandsTable = {}
    hands_world: HandsTable = {}
    for side, x0 in (("right", 0.12), ("left", -0.12)):
        wrist = np.array([x0, 0.14, 0.40]) + _sines(rng, t, 3, 0.04, (0.2, 0.8))
        hrot = so3_exp(np.array([0.2, 0.0, 0.0]) + _sines(rng, t, 3, 0.25, (0.2, 0.7)))
        art = _sines(rng, t, 63, 0.004, (0.3, 1.0)).reshape(n, 21, 3)
        art[:, 0] = 0.0
        local = rest_hand(side)[None] + art
        jr = wrist[:, None, :] + np.einsum("nij,nkj->nki", hrot, local)  # rig frame
        jm = np.einsum("nij,nkj->nki", R, jr) + pos[:, None, :]  # mocap frame
        jw = jm @ G.R.T + G.t  # world frame
        pr = np.ones(n, bool)
        if side == "left":
            pr &= ~((t >= left_gap_s[0]) & (t < left_gap_s[1]))
        # Presence at a frame between two reference samples needs both.
        pf = pr[frame_idx] if frame_phase == 0 else pr[frame_idx - 1] & pr[frame_idx + 1]
        ref_hands[side] = HandTrack(ref_ts, pr[ref_idx],
                                    np.where(pr[ref_idx, None, None], jm[ref_idx], 0.0))
        hands_mid[side] = HandTrack(frames, pf, np.where(pf[:, None, None], jr[frame_idx], 0.0),
                                    pf.astype(float))
        hands_world[side] = HandTrack(frames, pf,
                                      np.where(pf[:, None, None], jw[frame_idx], 0.0),
                                      pf.astype(float))
    return Episode(make_calibration(), X, G, ref_ts, PoseTrajectory(ref_ts, R[ref_idx], pos[ref_idx]),
                   frames, PoseTrajectory(frames, R[frame_idx], pos[frame_idx]), ref_hands,
                   hands_mid, hands_world)
