"""Synthetic rig sequences with exact correspondences (no images) for the head stage."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pytest

from megovista_core.camera.rig import RigCalibration
from megovista_core.head.features import ImageFeatures
from megovista_core.sim.motion import euler_zyx
from megovista_core.sim.rig_model import make_device


@dataclass
class SyntheticSequence:
    calib: RigCalibration
    cameras: list[str]
    R_wr: np.ndarray          # (K, 3, 3) world_from_rig at keyframes
    p_wr: np.ndarray          # (K, 3)
    points: np.ndarray        # (P, 3) world
    features: dict            # (k, cam) -> ImageFeatures
    point_of: dict            # (k, cam) -> (n,) point index of each feature
    matches: dict             # ((k, ca), (k', cb)) -> (m, 2)


def make_sequence(cameras=("mid", "left", "right"), n_keyframes=8, pure_rotation=False, noise_px=0.0,
                  seed=0, size=480) -> SyntheticSequence:
    rng = np.random.default_rng(seed)
    dev = make_device(0, size, size, tuple(cameras))
    calib = dev.calibration
    # Points on the walls, floor and furniture-like clusters of a 5 x 4 x 2.7 m room.
    n = 2500
    pts = rng.uniform([0.2, 0.2, 0.1], [4.8, 3.8, 2.6], (n, 3))
    face = rng.integers(0, 5, n)
    pts[face == 0, 0] = 0.0
    pts[face == 1, 0] = 5.0
    pts[face == 2, 1] = 0.0
    pts[face == 3, 1] = 4.0
    pts[face == 4, 2] = 0.0
    center = np.array([2.0, 2.0, 1.25])
    K = n_keyframes
    yaw = np.radians(np.linspace(-40, 40, K))
    pitch = np.radians(15 + 10 * np.sin(np.linspace(0, 3, K)))
    roll = np.radians(3 * np.cos(np.linspace(0, 2, K)))
    R_wh = euler_zyx(yaw, pitch, roll)
    head_from_rig = dev.head_from_rig
    R_wr = R_wh @ head_from_rig.R
    if pure_rotation:
        # Every rig frame shares one centre: rotation about the MID camera's centre.
        p_wr = np.tile(center, (K, 1))
    else:
        neck = np.array([-0.07, 0.0, -0.12])
        p_wr = center - np.einsum("kij,j->ki", R_wh, neck) + np.einsum("kij,j->ki", R_wh, head_from_rig.t)
        p_wr += np.stack([0.02 * np.sin(np.linspace(0, 2, K)), 0.01 * np.cos(np.linspace(0, 3, K)),
                          np.zeros(K)], 1)
    feats, point_of = {}, {}
    for k in range(K):
        for c in cameras:
            T = calib[c].cam_from_rig
            R_cw = T.R @ R_wr[k].T
            t_cw = T.t - R_cw @ p_wr[k]
            Xc = pts @ R_cw.T + t_cw
            model = calib[c].model
            uv, valid = model.project(Xc)
            ok = valid & model.in_image(uv, 2) & (Xc[:, 2] > np.cos(np.radians(84)) * np.linalg.norm(Xc, axis=1))
            idx = np.flatnonzero(ok)
            uv = uv[idx] + rng.normal(0, noise_px, (len(idx), 2)) if noise_px else uv[idx]
            rays, _ = model.unproject(uv)
            feats[(k, c)] = ImageFeatures(uv, rays, np.zeros((len(idx), 128), np.float32))
            point_of[(k, c)] = idx
    matches = {}
    keys = sorted(feats)
    for i, a in enumerate(keys):
        for b in keys[i + 1:]:
            if abs(a[0] - b[0]) > 2:
                continue
            common, ia, ib = np.intersect1d(point_of[a], point_of[b], return_indices=True)
            if len(common) >= 20:
                matches[(a, b)] = np.stack([ia, ib], 1)
    return SyntheticSequence(calib, list(cameras), R_wr, p_wr, pts, feats, point_of, matches)


@pytest.fixture(scope="module")
def three_camera_sequence() -> SyntheticSequence:
    return make_sequence()
