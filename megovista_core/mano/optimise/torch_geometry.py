"""Differentiable helpers of the objective (torch): the output-space angles of the finger
joints and robust residual scaling (rotations: :mod:`megovista_core.geometry.so3_torch`;
anatomical angles: :mod:`megovista_core.mano.anatomy`).

Everything here is batch-agnostic over leading dimensions and safe to differentiate at the
points the optimiser visits (zero rotations, straight fingers, zero residuals).
"""

from __future__ import annotations

import numpy as np
import torch
from torch import Tensor

from megovista_core.mano.anatomy import THUMB_NORMAL

# Output-space finger chains in OpenPose order (DESIGN 4.5): (wrist, MCP, PIP, DIP, tip).
FINGER_CHAINS = np.array([[0, 5, 6, 7, 8], [0, 9, 10, 11, 12], [0, 13, 14, 15, 16],
                          [0, 17, 18, 19, 20]])
THUMB_CHAIN = np.array([0, 1, 2, 3, 4])
# The thumb curls across the palm: its flexion direction in the canonical hand frame
# (as :func:`megovista_core.mano.anatomy.joint_axes`), unit length.
THUMB_NORMAL_CANONICAL = THUMB_NORMAL / np.linalg.norm(THUMB_NORMAL)


def _unit(v: Tensor, eps: float = 1e-12) -> Tensor:
    return v / torch.sqrt((v * v).sum(-1, keepdim=True) + eps)


def palm_frame(joints: Tensor, side: str) -> Tensor:
    """The hand's canonical axes in the output frame, from its output joints.

    Args:
        joints: (..., 21, 3) output joints, OpenPose order.
        side: ``left`` or ``right``.

    Returns:
        (..., 3, 3) columns: x along the middle metacarpal (against it for the left hand, whose
        fingers point along canonical −x), z = −(palm normal) (the back of the hand, canonical
        +z), y = z × x; close to ``R_global`` for a flat hand.
    """
    w = joints[..., 0, :]
    x = _unit(joints[..., 9, :] - w)
    n = torch.cross(joints[..., 5, :] - w, joints[..., 17, :] - w, dim=-1)
    if side == "left":  # the mirrored hand: fingers along canonical -x
        n = -n
        x = -x
    z = -n
    z = _unit(z - x * (z * x).sum(-1, keepdim=True))
    y = torch.cross(z, x, dim=-1)
    return torch.stack([x, y, z], -1)


def bend_angles(joints: Tensor, side: str) -> tuple[Tensor, Tensor]:
    """Flexion and sideways angles at the finger joints, measured between output bones.

    A finger's flexion axis is taken at its MCP as ``f = unit(b̂_meta × palm)`` (the metacarpal
    crossed with the direction towards the palm; across the palm for the thumb) and, at the
    distal joints, as that axis made perpendicular to the proximal bone (MCP flexion keeps it,
    abduction turns it within the palm plane). With ``e1 = b̂_in`` and ``e2 = f × e1`` (towards
    the palm), flexion is ``atan2(b_out·e2, b_out·e1)`` — positive curls towards the palm,
    negative is hyperextension — and the sideways angle ``atan2(b_out·f, |b_out ⊥ f|)``.

    Args:
        joints: (..., 21, 3) output joints, OpenPose order.
        side: ``left`` or ``right``.

    Returns:
        (flexion, lateral): (..., 14) radians each: per finger index, middle, ring, little
        the (MCP, PIP, DIP) joints, then the thumb's MCP and IP (its CMC is left to the
        parameter-space barrier); :data:`BEND_KIND` gives the kind of each entry.
    """
    F = palm_frame(joints, side)  # (..., 3, 3)
    palm_dir = -F[..., :, 2]  # towards the palm
    thumb_dir = F @ torch.as_tensor(THUMB_NORMAL_CANONICAL, dtype=joints.dtype)
    # The four fingers at once: chains (..., 4, 5, 3), flexion axes from the metacarpals.
    fingers = joints[..., torch.as_tensor(FINGER_CHAINS), :]
    f_flex, f_lat = _chain_angles(fingers, palm_dir[..., None, :], 0, (0, 1, 2))  # (..., 4, 3)
    thumb = joints[..., torch.as_tensor(THUMB_CHAIN), :]
    t_flex, t_lat = _chain_angles(thumb, thumb_dir, 1, (1, 2))  # (..., 2)
    flex = torch.cat([f_flex.flatten(-2), t_flex], -1)
    lat = torch.cat([f_lat.flatten(-2), t_lat], -1)
    return flex, lat


# Kind of each entry of :func:`bend_angles`: "mcp" (a finger MCP), "hinge" (PIP, DIP, thumb
# MCP and IP).
BEND_KIND = ["mcp", "hinge", "hinge"] * 4 + ["hinge", "hinge"]


def _chain_angles(p: Tensor, towards: Tensor, first: int,
                  joints_at: tuple[int, ...]) -> tuple[Tensor, Tensor]:
    """Angles between bones k and k+1 of chains ``p`` (..., 5, 3) for k in ``joints_at``; the
    flexion axis comes from bone ``first`` crossed with ``towards`` (..., 3).

    Returns:
        (flexion, lateral): (..., len(joints_at)) radians.
    """
    bones = p[..., 1:, :] - p[..., :-1, :]  # (..., 4, 3)
    f0 = _unit(torch.cross(_unit(bones[..., first, :]), towards.expand_as(bones[..., first, :]),
                           dim=-1))
    k = list(joints_at)
    e1 = _unit(bones[..., k, :])  # (..., K, 3)
    f = _unit(f0[..., None, :] - e1 * (f0[..., None, :] * e1).sum(-1, keepdim=True))
    e2 = torch.cross(f, e1, dim=-1)
    b = bones[..., [i + 1 for i in k], :]
    x = (b * e1).sum(-1)
    y = (b * e2).sum(-1)
    z = (b * f).sum(-1)
    return torch.atan2(y, x), torch.atan2(z, torch.sqrt(x * x + y * y + 1e-18))


def huber_scale(norm: Tensor, delta: float) -> Tensor:
    """Factor turning a residual of size ``norm`` into a Huber residual.

    ``r · huber_scale(‖r‖, δ)`` has squared norm ``ρ(‖r‖)``: ``‖r‖²`` up to δ and
    ``2δ‖r‖ − δ²`` beyond (C¹), so sums of squares of scaled residuals are Huber costs.

    Args:
        norm: (...) non-negative residual norms.
        delta: the threshold (> 0).

    Returns:
        (...) factors in (0, 1].
    """
    n = torch.clamp(norm, min=delta)
    return torch.where(norm <= delta, torch.ones_like(norm), torch.sqrt(2.0 * delta * n - delta * delta) / n)


def safe_norm(v: Tensor, eps: float = 1e-24) -> Tensor:
    """Euclidean norm over the last axis, with a finite gradient at zero."""
    return torch.sqrt((v * v).sum(-1) + eps)
