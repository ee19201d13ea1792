"""The benchmark's plain stereo-VO peer: OpenCV only, frame-to-frame PnP, no map, no IMU.

Per frame, corners of the reference camera are matched into its stereo partner by
Lucas–Kanade and triangulated on the calibrated extrinsics (metric from the baseline alone);
the next frame's reference image is tracked by forward–backward LK, and ``cv2.solvePnPRansac``
+ LM on normalised rays gives the motion, chained into ``world_from_rig``. It is the textbook
estimator the head stage must beat: its scale error is what frame-to-frame stereo gets
from the calibration without any bundle adjustment.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
from numpy.typing import NDArray

from megovista_core.camera.rig import RigCalibration
from megovista_core.geometry.se3 import Rigid3
from megovista_core.geometry.triangulation import triangulate
from megovista_core.labels.trajectory import PoseTrajectory
from megovista_core.recording.reader import Recording


@dataclass(frozen=True, kw_only=True)
class StereoVoOptions:
    """corners / quality / spacing: goodFeaturesToTrack. max_depth_m: farther stereo points are
    dropped. max_ray_deg: rays further than this from the axis are not used (PnP runs on
    normalised coordinates). ransac_px: PnP inlier bound in reference-camera pixels."""

    corners: int = 1500
    quality: float = 0.005
    spacing: int = 8
    max_depth_m: float = 40.0
    max_ray_deg: float = 75.0
    ransac_px: float = 1.0
    stereo_max_err_px: float = 1.0
    fb_max_px: float = 0.5


def _gray(img: NDArray) -> NDArray:
    return img if img.ndim == 2 else cv2.cvtColor(img, cv2.COLOR_BGR2GRAY)


def _lk(a: NDArray, b: NDArray, pts: NDArray, fb_max: float) -> tuple[NDArray, NDArray]:
    """Forward–backward LK: (tracked points, mask of the consistent ones)."""
    lk = dict(winSize=(21, 21), maxLevel=4,
              criteria=(cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 40, 0.01))
    p = pts.reshape(-1, 1, 2).astype(np.float32)
    q, st, _ = cv2.calcOpticalFlowPyrLK(a, b, p, None, **lk)
    back, st2, _ = cv2.calcOpticalFlowPyrLK(b, a, q, None, **lk)
    ok = (st[:, 0] == 1) & (st2[:, 0] == 1) & (np.linalg.norm((back - p)[:, 0], axis=1) < fb_max)
    return q[:, 0].astype(np.float64), ok


class _Stereo:
    def __init__(self, calib: RigCalibration, ref: str, other: str, o: StereoVoOptions) -> None:
        self.calib, self.ref, self.other, self.o = calib, ref, other, o
        self.m_ref, self.m_oth = calib[ref].model, calib[other].model
        self.oth_from_ref = calib.cam_from_cam(other, ref)
        self.px_angle = 1.0 / self.m_ref.fx
        rays, ok = self.m_ref.pixel_grid_rays()
        cos = np.cos(np.deg2rad(o.max_ray_deg))
        self.mask = ((rays[..., 2] > cos) & ok).astype(np.uint8) * 255

    def points(self, a: NDArray, b: NDArray) -> tuple[NDArray, NDArray]:
        """Corners of the reference image and their metric points in the reference camera."""
        o = self.o
        uv = cv2.goodFeaturesToTrack(a, o.corners, o.quality, o.spacing, mask=self.mask)
        if uv is None:
            return np.zeros((0, 2)), np.zeros((0, 3))
        uv = uv[:, 0].astype(np.float64)
        uv_b, ok = _lk(a, b, uv, o.fb_max_px)
        ra, va = self.m_ref.unproject(uv)
        rb, vb = self.m_oth.unproject(uv_b)
        ok &= va & vb
        T = self.oth_from_ref
        R = np.stack([np.eye(3), T.R])
        t = np.stack([np.zeros(3), T.t])
        X, rms, valid = triangulate(np.stack([ra, rb], axis=1), R, t)
        ok &= valid & (rms < o.stereo_max_err_px * self.px_angle)
        ok &= np.isfinite(X).all(1)
        ok[ok] &= (X[ok, 2] > 0) & (np.linalg.norm(X[ok], axis=1) < o.max_depth_m)
        return uv[ok], X[ok]

    def motion(self, a0: NDArray, a1: NDArray, uv0: NDArray, X0: NDArray) -> tuple[Rigid3, int] | None:
        """``ref1_from_ref0`` by PnP on the tracked corners; None when too few survive."""
        if len(uv0) < 8:
            return None
        uv1, ok = _lk(a0, a1, uv0, self.o.fb_max_px)
        r1, v1 = self.m_ref.unproject(uv1)
        ok &= v1 & (r1[:, 2] > np.cos(np.deg2rad(self.o.max_ray_deg)))
        if ok.sum() < 8:
            return None
        obj = X0[ok]
        img = (r1[ok, :2] / r1[ok, 2:3]).astype(np.float64)
        found, rvec, tvec, inl = cv2.solvePnPRansac(
            obj, img, np.eye(3), None, reprojectionError=self.o.ransac_px * self.px_angle,
            iterationsCount=200, confidence=0.999, flags=cv2.SOLVEPNP_ITERATIVE)
        if not found or inl is None or len(inl) < 8:
            return None
        i = inl[:, 0]
        rvec, tvec = cv2.solvePnPRefineLM(obj[i], img[i], np.eye(3), None, rvec, tvec)
        return Rigid3(cv2.Rodrigues(rvec)[0], tvec[:, 0]), int(len(i))


def stereo_vo(recording: Path, options: StereoVoOptions | None = None
              ) -> tuple[PoseTrajectory | None, dict]:
    """``world_from_rig`` (the first frame's rig frame as the world) and a summary."""
    o = options or StereoVoOptions()
    t_start = time.perf_counter()
    with Recording(recording) as rec:
        calib = rec.calibration
        cams = [c for c in ("mid", "left", "right") if c in rec.camera_names]
        if len(cams) < 2:
            return None, {"error": "needs two cameras"}
        # MID and its nearest side camera overlap most (a toed-out LEFT–RIGHT pair sees little
        # in common); a two-camera import is MID with its one partner
        ref, other = "mid", next(c for c in ("left", "right") if c in cams)
        st = _Stereo(calib, ref, other, o)
        rig_from_ref = calib[ref].cam_from_rig.inverse()
        ts = rec.frame_timestamps_ns
        world_from_ref = Rigid3.identity()
        R, p, lost, inliers = [], [], 0, []
        prev = None
        for fr in rec.iter_frames(cameras=[ref, other]):
            a, b = _gray(fr.image(ref)), _gray(fr.image(other))
            if prev is not None:
                m = st.motion(prev[0], a, prev[1], prev[2])
                if m is None:
                    lost += 1  # constant position: the frame keeps the previous pose
                else:
                    world_from_ref = world_from_ref @ m[0].inverse()
                    inliers.append(m[1])
            T = world_from_ref @ rig_from_ref.inverse()
            R.append(T.R)
            p.append(T.t)
            uv, X = st.points(a, b)
            prev = (a, uv, X)
    R0, p0 = R[0], p[0]
    Rw = np.einsum("ji,njk->nik", R0, np.asarray(R))  # the first rig frame as the world
    pw = (np.asarray(p) - p0) @ R0
    summary = {"frames": len(ts), "pair": [ref, other], "lost_frames": lost,
               "median_inliers": float(np.median(inliers)) if inliers else 0.0,
               "wall_time_s": round(time.perf_counter() - t_start, 2)}
    return PoseTrajectory(np.asarray(ts), Rw, pw), summary
