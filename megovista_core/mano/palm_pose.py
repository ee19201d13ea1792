"""Metric hand pose from the rigid palm: PnP of six keypoints against the hand model.

In MANO's kinematic tree the wrist, the thumb CMC and the four finger MCPs (OpenPose joints
0, 1, 5, 9, 13, 17) are the root and its direct children: their positions in the hand's
frame do not depend on ``hand_pose``, only on the shape. Their 2D keypoints therefore fix the
hand's rotation and its wrist position in the camera frame — depth included, through the
palm's known metric size (the hand-size route to range) — by perspective-n-point. The palm
is nearly planar, so a planar PnP (IPPE) gives the two mirror-ambiguous candidates, each
refined by Levenberg–Marquardt on the true (slightly non-planar) points; both are kept for
the articulated fit to choose between. Rays come from the KB model and are expressed in a
local frame centred on the palm, so hands far off the optical axis (θ up to the lens' limit)
are solved as well conditioned as central ones.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import NDArray

from megovista_core.camera.kannala_brandt import KannalaBrandt

Array = NDArray[np.float64]
PALM_JOINTS = np.array([0, 1, 5, 9, 13, 17])


@dataclass
class PalmPoses:
    """Palm PnP results for N hands (two candidates each).

    Attributes:
        R: (N, 2, 3, 3) ``cam_from_hand`` rotations of the two candidates (best first).
        wrist: (N, 2, 3) wrist positions in the camera frame, metres.
        rms_px: (N, 2) RMS reprojection error of the palm points, pixels (inf: failed).
        ok: (N,) a solution exists (≥ 4 usable palm points, in front of the camera).
    """

    R: Array
    wrist: Array
    rms_px: Array
    ok: NDArray[np.bool_]

    @property
    def range_m(self) -> Array:
        """(N,) distance of the best candidate's wrist from the camera centre, metres (NaN: failed)."""
        r = np.linalg.norm(self.wrist[:, 0], axis=1)
        return np.where(self.ok, r, np.nan)


