"""Palm PnP, finger lifting, the articulated fit and the per-frame initialisation."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from megovista_core.camera.kannala_brandt import KannalaBrandt
from megovista_core.detect.detections import FrameDetections, HandDetection
from megovista_core.eval.hands import procrustes_errors
from megovista_core.geometry.so3 import angle_between, so3_exp
from megovista_core.mano.anatomy import anatomical_to_pose, rom_limits_rad
from megovista_core.mano.fit import NP, RELAXED_DEG, FitParams, _normal_equations, _Skeleton, fit_hands
from megovista_core.mano.frame_init import InitParams, WristRanges, init_frames
from megovista_core.mano.layer import builtin_hand_layer
from megovista_core.mano.lifting import lift_hand_pose
from megovista_core.mano.official import load_mano_layer
from megovista_core.mano.palm_pose import PALM_JOINTS, palm_poses
from megovista_core.mano.skeleton import OPENPOSE_FROM_MANO21, rest_hand
from megovista_core.sim.detections import DetectorModel, detect_hand
from megovista_core.sim.people import _PRESETS, preset_angles
from megovista_core.sim.rig_model import make_device


def _hands(side: str, n: int, seed: int, betas_sigma: float = 0.0, layer=None):
    """Random natural hands (the simulator's grasp presets) in front of the MID camera."""
    rng = np.random.default_rng(seed)
    layer = layer or builtin_hand_layer(side)
    names = sorted(_PRESETS)
    ang = np.stack([preset_angles(names[rng.integers(len(names))], rng, 8) for _ in range(n)])
    pose = anatomical_to_pose(ang, side)
    go = rng.normal(0, 1.5, (n, 3))
    d = rng.normal(0, 1, (n, 3))
    d[:, 2] = np.abs(d[:, 2]) + 0.5
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    r = rng.uniform(0.25, 0.6, n)
    betas = np.clip(rng.normal(0, betas_sigma, (n, 10)), -2, 2) if betas_sigma else np.zeros((n, 10))
    J = np.concatenate([layer.joints_numpy(go[i:i + 1], pose[i:i + 1], betas[i], d[i] * r[i]
                                           - layer.rest_joints()[0, 0].numpy()) for i in range(n)])
    return go, pose, J


def _noisy(model: KannalaBrandt, uv: np.ndarray, side: str, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    det = DetectorModel(miss_rate=0.0, flip_rate=0.0, min_visible=0.0)
    ones = np.ones(21, bool)
    return np.stack([np.asarray(detect_hand(rng, u, ones, ones, side, model, det)["keypoints"]) for u in uv])


@pytest.mark.parametrize("side", ["left", "right"])
def test_palm_pnp_is_exact_without_noise(mid_camera: KannalaBrandt, side: str) -> None:
    go, pose, J = _hands(side, 40, 1)
    # Include hands far off the optical axis (the 190° lens' rim).
    uv, ok = mid_camera.project(J)
    assert ok.all()
    kp = np.concatenate([uv, np.ones((40, 21, 1))], 2)
    rest = rest_hand(side)
    pp = palm_poses(mid_camera, kp, rest[PALM_JOINTS] - rest[0])
    assert pp.ok.all()
    np.testing.assert_allclose(pp.wrist[:, 0], J[:, 0], atol=1e-6)
    assert np.degrees(angle_between(pp.R[:, 0], so3_exp(go))).max() < 1e-4


def test_normal_equations_are_the_objective_gradient(mid_camera: KannalaBrandt) -> None:
    rng = np.random.default_rng(3)
    layer = builtin_hand_layer("left")
    sk = _Skeleton(layer)
    B = 3
    p = rng.normal(0, 0.5, (B, NP))
    p[:, 48:51] = [0.05, 0.15, 0.4]
    p[:, 51:] *= 0.5
    uv = rng.uniform(300, 500, (B, 21, 2))
    args = (uv, rng.uniform(0.2, 1, (B, 21)), np.full(B, 4.0), np.array([True, False, True]), np.full(B, 0.45),
            np.full(B, 0.02), FitParams(), rom_limits_rad(), np.radians(RELAXED_DEG))
    obj, _, H, g = _normal_equations(sk, mid_camera, p, *args, with_jacobian=True)
    num = np.zeros((B, NP))
    for k in range(NP):
        dp = np.zeros(NP)
        dp[k] = 1e-6
        num[:, k] = (_normal_equations(sk, mid_camera, p + dp, *args, with_jacobian=False)[0]
                     - _normal_equations(sk, mid_camera, p - dp, *args, with_jacobian=False)[0]) / 2e-6
    np.testing.assert_allclose(2 * g, num, rtol=1e-5, atol=1e-6)
    assert np.all(np.linalg.eigvalsh(H) > -1e-9)


def test_lifting_and_fit_recover_articulation(mid_camera: KannalaBrandt) -> None:
    side = "right"
    layer = builtin_hand_layer(side)
    go, pose, J = _hands(side, 30, 5)
    uv, _ = mid_camera.project(J)
    rest = rest_hand(side)
    lifted = []
    # Noise-free: exact in 2D, the rest is the monocular depth ambiguity the range of motion
    # and the relaxed prior cannot settle (a few hands); with the stand-in detector's noise
    # and outliers, within the 12 mm target.
    for kp, lim in ((np.concatenate([uv, np.ones((30, 21, 1))], 2), 5.0), (_noisy(mid_camera, uv, side, 9), 12.0)):
        pp = palm_poses(mid_camera, kp, rest[PALM_JOINTS] - rest[0])
        pose0, _ = lift_hand_pose(mid_camera, kp, pp.R, pp.wrist, rest, side, np.radians(RELAXED_DEG))
        res = fit_hands(layer, mid_camera, kp, pp.R, pp.wrist, params=FitParams(iterations=20), pose_init=pose0)
        pa = procrustes_errors(res.joints, J) * 1e3
        assert pa.mean() < lim, (pa.mean(), lim)
        lifted.append(pa)
    assert np.median(lifted[0]) < 3.5 and np.median(res.median_residual_px) < 3.0
    # A single relaxed start does markedly worse on the clean hands (the ambiguity lifting settles).
    kp = np.concatenate([uv, np.ones((30, 21, 1))], 2)
    pp = palm_poses(mid_camera, kp, rest[PALM_JOINTS] - rest[0])
    plain = fit_hands(layer, mid_camera, kp, pp.R, pp.wrist, params=FitParams(iterations=20))
    assert procrustes_errors(plain.joints, J).mean() * 1e3 > lifted[0].mean() + 1.0


def test_settled_hands_leave_the_batch_without_changing_the_fit(mid_camera: KannalaBrandt) -> None:
    side = "right"
    layer = builtin_hand_layer(side)
    _, _, J = _hands(side, 24, 7)
    uv, _ = mid_camera.project(J)
    kp = _noisy(mid_camera, uv, side, 3)
    rest = rest_hand(side)
    pp = palm_poses(mid_camera, kp, rest[PALM_JOINTS] - rest[0])
    pose0, _ = lift_hand_pose(mid_camera, kp, pp.R, pp.wrist, rest, side, np.radians(RELAXED_DEG))
    every = fit_hands(layer, mid_camera, kp, pp.R, pp.wrist, params=FitParams(settled_step=0.0), pose_init=pose0)
    settled = fit_hands(layer, mid_camera, kp, pp.R, pp.wrist, params=FitParams(), pose_init=pose0)
    # Each hand keeps its own rows through the shrinking batch: the same fit to a micrometre.
    assert np.abs(settled.joints - every.joints).max() < 1e-6
    assert np.allclose(settled.objective, every.objective, rtol=1e-6)
    # A coarse threshold stops early and visibly changes fits: the setting is used.
    coarse = fit_hands(layer, mid_camera, kp, pp.R, pp.wrist, params=FitParams(settled_step=0.05), pose_init=pose0)
    assert np.abs(coarse.joints - every.joints).max() > 1e-4


def test_wrist_range_fixes_depth_and_size(mid_camera: KannalaBrandt) -> None:
    side = "left"
    layer = builtin_hand_layer(side)
    go, pose, J = _hands(side, 20, 11)
    # A larger hand than the model's mean: from one view it looks nearer than it is.
    J = J[:, :1] + 1.12 * (J - J[:, :1])
    uv, _ = mid_camera.project(J)
    kp = np.concatenate([uv, np.ones((20, 21, 1))], 2)
    rest = rest_hand(side)
    pp = palm_poses(mid_camera, kp, rest[PALM_JOINTS] - rest[0])
    pose0, _ = lift_hand_pose(mid_camera, kp, pp.R, pp.wrist, rest, side, np.radians(RELAXED_DEG))
    rng_true = np.linalg.norm(J[:, 0], axis=1)
    free = fit_hands(layer, mid_camera, kp, pp.R, pp.wrist, params=FitParams(iterations=20), pose_init=pose0)
    held = fit_hands(layer, mid_camera, kp, pp.R, pp.wrist, rng_true, np.ones(20), FitParams(iterations=20),
                     pose_init=pose0)
    err_free = np.linalg.norm(free.joints[:, 0] - J[:, 0], axis=1)
    err_held = np.linalg.norm(held.joints[:, 0] - J[:, 0], axis=1)
    assert np.median(err_free) > 0.02          # ~12 % of 0.25-0.6 m
    assert np.median(err_held) < 0.005
    assert np.median(held.betas[:, 0]) > 0.5   # the size direction grew the hand (prior-shrunk)
    assert np.median(np.abs(free.betas[:, 0])) == 0.0   # no range: size stays the mean


def test_fit_with_the_official_layer(mid_camera: KannalaBrandt, mano_dir: Path) -> None:
    layer = load_mano_layer(mano_dir, "right")
    go, pose, J = _hands("right", 12, 2, layer=layer)
    uv, _ = mid_camera.project(J)
    kp = np.concatenate([uv, np.ones((12, 21, 1))], 2)
    rest = layer.rest_joints()[0].numpy()[OPENPOSE_FROM_MANO21]
    pp = palm_poses(mid_camera, kp, rest[PALM_JOINTS] - rest[0])
    pose0, _ = lift_hand_pose(mid_camera, kp, pp.R, pp.wrist, rest, "right", np.radians(RELAXED_DEG))
    res = fit_hands(layer, mid_camera, kp, pp.R, pp.wrist, params=FitParams(iterations=15), pose_init=pose0)
    # The joints returned are the mesh layer's own (tips from skinned vertices).
    np.testing.assert_allclose(res.joints, layer.joints_numpy(res.global_orient, res.hand_pose, res.betas, res.transl))
    assert procrustes_errors(res.joints, J).mean() * 1e3 < 4.0


def test_init_frames_uses_tracks_and_depth_csv(tmp_path: Path) -> None:
    calib = make_device(0, 800, 800, ("mid", "left", "right"), True).calibration
    model = calib.mid.model
    go, pose, J = _hands("right", 6, 4)
    uv, _ = model.project(J)
    kp = _noisy(model, uv, "right", 1)
    frames = []
    for i in range(6):
        h = HandDetection(np.r_[kp[i, :, :2].min(0), kp[i, :, :2].max(0)], 0.9, "right", kp[i], track=7,
                          owner="wearer")
        other = h.copy(owner="other", track=8)
        left_by = h.copy(handedness="left", track=9, owner="other")
        frames.append(FrameDetections(1000 * i, [other, h, left_by] if i != 3 else [other]))
    csv = tmp_path / "hands.csv"
    rows = ["timestamp,track,u,v,range_m,confidence,valid_fraction"]
    rows += [f"{1000 * i},7,{kp[i, 0, 0]:.2f},{kp[i, 0, 1]:.2f},{np.linalg.norm(J[i, 0]):.5f},0.9,0.8" for i in range(6)]
    csv.write_text("\n".join(rows) + "\n")
    out = init_frames(frames, WristRanges.read_csv(csv), calib, None, InitParams())
    r = out["right"]
    assert list(r.valid) == [True, True, True, False, True, True]
    assert not out["left"].valid.any()                       # the left hand is a bystander's
    assert list(r.track) == [7, 7, 7, -1, 7, 7] and (r.range_source[r.valid] == 2).all()
    ct = np.linalg.norm(r.joints[r.valid, 0] - J[r.valid, 0], axis=1)
    assert ct.max() < 0.01
    # The returned parameters reproduce the joints through the layer, in the MID frame.
    lay = builtin_hand_layer("right")
    v = r.valid
    np.testing.assert_allclose(lay.joints_numpy(r.global_orient[v], r.hand_pose[v], r.betas[v], r.transl[v]),
                               r.joints[v], atol=1e-9)
    assert np.isnan(r.joints[3]).all() and "not the official" in r.source
