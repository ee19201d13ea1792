"""The loss terms of the full-sequence hand objective, each a pure function of tensors.

Every function returns *residuals* ``r`` whose sum of squares is the term's cost,
``L = Σ r²`` (:func:`cost`); robust terms return Huber-scaled residuals
(:func:`~megovista_core.mano.optimise.torch_geometry.huber_scale`) and barriers return
``relu`` of the excess, so their costs are the C¹ ``relu²`` penalties of the paper. Residuals,
not costs, are returned so that the same functions drive L-BFGS (on ``Σ r²``) and
Gauss–Newton (on the Jacobian of ``r``). Per-observation weights enter as ``sqrt(w)``.

Shapes: N slots (one hand at one frame), P consecutive pairs, Q consecutive triplets.
Units: metres, radians, seconds, pixels.
"""

from __future__ import annotations

import torch
from torch import Tensor

from megovista_core.camera.kannala_brandt_torch import project
from megovista_core.geometry.so3_torch import vee_log
from megovista_core.mano.optimise.torch_geometry import bend_angles, huber_scale, safe_norm


def cost(residuals: Tensor) -> Tensor:
    """A term's cost: the sum of squares of its residuals (a scalar)."""
    return (residuals * residuals).sum()


def to_camera(points_world: Tensor, cam_R: Tensor, cam_t: Tensor) -> Tensor:
    """Points in the MID camera frame.

    Args:
        points_world: (N, J, 3) or (N, 3) metres.
        cam_R: (N, 3, 3) ``mid_from_world`` rotations. cam_t: (N, 3) translations.

    Returns:
        Same shape as ``points_world``.
    """
    if points_world.dim() == 2:
        return (cam_R @ points_world[..., None])[..., 0] + cam_t
    return points_world @ cam_R.transpose(-1, -2) + cam_t[:, None, :]


def reprojection_residuals(joints_world: Tensor, cam_R: Tensor, cam_t: Tensor, cam_params: Tensor,
                           keypoints: Tensor, weights: Tensor, box_scale: Tensor, sigma: float,
                           huber: float) -> Tensor:
    """L_reproj: 2D keypoint residuals through the KB model, normalised by the box size.

    The pixel error of every joint is divided by ``sqrt(box area)`` (so a distant hand keeps a
    meaningful contribution) and by ``sigma``, Huber-robustified on its 2D norm at ``huber``.

    Args:
        joints_world: (N, 21, 3) world joints, metres.
        cam_R, cam_t: (N, 3, 3), (N, 3) ``mid_from_world``.
        cam_params: (8,) MID ``[fx, fy, cx, cy, k1..k4]``.
        keypoints: (N, 21, 2) observed pixels.
        weights: (N, 21) per-keypoint weights (confidence × selection; 0 drops a keypoint).
        box_scale: (N,) ``sqrt(box area)``, pixels.
        sigma: expected normalised error. huber: Huber threshold in units of ``sigma``.

    Returns:
        (N, 21, 2) residuals.
    """
    uv = project(cam_params, to_camera(joints_world, cam_R, cam_t))
    e = (uv - keypoints) / (box_scale[:, None, None] * sigma)
    s = huber_scale(safe_norm(e), huber)
    return e * (s * torch.sqrt(weights))[..., None]


def depth_residuals(wrist_world: Tensor, cam_R: Tensor, cam_t: Tensor, range_m: Tensor,
                    weights: Tensor, sigma: float, huber: float) -> Tensor:
    """L_sdepth: the wrist's range from the MID camera centre against the depth stage's.

    Args:
        wrist_world: (N, 3) world wrists, metres.
        cam_R, cam_t: ``mid_from_world``.
        range_m: (N,) measured ranges (any finite value where the weight is 0).
        weights: (N,) weights (0 drops a measurement).
        sigma: expected error, metres. huber: Huber threshold in units of ``sigma``.

    Returns:
        (N,) residuals.
    """
    rng = safe_norm(to_camera(wrist_world, cam_R, cam_t))
    e = (rng - range_m) / sigma
    return e * huber_scale(e.abs(), huber) * torch.sqrt(weights)


def pose_residuals(hand_pose: Tensor, pose_init: Tensor, weights: Tensor, sigma: float) -> Tensor:
    """L_pose: finger pose anchored to the per-frame regressor.

    Args:
        hand_pose: (N, 45) axis-angle. pose_init: (N, 45). weights: (N,).
        sigma: expected deviation, radians.

    Returns:
        (N, 45) residuals.
    """
    return (hand_pose - pose_init) / sigma * torch.sqrt(weights)[:, None]


def smooth_residuals(p_prev: Tensor, p: Tensor, p_next: Tensor, R_prev: Tensor, R: Tensor,
                     R_next: Tensor, dt: float, sigma_acc: float, sigma_angacc: float) -> Tensor:
    """L_smooth: second-order smoothness of the root (wrist position and orientation).

    Args:
        p_prev, p, p_next: (Q, 3) wrist positions at t−1, t, t+1, metres.
        R_prev, R, R_next: (Q, 3, 3) root rotations at the same frames.
        dt: frame period, seconds.
        sigma_acc: m/s². sigma_angacc: rad/s².

    Returns:
        (Q, 6): linear acceleration, then the change of the body-frame angular step.
    """
    acc = (p_next - 2.0 * p + p_prev) / (dt * dt * sigma_acc)
    w1 = vee_log(R_prev.transpose(-1, -2) @ R)
    w2 = vee_log(R.transpose(-1, -2) @ R_next)
    angacc = (w2 - w1) / (dt * dt * sigma_angacc)
    return torch.cat([acc, angacc], -1)


