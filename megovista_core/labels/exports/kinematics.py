"""Joint orientations from MANO parameters, and the joint names other tools use.

MANO's forward kinematics (:mod:`megovista_core.mano.layer`) rotates joint ``k`` by
``G_R[k] = G_R[parent(k)] · exp(pose[k])`` with ``G_R[wrist] = exp(global_orient)``; the world
bone from ``k`` to a child ``c`` is ``G_R[k] · (J_c − J_k)`` on the rest skeleton. ``G_R[k]`` is
therefore the rotation ``world_from_joint`` of joint ``k``'s frame (the MANO canonical hand frame
carried along the chain) — independent of the rest skeleton, so it is the same for the
built-in skeleton and the official MANO model. A fingertip has no rotation of its own in MANO;
it takes its parent's (the DIP / thumb IP joint's).
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from megovista_core.geometry.so3 import so3_exp
from megovista_core.mano.skeleton import (MANO_PARENTS, OPENPOSE_FROM_MANO21, OPENPOSE_PARENTS,
                                           TIP_PARENTS)

#: DESIGN 4.5 joint names (OpenPose/MediaPipe order).
JOINT_NAMES = ("wrist", "thumb_cmc", "thumb_mcp", "thumb_ip", "thumb_tip",
               "index_mcp", "index_pip", "index_dip", "index_tip",
               "middle_mcp", "middle_pip", "middle_dip", "middle_tip",
               "ring_mcp", "ring_pip", "ring_dip", "ring_tip",
               "little_mcp", "little_pip", "little_dip", "little_tip")

#: The same joints by their ARKit / EgoDex names (prefixed ``left`` / ``right``). ARKit's
#: ``*Metacarpal`` joints, the forearm and the arm have no counterpart among the 21.
EGODEX_JOINT_NAMES = ("Hand", "ThumbKnuckle", "ThumbIntermediateBase", "ThumbIntermediateTip",
                      "ThumbTip",
                      "IndexFingerKnuckle", "IndexFingerIntermediateBase",
                      "IndexFingerIntermediateTip", "IndexFingerTip",
                      "MiddleFingerKnuckle", "MiddleFingerIntermediateBase",
                      "MiddleFingerIntermediateTip", "MiddleFingerTip",
                      "RingFingerKnuckle", "RingFingerIntermediateBase",
                      "RingFingerIntermediateTip", "RingFingerTip",
                      "LittleFingerKnuckle", "LittleFingerIntermediateBase",
                      "LittleFingerIntermediateTip", "LittleFingerTip")

#: Bones (parent, child) in OpenPose order, for skeleton drawings.
BONES = tuple((int(p), j) for j, p in enumerate(OPENPOSE_PARENTS) if p >= 0)


def egodex_name(side: str, joint: int) -> str:
    """``leftHand``, ``rightIndexFingerTip``, … for joint ``joint`` (DESIGN 4.5 index)."""
    return f"{side}{EGODEX_JOINT_NAMES[joint]}"


def joint_rotations(global_orient: NDArray[np.float64], hand_pose: NDArray[np.float64]
                    ) -> NDArray[np.float64]:
    """``world_from_joint`` rotations of the 21 joints.

    Args:
        global_orient: (T, 3) axis-angle of the wrist, radians (world frame, DESIGN 4.4).
        hand_pose: (T, 45) axis-angle of MANO's 15 finger joints, MANO order.

    Returns:
        (T, 21, 3, 3) rotations in OpenPose order (DESIGN 4.5); tips take their parent's.
    """
    go = np.asarray(global_orient, np.float64).reshape(-1, 3)
    hp = np.asarray(hand_pose, np.float64).reshape(len(go), 15, 3)
    local = so3_exp(np.concatenate([go[:, None], hp], axis=1))  # (T, 16, 3, 3)
    G = np.empty((len(go), 21, 3, 3))
    G[:, 0] = local[:, 0]
    for k in range(1, 16):
        G[:, k] = G[:, int(MANO_PARENTS[k])] @ local[:, k]
    for i, p in enumerate(TIP_PARENTS):
        G[:, 16 + i] = G[:, int(p)]
    return G[:, OPENPOSE_FROM_MANO21]