def _local_frame(z: Array) -> Array:
    """(3, 3) rotation whose third column is the unit vector z (``cam_from_local``)."""
    z = z / np.linalg.norm(z)
    a = np.array([1.0, 0.0, 0.0]) if abs(z[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    x = np.cross(a, z)
    x /= np.linalg.norm(x)
    return np.stack([x, np.cross(z, x), z], 1)


def _planar(obj: Array) -> Array:
    """Object points projected onto their best-fitting plane (for IPPE)."""
    c = obj.mean(0)
    _, _, Vt = np.linalg.svd(obj - c)
    n = Vt[2]
    return obj - np.outer((obj - c) @ n, n)


def _reproj_px(model: KannalaBrandt, R: Array, t: Array, obj: Array, uv: Array) -> float:
    X = obj @ R.T + t
    p, ok = model.project(X)
    if not ok.all() or np.any(np.linalg.norm(X, axis=1) < 1e-3):
        return np.inf
    return float(np.sqrt(np.mean(np.sum((p - uv) ** 2, axis=1))))


def solve_palm(model: KannalaBrandt, uv: Array, obj: Array, use: NDArray[np.bool_]) -> tuple[Array, Array, Array]:
    """Palm PnP for one hand.

    Args:
        model: the camera.
        uv: (6, 2) palm keypoints (joints 0, 1, 5, 9, 13, 17), pixels.
        obj: (6, 3) the same joints in the hand frame relative to the wrist, metres.
        use: (6,) keypoints to use (≥ 4).

    Returns:
        (R (2, 3, 3), wrist (2, 3), rms_px (2,)) candidates sorted by error; rms inf where
        a candidate failed.
    """
    Rs = np.tile(np.eye(3), (2, 1, 1))
    ts = np.zeros((2, 3))
    errs = np.full(2, np.inf)
    idx = np.nonzero(use)[0]
    if len(idx) < 4:
        return Rs, ts, errs
    rays, ok = model.unproject(uv[idx])
    if not ok.all():
        idx = idx[ok]
        rays = rays[ok]
        if len(idx) < 4:
            return Rs, ts, errs
    L = _local_frame(rays.mean(0))          # cam_from_local
    loc = rays @ L                           # rays in the local frame
    if np.any(loc[:, 2] < 1e-3):
        return Rs, ts, errs
    img = (loc[:, :2] / loc[:, 2:3]).astype(np.float64)
    o = obj[idx].astype(np.float64)
    cands: list[tuple[Array, Array]] = []
    try:
        n, rv, tv, _ = cv2.solvePnPGeneric(_planar(o), img, np.eye(3), None, flags=cv2.SOLVEPNP_IPPE)
    except cv2.error:
        n, rv, tv = 0, [], []
    if n == 0:
        try:
            ok_s, r1, t1 = cv2.solvePnP(o, img, np.eye(3), None, flags=cv2.SOLVEPNP_SQPNP)
            if ok_s:
                rv, tv = [r1], [t1]
        except cv2.error:
            rv, tv = [], []
    for r0, t0 in zip(rv, tv):
        try:
            r1, t1 = cv2.solvePnPRefineLM(o, img, np.eye(3), None, r0.copy(), t0.copy())
        except cv2.error:
            r1, t1 = r0, t0
        R_loc = cv2.Rodrigues(r1)[0]
        t_loc = t1.reshape(3)
        if t_loc[2] <= 0:
            continue
        cands.append((L @ R_loc, L @ t_loc))
    scored = sorted(((_reproj_px(model, R, t, obj[idx], uv[idx]), R, t) for R, t in cands),
                    key=lambda c: c[0])
    for k, (e, R, t) in enumerate(scored[:2]):
        Rs[k], ts[k], errs[k] = R, t, e
    if len(scored) == 1:
        Rs[1], ts[1] = Rs[0], ts[0]
    return Rs, ts, errs


def palm_poses(model: KannalaBrandt, keypoints: Array, palm_obj: Array | list[Array],
               min_conf: float = 0.3, outlier_px: float | None = None) -> PalmPoses:
    """Palm PnP for a batch of hands.

    Args:
        model: the camera.
        keypoints: (N, 21, 3) ``u, v, conf`` (DESIGN 4.5 order).
        palm_obj: (6, 3) palm joints relative to the wrist in the hand frame, metres, for all
            hands, or one (6, 3) per hand (left and right differ).
        min_conf: keypoints below this confidence are not used.
        outlier_px: if the best error exceeds this, each palm point is left out in turn and
            the best leave-one-out solution kept (one outlier among six); None: 2 % of the
            hand's keypoint spread.

    Returns:
        :class:`PalmPoses`.
    """
    kp = np.asarray(keypoints, dtype=np.float64).reshape(-1, 21, 3)
    N = len(kp)
    R = np.tile(np.eye(3), (N, 2, 1, 1))
    W = np.zeros((N, 2, 3))
    E = np.full((N, 2), np.inf)
    for i in range(N):
        obj = palm_obj[i] if isinstance(palm_obj, list) else palm_obj
        uv = kp[i, PALM_JOINTS, :2]
        use = kp[i, PALM_JOINTS, 2] >= min_conf
        Ri, ti, ei = solve_palm(model, uv, obj, use)
        spread = float(np.linalg.norm(kp[i, :, :2].max(0) - kp[i, :, :2].min(0)))
        thr = outlier_px if outlier_px is not None else max(0.02 * spread, 1.0)
        if ei[0] > thr and use.sum() >= 5:
            for j in np.nonzero(use)[0]:
                u2 = use.copy()
                u2[j] = False
                Rj, tj, ej = solve_palm(model, uv, obj, u2)
                if ej[0] < ei[0]:
                    Ri, ti, ei = Rj, tj, ej
        R[i], W[i], E[i] = Ri, ti, ei
    return PalmPoses(R, W, E, np.isfinite(E[:, 0]))


__all__ = ["PALM_JOINTS", "PalmPoses", "palm_poses", "solve_palm"]
