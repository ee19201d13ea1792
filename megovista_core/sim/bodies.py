"""Render geometry of people: hands, forearms, arms and torsos as capsules and ellipsoids.

A hand is one ellipsoid palm plus a capsule per phalanx and metacarpal; the forearm is a
capsule from the wrist to the elbow. Each group carries its albedo and a frame in which the
skin's fine texture is fixed, so the same skin point looks the same from every camera.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from megovista_core.geometry.so3 import so3_exp
from megovista_core.sim.people import HandState, Person

Array = NDArray[np.float64]

# Phalanx capsules (OpenPose joint pairs) and radii (m), for an average adult hand.
_BONES = [(1, 2, 0.0115), (2, 3, 0.0105), (3, 4, 0.0095),
          (5, 6, 0.0095), (6, 7, 0.0085), (7, 8, 0.0075),
          (9, 10, 0.0098), (10, 11, 0.0088), (11, 12, 0.0078),
          (13, 14, 0.0092), (14, 15, 0.0082), (15, 16, 0.0072),
          (17, 18, 0.0082), (18, 19, 0.0074), (19, 20, 0.0066),
          (0, 1, 0.014), (0, 5, 0.011), (0, 17, 0.011), (5, 17, 0.010)]

HAND_GROUP_IDS = {"wearer": {"left": 1, "right": 2}}


def hand_group_id(person: str, side: str) -> int:
    """Id-buffer value of a hand: 1 wearer-left, 2 wearer-right, 3 + 2k + (right) bystanders."""
    if person == "wearer":
        return 1 if side == "left" else 2
    k = int(person.removeprefix("bystander"))
    return 3 + 2 * k + (side == "right")


@dataclass
class Group:
    """Primitives culled together.

    Attributes:
        gid: id-buffer value (hands: :func:`hand_group_id`; bodies: 100 + k).
        center, radius: bounding sphere.
        cap_a, cap_b: (K, 3); cap_r: (K,); cap_albedo: (K, 3) BGR 0–1.
        ell_c: (E, 3); ell_R: (E, 3, 3); ell_s: (E, 3); ell_albedo: (E, 3).
        frame_R, frame_o: skin-texture frame (world_from_local).
        texture_scale: wavelength multiplier of the skin/cloth texture.
    """

    gid: int
    center: Array
    radius: float
    cap_a: Array
    cap_b: Array
    cap_r: Array
    cap_albedo: Array
    ell_c: Array
    ell_R: Array
    ell_s: Array
    ell_albedo: Array
    frame_R: Array
    frame_o: Array
    texture_scale: float = 1.0


def _bounding(points: Array, radii: Array) -> tuple[Array, float]:
    c = 0.5 * (points.min(0) + points.max(0))
    r = float(np.max(np.linalg.norm(points - c, axis=1) + radii))
    return c, r


def hand_group(gid: int, joints: Array, go: Array, elbow: Array | None, skin: Array,
               sleeve: Array | None = None) -> Group:
    """Geometry of one hand (and its forearm) at one instant.

    Args:
        gid: id-buffer value.
        joints: (21, 3) world, OpenPose order.
        go: (3,) global orientation (axis-angle, world_from_canonical).
        elbow: (3,) elbow position or None (no forearm).
        skin: (3,) albedo.
        sleeve: (3,) albedo of the sleeve over the upper forearm, or None.
    """
    a = np.array([joints[i] for i, _, _ in _BONES])
    b = np.array([joints[j] for _, j, _ in _BONES])
    r = np.array([rad for _, _, rad in _BONES])
    alb = np.tile(skin, (len(_BONES), 1))
    if elbow is not None:
        wrist = joints[0]
        fdir = elbow - wrist
        flen = np.linalg.norm(fdir)
        fdir = fdir / max(flen, 1e-9)
        mid = wrist + fdir * 0.5 * flen
        a = np.vstack([a, wrist + fdir * 0.01, mid])
        b = np.vstack([b, mid, elbow])
        r = np.concatenate([r, [0.025, 0.032]])
        alb = np.vstack([alb, skin, skin if sleeve is None else sleeve])
    R = so3_exp(go)
    # Palm: an ellipsoid spanning the wrist and the four finger MCPs.
    mcp = joints[[5, 9, 13, 17]]
    center = 0.5 * (joints[0] + mcp.mean(0))
    ax = mcp.mean(0) - joints[0]
    length = np.linalg.norm(ax)
    ax /= max(length, 1e-9)
    across = joints[5] - joints[17]
    across -= ax * (across @ ax)
    width = np.linalg.norm(across)
    across /= max(width, 1e-9)
    normal = np.cross(ax, across)
    ell_R = np.stack([ax, across, normal], 1)[None]
    ell_s = np.array([[0.5 * length * 1.05, 0.5 * width + 0.012, 0.016]])
    pts = np.vstack([a, b, center[None]])
    c, rad = _bounding(pts, np.concatenate([r, r, [0.05]]))
    return Group(gid, c, rad, a, b, r, alb, center[None], ell_R, ell_s, skin[None], R, joints[0])


def body_group(gid: int, person: Person, t: float, hands: dict[str, HandState], index: int) -> Group:
    """Torso, head (bystanders only), upper arms and thighs of a person at one instant."""
    R, p = person.body_pose(np.array([t]))
    R, p = R[0], p[0]
    cloth = person.cloth_bgr
    caps_a, caps_b, caps_r, alb = [], [], [], []

    def cap(a, b, rad, color):
        caps_a.append(a)
        caps_b.append(b)
        caps_r.append(rad)
        alb.append(color)

    local = lambda v: R @ np.asarray(v, float) + p  # noqa: E731
    cap(local([-0.07, 0, -0.12]), local([-0.06, 0, -0.5]), 0.15, cloth)          # chest / belly
    for s in (-1, 1):
        cap(local([-0.06, 0.1 * s, -0.52]), local([0.38, 0.11 * s, -0.56]), 0.075, cloth * 0.8)  # thighs
    for side, h in hands.items():
        cap(h.shoulder[index], h.elbow[index], 0.045, cloth)                      # upper arms
    if person.head_motion is None:                                                # a bystander's head
        cap(local([0.0, 0, 0.06]), local([0.02, 0, 0.16]), 0.095, person.skin_bgr)
        cap(local([-0.02, 0, 0.02]), local([-0.02, 0, 0.1]), 0.055, person.skin_bgr)  # neck
    a = np.array(caps_a)
    b = np.array(caps_b)
    r = np.array(caps_r)
    c, rad = _bounding(np.vstack([a, b]), np.concatenate([r, r]))
    empty3 = np.zeros((0, 3))
    return Group(gid, c, rad, a, b, r, np.array(alb), empty3, np.zeros((0, 3, 3)), empty3, empty3,
                 R, p, texture_scale=3.0)


def people_groups(people: list[Person], t: float, states: dict[str, dict[str, HandState]],
                  index: int) -> list[Group]:
    """All render groups of all people at sample ``index`` of precomputed hand states."""
    groups = []
    for k, person in enumerate(people):
        hs = states[person.name]
        for side, h in hs.items():
            groups.append(hand_group(hand_group_id(person.name, side), h.joints[index],
                                     h.global_orient[index], h.elbow[index], person.skin_bgr,
                                     person.cloth_bgr if person.name != "wearer" else None))
        groups.append(body_group(100 + k, person, t, hs, index))
    return groups