def root_velocity_residuals(p_a: Tensor, p_b: Tensor, dt: float, sigma: float,
                            huber: float) -> Tensor:
    """L_wrootvel: Huber on the wrist's velocity (suppresses drift, tolerates a fast reach).

    Args:
        p_a, p_b: (P, 3) wrist positions at t, t+1, metres.
        dt: seconds. sigma: m/s. huber: threshold in units of ``sigma``.

    Returns:
        (P, 3) residuals.
    """
    v = (p_b - p_a) / (dt * sigma)
    return v * huber_scale(safe_norm(v), huber)[:, None]


def root_angular_residuals(R_a: Tensor, R_b: Tensor, dt: float, sigma: float,
                           huber: float) -> Tensor:
    """L_wrootang: Huber on the root's angular velocity.

    Args:
        R_a, R_b: (P, 3, 3) root rotations at t, t+1.
        dt: seconds. sigma: rad/s. huber: threshold in units of ``sigma``.

    Returns:
        (P, 3) residuals.
    """
    w = vee_log(R_a.transpose(-1, -2) @ R_b) / (dt * sigma)
    return w * huber_scale(safe_norm(w), huber)[:, None]


def finger_velocity_residuals(pose_a: Tensor, pose_b: Tensor, dt: float, sigma: float) -> Tensor:
    """L_fingervel: finger articulation velocity (single-frame articulation jitter).

    Args:
        pose_a, pose_b: (P, 45) axis-angle at t, t+1. dt: seconds. sigma: rad/s.

    Returns:
        (P, 45) residuals.
    """
    return (pose_b - pose_a) / (dt * sigma)


def _barrier(x: Tensor, lo: Tensor, hi: Tensor, softness: float) -> Tensor:
    """relu excess beyond [lo, hi], over the softness (its square is a C¹ relu² barrier)."""
    return (torch.relu(lo - x) + torch.relu(x - hi)) / softness


def rom_residuals(angles: Tensor, lo: Tensor, hi: Tensor, softness: float) -> Tensor:
    """L_rom: per-joint range of motion on the anatomical angles (parameter space).

    Args:
        angles: (N, 15, 3) anatomical angles of ``hand_pose``
            (:func:`~megovista_core.mano.anatomy.pose_to_anatomical_torch`).
        lo, hi: (15, 3) limits, radians.
        softness: radians.

    Returns:
        (N, 15, 3) residuals (0 inside the range).
    """
    return _barrier(angles, lo, hi, softness)


def bend_residuals(joints: Tensor, side: str, flex_lo: Tensor, flex_hi: Tensor, lat_lo: Tensor,
                   lat_hi: Tensor, softness: float) -> Tensor:
    """L_bend: bending limits in output space (angles between the output bones).

    Args:
        joints: (N, 21, 3) joints of one side, any frame (the angles are frame-invariant).
        side: ``left`` or ``right``.
        flex_lo, flex_hi, lat_lo, lat_hi: (14,) limits of
            :func:`~megovista_core.mano.optimise.torch_geometry.bend_angles`, radians.
        softness: radians.

    Returns:
        (N, 14, 2) residuals (flexion, sideways).
    """
    flex, lat = bend_angles(joints, side)
    return torch.stack([_barrier(flex, flex_lo, flex_hi, softness),
                        _barrier(lat, lat_lo, lat_hi, softness)], -1)


def omega_residuals(angles_a: Tensor, angles_b: Tensor, R_a: Tensor, R_b: Tensor, dt: float,
                    finger_max: float, root_max: float, softness: float) -> Tensor:
    """L_omega: angular-velocity bounds of the finger joints and the root.

    Finger joints: each anatomical angle's rate; the root: the norm of its angular velocity.

    Args:
        angles_a, angles_b: (P, 15, 3) anatomical angles at t, t+1.
        R_a, R_b: (P, 3, 3) root rotations at t, t+1.
        dt: seconds. finger_max, root_max: bounds, rad/s. softness: rad/s.

    Returns:
        (P, 46) residuals (45 finger rates, then the root), 0 within the bounds.
    """
    rate = (angles_b - angles_a).flatten(1) / dt
    fingers = torch.relu(rate.abs() - finger_max) / softness
    w = safe_norm(vee_log(R_a.transpose(-1, -2) @ R_b)) / dt
    root = torch.relu(w - root_max) / softness
    return torch.cat([fingers, root[:, None]], -1)


def shape_residuals(betas: Tensor, betas_init: Tensor, sigma: float) -> Tensor:
    """Shape prior: ``betas`` near the initialisation's.

    Args:
        betas: (H, 10). betas_init: (H, 10). sigma: per-beta deviation.

    Returns:
        (H, 10) residuals.
    """
    return (betas - betas_init) / sigma
