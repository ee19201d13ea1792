"""A batched, differentiable MANO-style layer (torch): parameters -> 21 joints (DESIGN 4.5).

``HandLayer`` implements MANO's forward kinematics: joint ``k`` rotates by the axis-angle
``pose[k]`` about its rest position, expressed in the rest (canonical) frame as in MANO's
linear blend skinning; ``global_orient`` rotates about the wrist; ``transl`` is added last.
The source of the rest skeleton is pluggable; :func:`builtin_hand_layer` gives the built-in
MANO-compatible skeleton (joints only, see :mod:`megovista_core.mano.skeleton`).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from torch import Tensor, nn

from megovista_core.geometry.so3_torch import axis_angle_to_matrix
from megovista_core.mano.skeleton import (MANO_PARENTS, MANO21_FROM_OPENPOSE,
                                           OPENPOSE_FROM_MANO21, SHAPE_DIRS_RIGHT, TIP_PARENTS,
                                           rest_hand)

PARENTS21 = np.concatenate([MANO_PARENTS, TIP_PARENTS])
NUM_BETAS = 10
SOURCE_BUILTIN = "builtin-skeleton (MANO-compatible kinematic tree, joints only; not the official MANO model)"


@dataclass
class HandOutput:
    """Layer output.

    Attributes:
        joints: (B, 21, 3) metres, OpenPose/MediaPipe order (DESIGN 4.5).
        vertices: (B, V, 3) mesh vertices, or None for a joints-only model.
    """

    joints: Tensor
    vertices: Tensor | None = None


class HandLayer(nn.Module):
    """MANO forward kinematics on a joint skeleton.

    Args:
        side: ``"left"`` or ``"right"``.
        rest_joints_openpose: (21, 3) rest joints, metres, OpenPose order.
        shape_dirs_openpose: (10, 21, 3) joint displacement per unit beta.
        source: a human-readable statement of where the model comes from.
    """

    def __init__(self, side: str, rest_joints_openpose: np.ndarray,
                 shape_dirs_openpose: np.ndarray, source: str) -> None:
        super().__init__()
        if side not in ("left", "right"):
            raise ValueError(f"side must be 'left' or 'right', got {side!r}")
        self.side = side
        self.source = source
        rest21 = np.asarray(rest_joints_openpose, dtype=np.float64)[MANO21_FROM_OPENPOSE]
        dirs21 = np.asarray(shape_dirs_openpose, dtype=np.float64)[:, MANO21_FROM_OPENPOSE]
        self.register_buffer("rest21", torch.tensor(rest21))
        self.register_buffer("shape_dirs21", torch.tensor(dirs21))

    @property
    def is_official(self) -> bool:
        """True only for the official MANO model (with a mesh)."""
        return False

    def rest_joints(self, betas: Tensor | None = None) -> Tensor:
        """(B, 21, 3) rest joints in MANO21 order (16 joints + 5 tips) for the betas."""
        dtype = self.rest21.dtype
        if betas is None:
            return self.rest21[None]
        betas = betas.to(dtype)
        if betas.dim() == 1:
            betas = betas[None]
        return self.rest21[None] + torch.einsum("bk,kjc->bjc", betas, self.shape_dirs21)

    def forward(self, global_orient: Tensor, hand_pose: Tensor, betas: Tensor | None = None,
                transl: Tensor | None = None) -> HandOutput:
        """Pose the hand.

        Args:
            global_orient: (B, 3) axis-angle of the wrist, radians (canonical -> output frame).
            hand_pose: (B, 45) axis-angle of the 15 finger joints in MANO order.
            betas: (B, 10) or (10,) shape, or None for the mean shape.
            transl: (B, 3) translation, metres, or None.

        Returns:
            HandOutput with joints (B, 21, 3) in OpenPose order.
        """
        B = global_orient.shape[0]
        dtype = global_orient.dtype
        J = self.rest_joints(betas).to(dtype)
        if J.shape[0] == 1 and B > 1:
            J = J.expand(B, -1, -1)
        pose = torch.cat([global_orient.reshape(B, 1, 3), hand_pose.reshape(B, 15, 3)], 1)
        R = axis_angle_to_matrix(pose)  # (B, 16, 3, 3)
        G_R: list[Tensor] = [R[:, 0]]
        G_t: list[Tensor] = [J[:, 0]]
        for k in range(1, 16):
            p = int(PARENTS21[k])
            G_t.append(G_t[p] + (G_R[p] @ (J[:, k] - J[:, p])[..., None])[..., 0])
            G_R.append(G_R[p] @ R[:, k])
        for k in range(16, 21):
            p = int(PARENTS21[k])
            G_t.append(G_t[p] + (G_R[p] @ (J[:, k] - J[:, p])[..., None])[..., 0])
        joints21 = torch.stack(G_t, 1)
        if transl is not None:
            joints21 = joints21 + transl.reshape(B, 1, 3).to(dtype)
        return HandOutput(joints21[:, _openpose_index(joints21.device)])

    def joints_numpy(self, global_orient: np.ndarray, hand_pose: np.ndarray,
                     betas: np.ndarray | None = None, transl: np.ndarray | None = None) -> np.ndarray:
        """Float64 numpy convenience: same arguments as :meth:`forward`, returns (B, 21, 3)."""
        with torch.no_grad():
            out = self.to(torch.float64)(
                torch.as_tensor(np.atleast_2d(global_orient), dtype=torch.float64),
                torch.as_tensor(np.atleast_2d(hand_pose), dtype=torch.float64),
                None if betas is None else torch.as_tensor(betas, dtype=torch.float64),
                None if transl is None else torch.as_tensor(np.atleast_2d(transl), dtype=torch.float64))
        return out.joints.numpy()


_IDX_CACHE: dict[str, Tensor] = {}


def _openpose_index(device: torch.device) -> Tensor:
    """Gather index taking MANO21 order to OpenPose order, as a tensor on ``device`` (cached)."""
    key = str(device)
    if key not in _IDX_CACHE:
        _IDX_CACHE[key] = torch.as_tensor(OPENPOSE_FROM_MANO21, device=device)
    return _IDX_CACHE[key]


def builtin_hand_layer(side: str) -> HandLayer:
    """The built-in MANO-compatible skeleton for one side (joints only, not official MANO)."""
    dirs = SHAPE_DIRS_RIGHT.copy()
    if side == "left":
        dirs = dirs * np.array([-1.0, 1.0, 1.0])
    return HandLayer(side, rest_hand(side), dirs, SOURCE_BUILTIN)


def hand_layer(side: str, mano_dir: str | Path | None = None, **mano_options: object) -> HandLayer:
    """The house's hand model for one side: official MANO when a folder is given, else built-in.

    Args:
        side: ``left`` or ``right``.
        mano_dir: a folder with ``MANO_RIGHT.pkl`` / ``MANO_LEFT.pkl`` (the user's), or None
            for the built-in MANO-compatible skeleton (joints only, *not* official MANO).
        **mano_options: passed to :func:`megovista_core.mano.official.load_mano_layer`
            (``num_pca_comps``, ``flat_hand_mean``, ``fix_left_shapedirs``).

    Returns:
        A :class:`HandLayer` (a :class:`~megovista_core.mano.official.ManoLayer` with
        vertices for official MANO). ``layer.source`` states which model it is.
    """
    if mano_dir is None:
        return builtin_hand_layer(side)
    from megovista_core.mano.official import load_mano_layer

    return load_mano_layer(mano_dir, side, **mano_options)  # type: ignore[arg-type]


__all__ = ["HandLayer", "HandOutput", "MANO21_FROM_OPENPOSE", "NUM_BETAS", "SOURCE_BUILTIN",
           "builtin_hand_layer", "hand_layer"]
