"""MANO's kinematic tree, joint orders, and the built-in MANO-compatible skeleton.

The built-in skeleton is *not* the official MANO model: it has MANO's kinematic tree and
parameter layout (16 joints, ``global_orient`` 3 + ``hand_pose`` 45 axis-angle, ``betas``
10, ``transl`` 3) and produces the 21 joints only, no mesh. Its rest pose is a realistic
adult right hand (hand length 186 mm, the flat rest hand of DESIGN 5), fingers along +x,
thumb towards +y, palm facing −z; the left hand is its mirror in x. Its 10 shape
directions vary bone lengths (size, finger/palm proportions, palm width, per-finger length).
"""

from __future__ import annotations

import numpy as np

# MANO joint order (16): wrist, index1-3, middle1-3, pinky1-3, ring1-3, thumb1-3.
MANO_PARENTS = np.array([-1, 0, 1, 2, 0, 4, 5, 0, 7, 8, 0, 10, 11, 0, 13, 14])
MANO_JOINT_NAMES = ["wrist", "index1", "index2", "index3", "middle1", "middle2", "middle3",
                    "pinky1", "pinky2", "pinky3", "ring1", "ring2", "ring3",
                    "thumb1", "thumb2", "thumb3"]
# Fingertips appended after the 16 MANO joints (smplx order): thumb, index, middle, ring, pinky,
# with the official MANO fingertip vertex ids.
TIP_PARENTS = np.array([15, 3, 6, 12, 9])
TIP_VERTEX_IDS = np.array([745, 317, 444, 556, 673])

# Gather indices: openpose = mano21[OPENPOSE_FROM_MANO21]; mano21 = openpose[MANO21_FROM_OPENPOSE]
# (MANO21 = the 16 MANO joints followed by the 5 tips; OpenPose order is DESIGN 4.5).
OPENPOSE_FROM_MANO21 = np.array([0, 13, 14, 15, 16, 1, 2, 3, 17, 4, 5, 6, 18, 10, 11, 12, 19,
                                 7, 8, 9, 20])
MANO21_FROM_OPENPOSE = np.argsort(OPENPOSE_FROM_MANO21)

# Parent of every joint in OpenPose order (-1 for the wrist).
OPENPOSE_PARENTS = np.array([-1, 0, 1, 2, 3, 0, 5, 6, 7, 0, 9, 10, 11, 0, 13, 14, 15,
                             0, 17, 18, 19])
FINGERS = {"thumb": [1, 2, 3, 4], "index": [5, 6, 7, 8], "middle": [9, 10, 11, 12],
           "ring": [13, 14, 15, 16], "little": [17, 18, 19, 20]}
TIPS_OPENPOSE = np.array([4, 8, 12, 16, 20])

# The flat rest hand (right), OpenPose order, millimetres (DESIGN 5).
REST_HAND_RIGHT_MM = np.array([
    (0, 0, 0), (22, 18, -10), (54.2, 50.2, -16.9), (76.5, 72.5, -21.7), (95.4, 91.4, -25.7),
    (86, 24, 2), (125.7, 28.9, 2), (149.5, 31.8, 2), (170.4, 34.4, 2),
    (90, 4, 3), (135, 4, 3), (163, 4, 3), (186, 4, 3),
    (84, -14, 1), (125.7, -19.1, 1), (152.5, -22.4, 1), (174.3, -25.1, 1),
    (74, -31, -2), (105.9, -39.5, -2), (124.2, -44.5, -2), (142.6, -49.4, -2)],
    dtype=np.float64)


def rest_hand(side: str) -> np.ndarray:
    """The flat rest hand in metres, OpenPose order, (21, 3); the left is mirrored in x."""
    j = REST_HAND_RIGHT_MM / 1000.0
    if side == "left":
        j = j * np.array([-1.0, 1.0, 1.0])
    elif side != "right":
        raise ValueError(f"side must be 'left' or 'right', got {side!r}")
    return j


def _shape_directions_openpose(rest: np.ndarray) -> np.ndarray:
    """(10, 21, 3) joint displacements per unit beta for the built-in skeleton (right hand).

    Each direction is the derivative of a bone-length change, so it moves every joint
    downstream of the changed bones. Magnitudes: one unit ≈ one standard deviation of adult
    hand proportions (size ±6 %, other proportions ±3–5 %).
    """
    bones = rest - rest[np.maximum(OPENPOSE_PARENTS, 0)]
    bones[0] = 0.0
    dirs = np.zeros((10, 21, 3))

    def accumulate(bone_scale: np.ndarray) -> np.ndarray:
        # bone_scale: (21, 3) per-bone displacement; accumulate down the tree.
        out = np.zeros((21, 3))
        for j in range(1, 21):
            out[j] = out[OPENPOSE_PARENTS[j]] + bone_scale[j]
        return out

    finger_bones = np.zeros(21, dtype=bool)
    metacarpal = np.zeros(21, dtype=bool)
    for name, ids in FINGERS.items():
        if name == "thumb":
            finger_bones[ids[1:]] = True
            metacarpal[ids[0]] = True
        else:
            finger_bones[ids[1:]] = True
            metacarpal[ids[0]] = True
    dirs[0] = accumulate(0.06 * bones)                                   # overall size
    dirs[1] = accumulate(0.04 * bones * finger_bones[:, None]
                         - 0.03 * bones * metacarpal[:, None])           # finger vs palm length
    width = np.zeros((21, 3))
    width[metacarpal, 1] = 0.05 * bones[metacarpal, 1]                   # palm width (y spread)
    dirs[2] = accumulate(width)
    for k, name in enumerate(["thumb", "index", "middle", "ring", "little"]):
        sel = np.zeros(21, dtype=bool)
        sel[FINGERS[name][1:]] = True
        dirs[3 + k] = accumulate(0.04 * bones * sel[:, None])            # per-finger length
    spread = np.zeros((21, 3))
    spread[finger_bones, 1] = 0.03 * np.abs(bones[finger_bones, 0]) * np.sign(rest[finger_bones, 1])
    dirs[8] = accumulate(spread)                                         # finger splay at rest
    thick = np.zeros((21, 3))
    thick[metacarpal, 2] = -0.004 * np.linalg.norm(bones[metacarpal], axis=1) / 0.09
    dirs[9] = accumulate(thick)                                          # palm arch
    return dirs


SHAPE_DIRS_RIGHT = _shape_directions_openpose(REST_HAND_RIGHT_MM / 1000.0)
