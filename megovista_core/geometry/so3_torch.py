"""Rotations in torch, differentiable: the exp map (Rodrigues), the log map of rotations
away from pi, the relative rotation vector; torch counterparts of :mod:`megovista_core.geometry.so3`.

Batch-agnostic over leading dimensions, safe to differentiate at the identity. Angles are radians.
"""

from __future__ import annotations

import torch
from torch import Tensor


def axis_angle_to_matrix(aa: Tensor) -> Tensor:
    """Rodrigues' formula, differentiable everywhere (Taylor series near zero).

    Args:
        aa: (..., 3) axis-angle vectors, radians.

    Returns:
        (..., 3, 3) rotation matrices.
    """
    theta2 = (aa * aa).sum(-1, keepdim=True)[..., None]  # (...,1,1)
    small = theta2 < 1e-12
    theta2_s = torch.where(small, torch.ones_like(theta2), theta2)
    theta = torch.sqrt(theta2_s)
    a = torch.where(small, 1 - theta2 / 6, torch.sin(theta) / theta)
    b = torch.where(small, 0.5 - theta2 / 24, (1 - torch.cos(theta)) / theta2_s)
    x, y, z = aa[..., 0], aa[..., 1], aa[..., 2]
    zero = torch.zeros_like(x)
    K = torch.stack([zero, -z, y, z, zero, -x, -y, x, zero], -1).reshape(aa.shape[:-1] + (3, 3))
    eye = torch.eye(3, dtype=aa.dtype, device=aa.device).expand(K.shape)
    return eye + a * K + b * (K @ K)


def vee_log(R: Tensor) -> Tensor:
    """Rotation vector of rotations away from π (consecutive frames, small corrections).

    Args:
        R: (..., 3, 3) rotations with angle < π.

    Returns:
        (..., 3) axis-angle, radians; smooth through the identity.
    """
    v = 0.5 * torch.stack([R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0],
                           R[..., 1, 0] - R[..., 0, 1]], -1)  # sin θ · axis
    c = 0.5 * (R[..., 0, 0] + R[..., 1, 1] + R[..., 2, 2] - 1.0)
    s2 = (v * v).sum(-1)
    small = s2 < 1e-10
    s = torch.sqrt(torch.where(small, torch.ones_like(s2), s2))
    theta = torch.atan2(s, c)
    factor = torch.where(small, 1.0 + s2 / 6.0, theta / s)
    return v * factor[..., None]


def relative_rotvec(orient_a: Tensor, orient_b: Tensor) -> Tensor:
    """``log(R_aᵀ R_b)`` of two axis-angle orientations (the body-frame step a -> b).

    Args:
        orient_a, orient_b: (..., 3) axis-angle, radians.

    Returns:
        (..., 3) radians.
    """
    Ra = axis_angle_to_matrix(orient_a)
    Rb = axis_angle_to_matrix(orient_b)
    return vee_log(Ra.transpose(-1, -2) @ Rb)


__all__ = ["axis_angle_to_matrix", "relative_rotvec", "vee_log"]
