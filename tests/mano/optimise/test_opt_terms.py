"""Every loss term: its value on constructed inputs, and its gradient (float64 gradcheck)."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from torch.autograd import gradcheck

from megovista_core.geometry.so3 import so3_exp, so3_log
from megovista_core.geometry.so3_torch import axis_angle_to_matrix, relative_rotvec, vee_log
from megovista_core.mano.anatomy import anatomical_to_pose, rom_limits_rad
from megovista_core.mano.anatomy import joint_axes_torch as anatomy_axes
from megovista_core.mano.anatomy import pose_to_anatomical as pose_to_anat_np
from megovista_core.mano.anatomy import pose_to_anatomical_torch as pose_to_anatomical
from megovista_core.mano.layer import builtin_hand_layer
from megovista_core.mano.optimise import terms
from megovista_core.mano.optimise.torch_geometry import bend_angles, huber_scale
from megovista_core.mano.skeleton import rest_hand

D = torch.float64


def t(a: object) -> torch.Tensor:
    return torch.as_tensor(np.asarray(a, dtype=np.float64), dtype=D)


def rot(aa: np.ndarray) -> torch.Tensor:
    return t(so3_exp(np.asarray(aa, dtype=np.float64)))


CAM = t([150.0, 151.0, 160.0, 158.0, 0.03, -0.008, 0.002, -0.0003])


# ------------------------------------------------------------------------ helpers
def test_vee_log_matches_numpy_log_and_is_smooth_at_identity(rng: np.random.Generator) -> None:
    w = rng.normal(0, 0.8, (50, 3))
    R = t(so3_exp(w))
    assert np.allclose(vee_log(R).numpy(), so3_log(so3_exp(w)), atol=1e-10)
    x = torch.zeros(1, 3, dtype=D, requires_grad=True)
    vee_log(axis_angle_to_matrix(x)).sum().backward()
    assert np.allclose(x.grad.numpy(), 1.0)
    assert gradcheck(lambda v: vee_log(axis_angle_to_matrix(v)), (t(rng.normal(0, 0.5, (4, 3))).requires_grad_(),))


def test_relative_rotvec_is_the_body_frame_step() -> None:
    a = np.array([0.3, -0.2, 0.5])
    step = np.array([0.02, 0.05, -0.01])
    b = so3_log(so3_exp(a) @ so3_exp(step))
    assert np.allclose(relative_rotvec(t(a), t(b)).numpy(), step, atol=1e-12)


def test_anatomical_angles_match_numpy(rng: np.random.Generator) -> None:
    for side in ("left", "right"):
        pose = rng.normal(0, 0.3, (6, 45))
        got = pose_to_anatomical(t(pose), anatomy_axes(side)).numpy()
        assert np.allclose(got, pose_to_anat_np(pose, side), atol=1e-12)


def test_huber_scale_gives_huber_cost() -> None:
    n = t([0.0, 0.5, 1.0, 2.0, 10.0])
    s = huber_scale(n, 1.0)
    cost = (n * s) ** 2
    want = torch.where(n <= 1.0, n ** 2, 2 * n - 1.0)
    assert torch.allclose(cost, want, atol=1e-12)


# ------------------------------------------------------------------------ data terms
def _points_in_front(rng: np.random.Generator, n: int) -> np.ndarray:
    return np.stack([rng.uniform(-0.2, 0.2, n), rng.uniform(-0.2, 0.2, n), rng.uniform(0.3, 0.6, n)], 1)


def test_reprojection_value_zero_offset_and_huber(rng: np.random.Generator) -> None:
    from megovista_core.camera.kannala_brandt_torch import project
    N = 3
    J = t(_points_in_front(rng, N * 21).reshape(N, 21, 3))
    R = torch.eye(3, dtype=D).expand(N, 3, 3)
    tt = torch.zeros(N, 3, dtype=D)
    uv = project(CAM, J)
    w = torch.ones(N, 21, dtype=D)
    box = t([100.0, 100.0, 100.0])
    r0 = terms.reprojection_residuals(J, R, tt, CAM, uv, w, box, 0.02, 3.0)
    assert float(terms.cost(r0)) < 1e-20
    # A (3, 4) px offset on one joint: normalised 5/100/0.02 = 2.5 (< 3: quadratic).
    kp = uv.clone()
    kp[0, 5] += t([3.0, 4.0])
    r = terms.reprojection_residuals(J, R, tt, CAM, kp, w, box, 0.02, 3.0)
    assert np.isclose(float(terms.cost(r)), 2.5 ** 2, rtol=1e-9)
    # Beyond the threshold the cost grows linearly: (30, 40) px -> 25 sigma -> 2·3·25 − 9.
    kp[0, 5] = uv[0, 5] + t([30.0, 40.0])
    r = terms.reprojection_residuals(J, R, tt, CAM, kp, w, box, 0.02, 3.0)
    assert np.isclose(float(terms.cost(r)), 2 * 3 * 25 - 9, rtol=1e-9)
    # A zero weight drops the keypoint; weights scale the cost.
    w2 = w.clone()
    w2[0, 5] = 0.0
    assert float(terms.cost(terms.reprojection_residuals(J, R, tt, CAM, kp, w2, box, 0.02, 3.0))) < 1e-20
    # Box normalisation: the same pixel error on a box twice as large costs a quarter.
    kp[0, 5] = uv[0, 5] + t([3.0, 4.0])
    r2 = terms.reprojection_residuals(J, R, tt, CAM, kp, w, 2 * box, 0.02, 3.0)
    assert np.isclose(float(terms.cost(r2)), 2.5 ** 2 / 4, rtol=1e-9)


def test_reprojection_gradcheck(rng: np.random.Generator) -> None:
    N = 2
    J = t(_points_in_front(rng, N * 21).reshape(N, 21, 3)).requires_grad_()
    Rw = rot(rng.normal(0, 0.2, (N, 3)))
    tw = t(rng.normal(0, 0.05, (N, 3)))
    kp = t(rng.uniform(100, 220, (N, 21, 2)))
    w = t(rng.uniform(0.2, 1.0, (N, 21)))
    box = t([80.0, 120.0])
    cam = CAM.clone().requires_grad_()
    assert gradcheck(lambda j, c: terms.cost(terms.reprojection_residuals(j, Rw, tw, c, kp, w, box, 0.02, 3.0)),
                     (J, cam))


def test_depth_value_and_gradcheck(rng: np.random.Generator) -> None:
    p = t([[0.0, 0.0, 0.4], [0.1, 0.2, 0.2]])
    R = torch.eye(3, dtype=D).expand(2, 3, 3)
    tt = torch.zeros(2, 3, dtype=D)
    rng_true = torch.linalg.norm(p, dim=1)
    w = t([1.0, 1.0])
    r = terms.depth_residuals(p, R, tt, rng_true + t([0.006, 0.0]), w, 0.006, 2.5)
    assert np.isclose(float(terms.cost(r)), 1.0, rtol=1e-9)
    r = terms.depth_residuals(p, R, tt, rng_true + t([0.06, 0.0]), w, 0.006, 2.5)  # 10 σ, Huber
    assert np.isclose(float(terms.cost(r)), 2 * 2.5 * 10 - 2.5 ** 2, rtol=1e-9)
    pp = t(rng.normal(0, 0.2, (4, 3)) + [0, 0, 0.5]).requires_grad_()
    Rr, tr = rot(rng.normal(0, 0.3, (4, 3))), t(rng.normal(0, 0.1, (4, 3)))
    m = t(rng.uniform(0.3, 0.6, 4))
    assert gradcheck(lambda x: terms.cost(terms.depth_residuals(x, Rr, tr, m, w.repeat(2), 0.006, 2.5)), (pp,))


def test_pose_value_and_gradcheck(rng: np.random.Generator) -> None:
    init = t(rng.normal(0, 0.3, (3, 45)))
    pose = init.clone()
    pose[1, 7] += 0.5
    w = t([1.0, 2.0, 0.0])
    assert np.isclose(float(terms.cost(terms.pose_residuals(pose, init, w, 0.25))), 2 * (0.5 / 0.25) ** 2)
    x = t(rng.normal(0, 0.3, (3, 45))).requires_grad_()
    assert gradcheck(lambda v: terms.cost(terms.pose_residuals(v, init, w, 0.25)), (x,))


# ------------------------------------------------------------------------ temporal terms
def test_smooth_zero_for_constant_velocity_and_acceleration_value(rng: np.random.Generator) -> None:
    dt = 1 / 60
    p0 = t(rng.normal(0, 0.1, (5, 3)))
    v = t(rng.normal(0, 0.5, (5, 3)))
    w = np.array([0.3, -0.2, 1.0])  # rad/s, constant about a fixed body axis
    o0 = rng.normal(0, 0.5, 3)
    R = [rot(so3_log(so3_exp(o0) @ so3_exp(w * dt * k)))[None].expand(5, 3, 3) for k in range(3)]
    r = terms.smooth_residuals(p0, p0 + v * dt, p0 + 2 * v * dt, R[0], R[1], R[2], dt, 1.5, 10.0)
    assert float(terms.cost(r)) < 1e-18
    a = t([0.0, 0.0, 3.0])  # m/s²
    p2 = p0 + 2 * v * dt + a * dt * dt
    r = terms.smooth_residuals(p0, p0 + v * dt, p2, R[0], R[1], R[2], dt, 1.5, 10.0)
    assert np.allclose(r[:, :3].numpy(), (a / 1.5).numpy(), atol=1e-9)


def test_smooth_gradcheck(rng: np.random.Generator) -> None:
    ps = [t(rng.normal(0, 0.1, (3, 3))).requires_grad_() for _ in range(3)]
    os_ = [t(rng.normal(0, 0.5, (3, 3))).requires_grad_() for _ in range(3)]

    def f(p0, p1, p2, o0, o1, o2):
        R = [axis_angle_to_matrix(o) for o in (o0, o1, o2)]
        return terms.cost(terms.smooth_residuals(p0, p1, p2, *R, 1 / 60, 1.5, 10.0))
    assert gradcheck(f, (*ps, *os_))


def test_root_velocity_huber_value_and_gradcheck(rng: np.random.Generator) -> None:
    dt = 0.02
    p0 = t([[0.0, 0.0, 0.0], [0.0, 0.0, 0.0]])
    p1 = t([[0.01, 0.0, 0.0], [0.1, 0.0, 0.0]])  # 0.5 m/s and 5 m/s
    r = terms.root_velocity_residuals(p0, p1, dt, 1.0, 1.0)
    assert np.isclose(float(terms.cost(r[:1])), 0.25)
    assert np.isclose(float(terms.cost(r[1:])), 2 * 5.0 - 1.0)  # linear beyond the threshold
    a, b = t(rng.normal(0, 0.05, (4, 3))).requires_grad_(), t(rng.normal(0, 0.05, (4, 3))).requires_grad_()
    assert gradcheck(lambda x, y: terms.cost(terms.root_velocity_residuals(x, y, dt, 1.0, 1.0)), (a, b))


def test_root_angular_value_and_gradcheck(rng: np.random.Generator) -> None:
    dt = 1 / 60
    o0 = rng.normal(0, 0.5, 3)
    step = np.array([0.0, 0.05, 0.0])  # 3 rad/s
    Ra, Rb = rot(o0)[None], rot(so3_log(so3_exp(o0) @ so3_exp(step)))[None]
    r = terms.root_angular_residuals(Ra, Rb, dt, 6.0, 1.0)
    assert np.isclose(float(terms.cost(r)), (3.0 / 6.0) ** 2, rtol=1e-9)
    a, b = t(rng.normal(0, 0.5, (3, 3))).requires_grad_(), t(rng.normal(0, 0.5, (3, 3))).requires_grad_()
    assert gradcheck(lambda x, y: terms.cost(terms.root_angular_residuals(
        axis_angle_to_matrix(x), axis_angle_to_matrix(y), dt, 6.0, 1.0)), (a, b))


def test_finger_velocity_value_and_gradcheck(rng: np.random.Generator) -> None:
    a = t(rng.normal(0, 0.3, (2, 45)))
    b = a.clone()
    b[0, 3] += 0.03
    r = terms.finger_velocity_residuals(a, b, 0.02, 1.5)
    assert np.isclose(float(terms.cost(r)), (0.03 / 0.02 / 1.5) ** 2)
    x, y = a.clone().requires_grad_(), t(rng.normal(0, 0.3, (2, 45))).requires_grad_()
    assert gradcheck(lambda u, v: terms.cost(terms.finger_velocity_residuals(u, v, 0.02, 1.5)), (x, y))


# ------------------------------------------------------------------------ anatomical barriers
def test_rom_zero_inside_and_relu_squared_outside(rng: np.random.Generator) -> None:
    lim = t(rom_limits_rad())
    lo, hi = lim[..., 0], lim[..., 1]
    inside = 0.5 * (lo + hi) + 0.4 * (hi - lo) * t(rng.uniform(-1, 1, (4, 15, 3)))
    assert float(terms.cost(terms.rom_residuals(inside, lo, hi, 0.02))) == 0.0
    out = inside.clone()
    out[0, 4, 0] = hi[4, 0] + 0.1  # PIP flexed 0.1 rad past its limit
    out[1, 2, 1] = lo[2, 1] - 0.05
    assert np.isclose(float(terms.cost(terms.rom_residuals(out, lo, hi, 0.02))),
                      (0.1 / 0.02) ** 2 + (0.05 / 0.02) ** 2, rtol=1e-9)
    # Through the pose: a pose built from out-of-range anatomical angles is penalised.
    ang = np.zeros((1, 15, 3))
    ang[0, 1, 0] = np.radians(130.0)  # PIP flexion beyond 110°
    pose = t(anatomical_to_pose(ang, "right")).requires_grad_()
    axes = anatomy_axes("right")
    c = terms.cost(terms.rom_residuals(pose_to_anatomical(pose, axes), lo, hi, 0.02))
    assert np.isclose(float(c.detach()), (np.radians(20.0) / 0.02) ** 2, rtol=1e-6)
    # gradcheck where some angles are outside (C¹ barrier).
    p = t(rng.normal(0, 0.8, (3, 45))).requires_grad_()
    assert gradcheck(lambda v: terms.cost(terms.rom_residuals(pose_to_anatomical(v, axes), lo, hi, 0.02)), (p,))


def _bend_limits() -> tuple[torch.Tensor, ...]:
    from megovista_core.mano.optimise.torch_geometry import BEND_KIND
    mcp = torch.tensor([k == "mcp" for k in BEND_KIND])
    r = lambda a, b: torch.where(mcp, t(np.radians(a)), t(np.radians(b)))
    return r(-30, -15), r(100, 115), r(-35, -25), r(35, 25)


@pytest.mark.parametrize("side", ["left", "right"])
def test_bend_angles_read_the_flexion_of_a_posed_hand(side: str) -> None:
    layer = builtin_hand_layer(side)
    ang = np.zeros((1, 15, 3))
    ang[0, 1, 0] = np.radians(40.0)   # index PIP (MANO joint 2)
    ang[0, 3, 0] = np.radians(60.0)   # middle MCP (MANO joint 4)
    ang[0, 14, 0] = np.radians(30.0)  # thumb IP
    pose = anatomical_to_pose(ang, side)
    go = np.array([0.4, -1.1, 0.7])
    J = t(layer.joints_numpy(go, pose, None, np.array([0.1, 0.2, 0.4])))
    flex, lat = bend_angles(J, side)
    f = np.degrees(flex.numpy()[0])
    assert abs(f[1] - 40.0) < 1.0      # index PIP
    assert abs(f[3] - 60.0) < 3.0      # middle MCP (rest metacarpal is not exactly aligned)
    assert abs(f[13] - 30.0) < 1.0     # thumb IP
    # The metacarpal-based flexion axis is a few degrees off the anatomical one at the index.
    assert np.abs(np.degrees(lat.numpy()[0, [1, 2, 4, 5, 13]])).max() < 3.0
    # The flat rest hand has no excess; a hyperextended PIP (−40°) does.
    lims = _bend_limits()
    rest = t(rest_hand(side))[None]
    assert float(terms.cost(terms.bend_residuals(rest, side, *lims, 0.02))) == 0.0
    ang2 = np.zeros((1, 15, 3))
    ang2[0, 1, 0] = np.radians(-40.0)
    J2 = t(layer.joints_numpy(go, anatomical_to_pose(ang2, side)))
    c = float(terms.cost(terms.bend_residuals(J2, side, *lims, 0.02)))
    assert np.isclose(c, (np.radians(25.0) / 0.02) ** 2, rtol=0.05)


def test_bend_gradcheck(rng: np.random.Generator) -> None:
    J = t(rest_hand("right")[None] + rng.normal(0, 0.01, (2, 21, 3))).requires_grad_()
    lims = _bend_limits()
    assert gradcheck(lambda j: terms.cost(terms.bend_residuals(j, "right", *lims, 0.05)), (J,))


def test_omega_zero_within_bounds_and_value_beyond(rng: np.random.Generator) -> None:
    dt = 1 / 60
    a = t(rng.normal(0, 0.3, (2, 15, 3)))
    b = a + 0.1 * dt  # 0.1 rad/s everywhere
    Ra = rot(rng.normal(0, 0.5, (2, 3)))
    r = terms.omega_residuals(a, b, Ra, Ra, dt, 25.0, 20.0, 0.5)
    assert float(terms.cost(r)) == 0.0
    b2 = a.clone()
    b2[0, 3, 0] += 30.0 * dt  # 30 rad/s: 5 rad/s over the bound
    Rb = Ra @ rot(np.array([[0.0, 0.0, 22.0 * dt], [0.0, 0.0, 0.0]]))  # root 22 rad/s: 2 over
    r = terms.omega_residuals(a, b2, Ra, Rb, dt, 25.0, 20.0, 0.5)
    assert np.isclose(float(terms.cost(r)), (5 / 0.5) ** 2 + (2 / 0.5) ** 2, rtol=1e-6)
    x = t(rng.normal(0, 0.3, (2, 15, 3))).requires_grad_()
    y = (x.detach() + t(rng.normal(0, 0.8, (2, 15, 3)))).requires_grad_()
    oa = t(rng.normal(0, 0.3, (2, 3))).requires_grad_()
    ob = (oa.detach() + t(rng.normal(0, 0.5, (2, 3)))).requires_grad_()
    assert gradcheck(lambda u, v, p, q: terms.cost(terms.omega_residuals(
        u, v, axis_angle_to_matrix(p), axis_angle_to_matrix(q), dt, 25.0, 20.0, 0.5)), (x, y, oa, ob))


def test_shape_value_and_gradcheck(rng: np.random.Generator) -> None:
    b0 = t(rng.normal(0, 1, (2, 10)))
    assert np.isclose(float(terms.cost(terms.shape_residuals(b0 + 0.5, b0, 0.5))), 20.0)
    x = t(rng.normal(0, 1, (2, 10))).requires_grad_()
    assert gradcheck(lambda v: terms.cost(terms.shape_residuals(v, b0, 0.7)), (x,))
