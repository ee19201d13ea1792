"""The matching schedule from the rig layout, descriptor matching and geometric verification.

Visibility is declared from the layout, not searched for: keyframes match forward within
each camera (the next ``forward`` keyframes), the cameras match each other at every shared
timestamp, and — since the fisheyes overlap — each camera also matches its neighbours at the
next keyframe. Same-timestamp pairs are verified against the calibrated relative pose;
pairs across time by a RANSAC essential matrix on bearing rays.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import NDArray

from megovista_core.camera.rig import RigCalibration
from megovista_core.geometry.so3 import hat
from megovista_core.head.features import ImageFeatures
from megovista_core.params import Params


@dataclass(frozen=True, kw_only=True)
class MatchingParams(Params):
    """Attributes:
        forward: keyframes ahead matched within a camera.
        cross_next: also match different cameras between consecutive keyframes.
        ratio: Lowe's ratio. epipolar_deg: angular epipolar threshold.
        min_inliers: pairs with fewer verified matches are dropped.
    """

    forward: int = 3
    cross_next: bool = True
    ratio: float = 0.8
    epipolar_deg: float = 0.25
    min_inliers: int = 20


@dataclass(frozen=True)
class PairKey:
    """Images are (keyframe position, camera name)."""

    a: tuple[int, str]
    b: tuple[int, str]


def schedule(n_keyframes: int, cameras: list[str], params: MatchingParams) -> list[PairKey]:
    """All image pairs to match, each once."""
    pairs: list[PairKey] = []
    for k in range(n_keyframes):
        for i, ca in enumerate(cameras):
            for cb in cameras[i + 1:]:
                pairs.append(PairKey((k, ca), (k, cb)))            # same timestamp
            for d in range(1, params.forward + 1):
                if k + d < n_keyframes:
                    pairs.append(PairKey((k, ca), (k + d, ca)))    # forward in one camera
            if params.cross_next and k + 1 < n_keyframes:
                for cb in cameras:
                    if cb != ca:
                        pairs.append(PairKey((k, ca), (k + 1, cb)))
    return pairs


def match_descriptors(da: NDArray, db: NDArray, ratio: float) -> NDArray:
    """Mutual nearest neighbours passing Lowe's ratio test; (M, 2) index pairs.

    Descriptors are unit vectors (root-SIFT), so squared distances are ``2 − 2·similarity``
    and one matrix product gives both directions.
    """
    if len(da) < 2 or len(db) < 2:
        return np.zeros((0, 2), np.int64)
    S = da @ db.T
    rows = np.arange(len(S))
    j1 = np.argmax(S, axis=1)
    s1 = S[rows, j1]
    S[rows, j1] = -np.inf
    s2 = S.max(axis=1)
    S[rows, j1] = s1
    back = np.argmax(S, axis=0)
    d1 = np.sqrt(np.maximum(2.0 - 2.0 * s1, 0.0))
    d2 = np.sqrt(np.maximum(2.0 - 2.0 * s2, 0.0))
    ok = (d1 < ratio * d2) & (back[j1] == rows)
    return np.stack([rows[ok], j1[ok]], axis=1).astype(np.int64)


def epipolar_angles(ra: NDArray, rb: NDArray, R_ba: NDArray, t_ba: NDArray) -> NDArray:
    """Angular distance (rad) of each ``rb`` to the epipolar plane of ``ra``.

    Args:
        ra, rb: (N, 3) unit rays in cameras a and b.
        R_ba, t_ba: ``b_from_a``.
    """
    E = hat(t_ba / max(np.linalg.norm(t_ba), 1e-12)) @ R_ba
    n = ra @ E.T                                   # epipolar plane normals in b
    return np.abs(np.arcsin(np.clip((n * rb).sum(1) / np.maximum(np.linalg.norm(n, axis=1), 1e-12), -1, 1)))


def verify_calibrated(fa: ImageFeatures, fb: ImageFeatures, m: NDArray, R_ba: NDArray, t_ba: NDArray,
                      params: MatchingParams) -> NDArray:
    """Matches consistent with a known relative pose (and in front of both cameras)."""
    if len(m) == 0:
        return m
    ra, rb = fa.rays[m[:, 0]], fb.rays[m[:, 1]]
    ok = epipolar_angles(ra, rb, R_ba, t_ba) < np.radians(params.epipolar_deg)
    # Cheirality: the rays must converge in front of both cameras (midpoint depths > 0).
    rra = ra @ R_ba.T
    A = np.stack([rra, -rb], axis=2)               # rra*s - rb*u = -t
    ata = np.einsum("nki,nkj->nij", A, A)
    atb = np.einsum("nki,k->ni", A, -t_ba)
    det = np.linalg.det(ata)
    good = np.abs(det) > 1e-12
    su = np.zeros((len(m), 2))
    su[good] = np.linalg.solve(ata[good], atb[good][..., None])[..., 0]
    ok &= good & (su[:, 0] > 0) & (su[:, 1] > 0)
    return m[ok]


def verify_essential(fa: ImageFeatures, fb: ImageFeatures, m: NDArray, params: MatchingParams,
                     rng: np.random.Generator) -> NDArray:
    """Matches consistent with a RANSAC essential matrix between two views.

    E is estimated on tangent-plane coordinates of rays below 75° (well conditioned), then
    every match is classified by its angular epipolar error.
    """
    if len(m) < 8:
        return m[:0]
    ra, rb = fa.rays[m[:, 0]], fb.rays[m[:, 1]]
    core = (ra[:, 2] > np.cos(np.radians(75))) & (rb[:, 2] > np.cos(np.radians(75)))
    if core.sum() < 8:
        core = (ra[:, 2] > 0.05) & (rb[:, 2] > 0.05)
    if core.sum() < 8:
        return m[:0]
    pa = ra[core, :2] / ra[core, 2:]
    pb = rb[core, :2] / rb[core, 2:]
    E, inl = cv2.findEssentialMat(pa, pb, np.eye(3), method=cv2.RANSAC, prob=0.999,
                                  threshold=np.radians(params.epipolar_deg) * 2)
    if E is None:
        return m[:0]
    E = E[:3]
    # Angular error of all matches against E (up to scale, both orientations tolerated).
    n = ra @ E.T
    err = np.abs((n * rb).sum(1)) / np.maximum(np.linalg.norm(n, axis=1), 1e-12)
    ok = np.arcsin(np.clip(err, 0, 1)) < np.radians(params.epipolar_deg)
    # Pure rotation makes E degenerate; accept the rotation-consistent matches then.
    return m[ok]


def relative_pose(calib: RigCalibration, ca: str, cb: str) -> tuple[NDArray, NDArray]:
    """``b_from_a`` between two cameras of the rig (same instant)."""
    T = calib.cam_from_cam(cb, ca)
    return T.R, T.t
