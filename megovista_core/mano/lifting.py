"""Lift 2D finger keypoints to a hand pose, resolving each bone's depth ambiguity.

Given the palm's pose (palm PnP), every finger's base joint is known in 3D. Walking down the
finger, the next joint lies on its keypoint's ray *and* at the bone's length from the
current joint: a ray–sphere intersection with two solutions, towards or away from the
camera. The three bones of a finger give eight combinations; each is turned into joint
rotations (the minimal rotation taking the rest bone onto the lifted one, so no twist) and
scored by the range-of-motion barrier and the relaxed-hand prior of the fit — all eight
match the keypoints equally where the rays meet their spheres. The best combination per
finger starts the articulated fit (:mod:`megovista_core.mano.fit`), which a single relaxed
start cannot do reliably: a finger curled into a fist and the same finger stretched towards
the camera can project alike, with a range-of-motion wall between them.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from megovista_core.camera.kannala_brandt import KannalaBrandt
from megovista_core.geometry.so3 import so3_log
from megovista_core.mano.anatomy import joint_axes, rom_limits_rad
from megovista_core.mano.skeleton import FINGERS, OPENPOSE_FROM_MANO21

Array = NDArray[np.float64]
CHAINS = [FINGERS[n] for n in ("thumb", "index", "middle", "ring", "little")]


def _align(a: Array, b: Array) -> Array:
    """(..., 3, 3) minimal rotations taking unit vectors a to unit vectors b (..., 3)."""
    v = np.cross(a, b)
    c = np.sum(a * b, -1)
    s = np.linalg.norm(v, axis=-1)
    axis = v / np.maximum(s, 1e-12)[..., None]
    ang = np.arctan2(s, c)
    # Antiparallel: any perpendicular axis.
    anti = (s < 1e-9) & (c < 0)
    if np.any(anti):
        perp = np.cross(a[anti], np.array([1.0, 0.0, 0.0]))
        bad = np.linalg.norm(perp, axis=-1) < 1e-6
        perp[bad] = np.cross(a[anti][bad], np.array([0.0, 1.0, 0.0]))
        axis[anti] = perp / np.linalg.norm(perp, axis=-1, keepdims=True)
    w = axis * ang[..., None]
    from megovista_core.geometry.so3 import so3_exp

    return so3_exp(w)


def lift_hand_pose(model: KannalaBrandt, keypoints: Array, R: Array, wrist: Array, rest_op: Array,
                   side: str, relaxed: Array, w_rom: float = 50.0, w_prior: float = 0.02,
                   prior_sigma_deg: float = 35.0) -> tuple[Array, Array]:
    """Lift every finger for each hand and palm candidate.

    Args:
        model: the camera.
        keypoints: (N, 21, 3) ``u, v, conf`` pixels.
        R: (N, K, 3, 3) ``cam_from_hand`` of the palm candidates.
        wrist: (N, K, 3) wrist positions, metres.
        rest_op: (21, 3) rest joints of the hand model, OpenPose order, metres.
        side: ``left`` / ``right`` (anatomical axes).
        relaxed: (15, 3) relaxed anatomical angles, radians (the prior's centre).
        w_rom, w_prior, prior_sigma_deg: the fit's weights (same objective).

    Returns:
        (hand_pose (N, K, 45) axis-angle, cost (N, K) summed angle cost of the chosen combinations).
    """
    kp = np.asarray(keypoints, dtype=np.float64)
    N, K = R.shape[:2]
    rays, ok = model.unproject(kp[:, :, :2])                                      # (N, 21, 3)
    rays = np.where(ok[..., None], rays, np.array([0.0, 0.0, 1.0]))
    axes = joint_axes(side)
    lim = rom_limits_rad()
    ps = 1.0 / np.radians(prior_sigma_deg)
    pose = np.zeros((N, K, 16, 3))
    total = np.zeros((N, K))
    combos = np.array([[(c >> i) & 1 for i in range(3)] for c in range(8)])        # (8, 3)
    Rb = np.broadcast_to(R[:, :, None], (N, K, 8, 3, 3))
    wb = np.broadcast_to(wrist[:, :, None], (N, K, 8, 3))
    for chain in CHAINS:
        a0 = chain[0]
        p = wb + np.einsum("nkcij,j->nkci", Rb, rest_op[a0] - rest_op[0])           # (N, K, 8, 3)
        G = Rb.copy()
        aas = []
        cost = np.zeros((N, K, 8))
        for i in range(3):
            a, b = chain[i], chain[i + 1]
            bone = rest_op[b] - rest_op[a]
            L = float(np.linalg.norm(bone))
            r0 = bone / L
            d = rays[:, None, None, b]                                            # (N, 1, 1, 3)
            dc = np.sum(d * p, -1)
            disc = dc**2 - np.sum(p * p, -1) + L * L
            root = np.sqrt(np.maximum(disc, 0.0))
            sgn = np.where(combos[None, None, :, i] == 1, 1.0, -1.0)
            s = np.maximum(dc + sgn * root, 1e-3)
            q = s[..., None] * d
            u = q - p
            u = u / np.maximum(np.linalg.norm(u, axis=-1, keepdims=True), 1e-12)
            v = np.einsum("nkcji,nkcj->nkci", G, u)                               # G^T u
            Ri = _align(np.broadcast_to(r0, v.shape), v)
            aa = so3_log(Ri)
            m = int(OPENPOSE_FROM_MANO21[a])   # the MANO joint rotating this bone
            ang = aa @ axes[m - 1].T                                               # (N, K, 8, 3) anatomical
            cost += (w_rom * ((np.maximum(ang - lim[m - 1, :, 1], 0) ** 2).sum(-1)
                              + (np.maximum(lim[m - 1, :, 0] - ang, 0) ** 2).sum(-1))
                     + w_prior * ps**2 * ((ang - relaxed[m - 1]) ** 2).sum(-1))
            aas.append((m, aa))
            G = G @ Ri
            p = p + L * np.einsum("nkcij,j->nkci", G, r0)
        best = np.argmin(cost, axis=2)                                             # (N, K)
        ii = np.arange(N)[:, None]
        kk = np.arange(K)[None, :]
        for m, aa in aas:
            pose[:, :, m] = aa[ii, kk, best]
        total += cost[ii, kk, best]
    return pose[:, :, 1:].reshape(N, K, 45), total


__all__ = ["lift_hand_pose"]
