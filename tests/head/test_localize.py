"""Pose-only localisation of a generalised camera from 2D–3D correspondences."""

from __future__ import annotations

import numpy as np

from megovista_core.geometry.so3 import angle_between, so3_exp
from megovista_core.head.localize import LocalizeParams, pixel_angles, refine_rig_pose
from tests.head.conftest import make_sequence


def _correspondences(seq, k, noise=0.0, outliers=0.0, seed=0):
    rng = np.random.default_rng(seed)
    X, rays, ci, pa = [], [], [], []
    for j, c in enumerate(seq.cameras):
        f = seq.features[(k, c)]
        model = seq.calib[c].model
        uv = f.uv + rng.normal(0, noise, f.uv.shape) if noise else f.uv
        r, _ = model.unproject(uv)
        pts = seq.points[seq.point_of[(k, c)]].copy()
        bad = rng.random(len(pts)) < outliers
        pts[bad] += rng.normal(0, 0.3, (int(bad.sum()), 3))
        X.append(pts)
        rays.append(r)
        ci.append(np.full(len(r), j))
        pa.append(pixel_angles(model, uv))
    cams = [(seq.calib[c].cam_from_rig.R, seq.calib[c].cam_from_rig.t) for c in seq.cameras]
    return np.concatenate(X), np.concatenate(rays), np.concatenate(ci), cams, np.concatenate(pa)


def test_exact_correspondences_recover_the_pose() -> None:
    seq = make_sequence(n_keyframes=3, seed=5)
    k = 1
    R_rw = seq.R_wr[k].T
    t_rw = -R_rw @ seq.p_wr[k]
    X, rays, ci, cams, pa = _correspondences(seq, k)
    R0 = so3_exp(np.radians([2.0, -1.0, 3.0])) @ R_rw
    t0 = t_rw + np.array([0.02, -0.01, 0.015])
    est = refine_rig_pose(R0, t0, X, rays, ci, cams, pa, LocalizeParams(iterations=15))
    assert np.degrees(angle_between(est.R, R_rw)) < 1e-7
    assert np.linalg.norm(-est.R.T @ est.t + R_rw.T @ t_rw) < 1e-8
    assert est.inliers.all()


def test_robust_to_outliers_and_noise() -> None:
    seq = make_sequence(n_keyframes=3, seed=6)
    k = 2
    R_rw = seq.R_wr[k].T
    t_rw = -R_rw @ seq.p_wr[k]
    X, rays, ci, cams, pa = _correspondences(seq, k, noise=0.5, outliers=0.1)
    p = LocalizeParams(iterations=15)
    est = refine_rig_pose(R_rw @ so3_exp(np.radians([0.5, 0.5, -0.5])), t_rw + 0.005, X, rays, ci, cams, pa, p)
    est = refine_rig_pose(est.R, est.t, X[est.inliers], rays[est.inliers], ci[est.inliers], cams,
                          pa[est.inliers], p)
    centre_err = np.linalg.norm(-est.R.T @ est.t + R_rw.T @ t_rw)
    assert centre_err < 1e-3 and np.degrees(angle_between(est.R, R_rw)) < 0.02
