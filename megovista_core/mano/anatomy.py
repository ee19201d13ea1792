"""Anatomical joint axes and ranges of motion, and conversion to MANO axis-angle.

The conversions exist once in numpy (:func:`anatomical_to_pose`, :func:`pose_to_anatomical`)
and once in torch for the optimiser's differentiable barrier
(:func:`pose_to_anatomical_torch`, on :func:`joint_axes_torch`); both projections take the
same arguments, a hand pose and the joint axes (or the side whose axes to use).

For each of MANO's 15 finger joints we define, in the rest (canonical) frame of the
built-in skeleton, a flexion axis, an abduction axis and a twist axis (the bone). Positive
flexion curls the bone towards the palm. Ranges of motion are adult active ranges (degrees)
from the hand-surgery literature, rounded; they drive the simulator's articulation and the
optimiser's range-of-motion barrier.
"""

from __future__ import annotations

import numpy as np
import torch
from torch import Tensor

from megovista_core.geometry.so3 import so3_exp, so3_log
from megovista_core.mano.skeleton import MANO21_FROM_OPENPOSE, MANO_PARENTS, rest_hand

# MANO joint -> its child in MANO21 order (to get the bone direction).
_CHILD21 = {1: 2, 2: 3, 3: 17, 4: 5, 5: 6, 6: 18, 7: 8, 8: 9, 9: 20, 10: 11, 11: 12, 12: 19,
            13: 14, 14: 15, 15: 16}
THUMB_JOINTS = (13, 14, 15)
# The thumb curls across the palm: the direction its flexion bends towards, canonical frame.
THUMB_NORMAL = np.array([0.0, -0.55, -0.85])

# (flexion, abduction, twist) limits in degrees per MANO joint 1..15: (min, max) each.
_FINGER_MCP = ((-20.0, 90.0), (-20.0, 20.0), (-10.0, 10.0))
_FINGER_PIP = ((0.0, 110.0), (-5.0, 5.0), (-8.0, 8.0))
_FINGER_DIP = ((-5.0, 80.0), (-5.0, 5.0), (-8.0, 8.0))
_THUMB_CMC = ((-20.0, 50.0), (-15.0, 45.0), (-20.0, 30.0))
_THUMB_MCP = ((-10.0, 60.0), (-10.0, 10.0), (-10.0, 10.0))
_THUMB_IP = ((-15.0, 80.0), (-5.0, 5.0), (-8.0, 8.0))
ROM_DEG = np.array([
    _FINGER_MCP, _FINGER_PIP, _FINGER_DIP,   # index 1-3
    _FINGER_MCP, _FINGER_PIP, _FINGER_DIP,   # middle 4-6
    _FINGER_MCP, _FINGER_PIP, _FINGER_DIP,   # pinky 7-9
    _FINGER_MCP, _FINGER_PIP, _FINGER_DIP,   # ring 10-12
    _THUMB_CMC, _THUMB_MCP, _THUMB_IP,       # thumb 13-15
])  # (15, 3, 2)


def joint_axes(side: str) -> np.ndarray:
    """Anatomical axes of the 15 finger joints in the canonical frame.

    Args:
        side: ``"left"`` or ``"right"``.

    Returns:
        (15, 3, 3): for each joint the rows (flexion axis, abduction axis, twist axis).
    """
    rest21 = rest_hand(side)[MANO21_FROM_OPENPOSE]
    palm_normal = np.array([0.0, 0.0, -1.0])  # towards the palm side, both sides
    axes = np.zeros((15, 3, 3))
    for k in range(1, 16):
        d = rest21[_CHILD21[k]] - rest21[k]
        d /= np.linalg.norm(d)
        n = THUMB_NORMAL if k in THUMB_JOINTS else palm_normal
        n = n - d * (n @ d)
        n /= np.linalg.norm(n)
        flex = np.cross(d, n)
        axes[k - 1] = np.stack([flex, n, d])
    return axes


def anatomical_to_pose(angles: np.ndarray, side: str) -> np.ndarray:
    """MANO ``hand_pose`` from anatomical angles.

    Args:
        angles: (..., 15, 3) radians (flexion, abduction, twist) per joint in MANO order.
        side: ``"left"`` or ``"right"``.

    Returns:
        (..., 45) axis-angle hand pose, R = exp(flex·a_f) exp(abd·a_a) exp(twist·a_t).
    """
    axes = joint_axes(side)
    a = np.asarray(angles, dtype=np.float64)
    R = (so3_exp(a[..., 0:1] * axes[:, 0]) @ so3_exp(a[..., 1:2] * axes[:, 1])
         @ so3_exp(a[..., 2:3] * axes[:, 2]))
    return so3_log(R).reshape(a.shape[:-2] + (45,))


def joint_axes_torch(side: str, dtype: torch.dtype = torch.float64) -> Tensor:
    """:func:`joint_axes` as a tensor: (15, 3, 3) rows (flexion, abduction, twist) per joint."""
    return torch.as_tensor(joint_axes(side), dtype=dtype)


def pose_to_anatomical(hand_pose: np.ndarray, axes: str | np.ndarray) -> np.ndarray:
    """Approximate inverse of :func:`anatomical_to_pose`: the log-map projected on the axes.

    Exact for single-axis rotations; a first-order decomposition otherwise.

    Args:
        hand_pose: (..., 45) axis-angle, MANO order.
        axes: the side (``"left"`` / ``"right"``) or its (15, 3, 3) :func:`joint_axes`.

    Returns:
        (..., 15, 3) radians (flexion, abduction, twist).
    """
    ax = joint_axes(axes) if isinstance(axes, str) else np.asarray(axes, dtype=np.float64)
    aa = np.asarray(hand_pose, dtype=np.float64).reshape(hand_pose.shape[:-1] + (15, 3))
    return np.einsum("kji,...ki->...kj", ax, aa)


def pose_to_anatomical_torch(hand_pose: Tensor, axes: str | Tensor) -> Tensor:
    """:func:`pose_to_anatomical` in torch (differentiable), same arguments.

    Args:
        hand_pose: (..., 45) axis-angle, MANO order.
        axes: the side, or (15, 3, 3) :func:`joint_axes_torch` (or (..., 15, 3, 3) per element).

    Returns:
        (..., 15, 3) radians (flexion, abduction, twist).
    """
    if isinstance(axes, str):
        axes = joint_axes_torch(axes, hand_pose.dtype)
    aa = hand_pose.reshape(hand_pose.shape[:-1] + (15, 3))
    return torch.einsum("...kji,...ki->...kj", axes.to(aa.dtype), aa)


def rom_limits_rad() -> np.ndarray:
    """(15, 3, 2) ranges of motion, radians, (min, max) of (flexion, abduction, twist)."""
    return np.radians(ROM_DEG)


__all__ = ["ROM_DEG", "THUMB_JOINTS", "THUMB_NORMAL", "anatomical_to_pose", "joint_axes", "joint_axes_torch",
           "pose_to_anatomical", "pose_to_anatomical_torch", "rom_limits_rad", "MANO_PARENTS"]
