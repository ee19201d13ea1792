"""Pose-only localisation of every rig frame against the frozen keyframe map.

Map points observed in the neighbouring keyframes are carried into each frame by
Lucas–Kanade tracking (forward from the previous keyframe for the first half of the gap,
backward from the next for the second half, so no track is longer than half a gap), and the
rig pose is refined by iteratively reweighted Gauss–Newton on the generalised camera — all
cameras at once, tangent-plane errors of unit rays, Huber weights — from the interpolated
keyframe poses. Working on rays keeps observations beyond 90° from an axis usable.
"""

from __future__ import annotations

import threading
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import NDArray

from megovista_core.geometry.so3 import so3_exp
from megovista_core.params import Params, bad


@dataclass(frozen=True, kw_only=True)
class LocalizeParams(Params):
    """Attributes:
        window: LK window (pixels). levels: LK pyramid levels.
        max_points: map points tracked per keyframe image (spatially spread).
        huber_px: Huber scale, in pixels (converted with each observation's pixel angle).
        inlier_px: residual bound for inliers after refinement, pixels.
        min_inliers: fewer inliers and the frame is not localised (it is interpolated).
        iterations: Gauss–Newton iterations at most. step_tol: they stop once a step moves
            the pose by less than this (radians and metres together; 1e-7 is a tenth of a
            micrometre, after three or four iterations from the interpolated pose).
    """

    window: int = 21
    levels: int = 3
    max_points: int = 400
    huber_px: float = 1.0
    inlier_px: float = 3.0
    min_inliers: int = 12
    iterations: int = 8
    step_tol: float = 1e-7

    def validate(self) -> None:
        if self.iterations < 1:
            raise bad("iterations", f"must be >= 1, got {self.iterations}")
        if self.step_tol < 0:
            raise bad("step_tol", f"must be >= 0, got {self.step_tol}")


def tangent_basis(rays: NDArray) -> NDArray:
    """(N, 2, 3) orthonormal bases of the planes perpendicular to unit rays (N, 3)."""
    a = np.where(np.abs(rays[:, :1]) < 0.9, np.array([[1.0, 0, 0]]), np.array([[0, 1.0, 0]]))
    b1 = np.cross(rays, a)
    b1 /= np.linalg.norm(b1, axis=1, keepdims=True)
    b2 = np.cross(rays, b1)
    return np.stack([b1, b2], axis=1)


@dataclass
class PoseEstimate:
    """``rig_from_world`` (R, t), inlier mask, inlier RMS (pixels)."""

    R: NDArray
    t: NDArray
    inliers: NDArray
    rms_px: float


def refine_rig_pose(R: NDArray, t: NDArray, X: NDArray, rays: NDArray, cam_idx: NDArray,
                    cams_from_rig: list[tuple[NDArray, NDArray]], pixel_angle: NDArray,
                    params: LocalizeParams) -> PoseEstimate:
    """Refine ``rig_from_world`` from 2D–3D correspondences of a generalised camera.

    Residuals are the tangent-plane (≈ angular) errors of the predicted rays against the
    observed ones; Jacobians use the tangent basis of the observed ray, which is exact at the
    solution and keeps each iteration to a few vectorised products.

    Args:
        R, t: initial ``rig_from_world``.
        X: (N, 3) world points. rays: (N, 3) observed unit rays in their cameras.
        cam_idx: (N,) camera index of each observation.
        cams_from_rig: per camera index ``(R, t)``.
        pixel_angle: (N,) angular size of a pixel at each observation (rad) for thresholds.
        params: robust-refinement settings.
    """
    Rcs = np.stack([c[0] for c in cams_from_rig])
    tc = np.stack([c[1] for c in cams_from_rig])[cam_idx]
    B = tangent_basis(rays)                                   # (N, 2, 3) in the camera frame
    Rc = Rcs[cam_idx]
    BR = np.einsum("nkj,nji->nki", B, Rc)                     # the basis expressed in the rig frame
    offset = np.einsum("nji,nj->ni", Rc, tc)                  # Rcᵀ tc: p_cam = Rc (p_rig + offset)
    huber = params.huber_px * pixel_angle
    R = R.copy()
    t = t.copy()
    for _ in range(params.iterations):
        p_rig = X @ R.T + t
        q = p_rig + offset
        norm = np.linalg.norm(q, axis=1)
        e = np.einsum("nkj,nj->nk", BR, q) / norm[:, None]     # (N, 2) tangent-plane error
        # d e / d(δθ, δt) with a left perturbation of rig_from_world: δp_rig = −[p_rig]× δθ + δt.
        Jt = BR / norm[:, None, None]                          # (N, 2, 3)
        Jr = -np.cross(Jt, p_rig[:, None, :])                  # row b: −(b × p)
        J = np.concatenate([Jr, Jt], axis=2).reshape(-1, 6)    # (2N, 6)
        r = np.linalg.norm(e, axis=1)
        w = np.repeat(np.where(r <= huber, 1.0, huber / np.maximum(r, 1e-15)), 2)
        Jw = J * w[:, None]
        H = Jw.T @ J
        g = Jw.T @ e.reshape(-1)
        try:
            delta = -np.linalg.solve(H + 1e-9 * np.eye(6), g)
        except np.linalg.LinAlgError:
            break
        dR = so3_exp(delta[:3])
        R = dR @ R
        t = dR @ t + delta[3:]
        if np.linalg.norm(delta) < params.step_tol:
            break
    p_cam = np.einsum("nij,nj->ni", Rcs[cam_idx], X @ R.T + t) + tc
    u = p_cam / np.linalg.norm(p_cam, axis=1, keepdims=True)
    err = np.linalg.norm(np.einsum("nkj,nj->nk", B, u), axis=1)
    front = (u * rays).sum(1) > 0
    inl = front & (err < params.inlier_px * pixel_angle)
    rms = float(np.sqrt(np.mean((err[inl] / pixel_angle[inl]) ** 2))) if np.any(inl) else np.inf
    return PoseEstimate(R, t, inl, rms)


def track_points(src: NDArray, dst: NDArray, pts: NDArray, params: LocalizeParams) -> tuple[NDArray, NDArray]:
    """LK-track (N, 2) float points from image ``src`` to ``dst``; returns (new points, ok)."""
    if len(pts) == 0:
        return pts, np.zeros(0, bool)
    p0 = pts.astype(np.float32).reshape(-1, 1, 2)
    w = params.window
    p1, st, err = cv2.calcOpticalFlowPyrLK(src, dst, p0, None, winSize=(w, w), maxLevel=params.levels,
                                           criteria=(cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 30, 0.01))
    ok = st[:, 0] == 1
    H, W = dst.shape
    p1 = p1.reshape(-1, 2).astype(np.float64)
    ok &= (p1[:, 0] >= 0) & (p1[:, 0] <= W - 1) & (p1[:, 1] >= 0) & (p1[:, 1] <= H - 1)
    return p1, ok


def spread_subset(uv: NDArray, n: int, cell: int = 24) -> NDArray:
    """Indices of at most ``n`` points spread over a grid of ``cell``-pixel cells."""
    if len(uv) <= n:
        return np.arange(len(uv))
    cells = (uv // cell).astype(np.int64)
    key = cells[:, 0] * 100003 + cells[:, 1]
    order = np.argsort(key, kind="stable")
    _, first = np.unique(key[order], return_index=True)
    chosen = order[first]
    if len(chosen) >= n:
        return np.sort(np.random.default_rng(0).choice(chosen, n, replace=False))
    rest = np.setdiff1d(np.arange(len(uv)), chosen)
    extra = np.random.default_rng(0).choice(rest, n - len(chosen), replace=False)
    return np.sort(np.concatenate([chosen, extra]))


def pixel_angles(model, uv: NDArray) -> NDArray:
    """Angular size (rad) of one pixel at each pixel position (radial direction)."""
    r0, _ = model.unproject(uv)
    c = np.array([model.cx, model.cy])
    d = uv - c
    n = np.linalg.norm(d, axis=1, keepdims=True)
    step = np.where(n > 1e-9, d / np.maximum(n, 1e-9), np.array([[1.0, 0.0]]))
    r1, _ = model.unproject(uv + step)
    return np.arccos(np.clip((r0 * r1).sum(1), -1, 1)) + 1e-9


@dataclass
class KeyframeObservations:
    """Map points seen in one keyframe image: pixels (n, 2) and world points (n, 3)."""

    uv: NDArray
    X: NDArray


@dataclass
class SequencePoses:
    """``rig_from_world`` for every frame and how each was obtained.

    Attributes:
        R: (F, 3, 3). t: (F, 3).
        status: (F,) 'keyframe', 'pnp' or 'interpolated'.
        inliers: (F,) inlier count. rms_px: (F,) inlier RMS.
    """

    R: NDArray
    t: NDArray
    status: NDArray
    inliers: NDArray
    rms_px: NDArray


def _interp_pose(Ra, ta, Rb, tb, alpha):
    from megovista_core.geometry.so3 import slerp

    # Interpolate the camera centres and orientations (world_from_rig), then invert back.
    ca, cb = -Ra.T @ ta, -Rb.T @ tb
    Rw = slerp(Ra.T, Rb.T, np.asarray(alpha))
    c = (1 - alpha) * ca + alpha * cb
    R = Rw.T
    return R, -R @ c


def localize_sequence(n_frames: int, keyframes: list[int], key_poses: dict[int, tuple[NDArray, NDArray]],
                      key_obs: dict[tuple[int, str], KeyframeObservations], calib, cameras: list[str],
                      gray, params: LocalizeParams, progress=None, threads: int = 2) -> SequencePoses:
    """Localise every frame.

    Args:
        n_frames: frames in the recording.
        keyframes: frame index of each keyframe position.
        key_poses: keyframe position -> mapped ``rig_from_world`` (missing: not registered).
        key_obs: (keyframe position, camera) -> its map observations.
        calib: the rig calibration. cameras: camera names in use.
        gray: callable ``frame index -> {camera: (H, W) uint8}``.
        params: settings. progress: optional ``(fraction, message)`` callback.
        threads: segments localised in parallel.
    """
    R = np.tile(np.eye(3), (n_frames, 1, 1))
    t = np.zeros((n_frames, 3))
    status = np.full(n_frames, "interpolated", dtype=object)
    inl = np.zeros(n_frames, np.int64)
    rms = np.full(n_frames, np.nan)
    cams_from_rig = [(calib[c].cam_from_rig.R, calib[c].cam_from_rig.t) for c in cameras]
    models = [calib[c].model for c in cameras]
    mapped = [k for k in range(len(keyframes)) if k in key_poses]
    if not mapped:
        return SequencePoses(R, t, status, inl, rms)
    for k in mapped:
        R[keyframes[k]], t[keyframes[k]] = key_poses[k]
        status[keyframes[k]] = "keyframe"
    # Tracks to carry: per mapped keyframe and camera, a spread subset of its observations.
    carried: dict[int, list[tuple[int, NDArray, NDArray]]] = {}
    for k in mapped:
        lst = []
        for ci, cam in enumerate(cameras):
            o = key_obs.get((k, cam))
            if o is None or len(o.uv) == 0:
                continue
            sub = spread_subset(o.uv, params.max_points)
            lst.append((ci, o.uv[sub], o.X[sub]))
        carried[k] = lst
    # Gaps between consecutive mapped keyframes, plus the ends of the sequence.
    segments: list[tuple[int | None, int | None, int, int]] = []
    first, last = keyframes[mapped[0]], keyframes[mapped[-1]]
    if first > 0:
        segments.append((None, mapped[0], 0, first - 1))
    for ka, kb in zip(mapped[:-1], mapped[1:]):
        if keyframes[kb] - keyframes[ka] > 1:
            segments.append((ka, kb, keyframes[ka] + 1, keyframes[kb] - 1))
    if last < n_frames - 1:
        segments.append((mapped[-1], None, last + 1, n_frames - 1))
    total = max(1, sum(b - a + 1 for _, _, a, b in segments))
    done = [0]
    lock = threading.Lock()

    def segment(seg: tuple[int | None, int | None, int, int]) -> None:
        ka, kb, i0, i1 = seg
        frames = list(range(i0, i1 + 1))
        if ka is not None and kb is not None:
            mid = (i0 + i1) // 2
            fwd, bwd = [i for i in frames if i <= mid], [i for i in frames if i > mid]
        elif ka is not None:
            fwd, bwd = frames, []
        else:
            fwd, bwd = [], frames
        obs: dict[int, list[tuple[int, NDArray, NDArray]]] = {i: [] for i in frames}
        for k, chain, start in ((ka, fwd, keyframes[ka] if ka is not None else None),
                                (kb, bwd[::-1], keyframes[kb] if kb is not None else None)):
            if k is None or not chain:
                continue
            prev = gray(start)
            state = [(ci, uv.copy(), X, np.ones(len(uv), bool)) for ci, uv, X in carried[k]]
            for i in chain:
                img = gray(i)
                new_state = []
                for ci, uv, X, ok in state:
                    cam = cameras[ci]
                    nuv, nok = track_points(prev[cam], img[cam], uv, params)
                    ok = ok & nok
                    new_state.append((ci, nuv, X, ok))
                    if np.any(ok):
                        obs[i].append((ci, nuv[ok], X[ok]))
                state = new_state
                prev = img
        # Initial poses: interpolate between the mapped keyframes (or hold the end one).
        for i in frames:
            if ka is not None and kb is not None:
                a = (i - keyframes[ka]) / (keyframes[kb] - keyframes[ka])
                R0, t0 = _interp_pose(*key_poses[ka], *key_poses[kb], a)
            elif ka is not None:
                R0, t0 = R[i - 1], t[i - 1]
            else:
                R0, t0 = key_poses[kb]
            R[i], t[i] = R0, t0
            if not obs[i]:
                continue
            ci = np.concatenate([np.full(len(u), c) for c, u, _ in obs[i]])
            uv = np.concatenate([u for _, u, _ in obs[i]])
            X = np.concatenate([x for _, _, x in obs[i]])
            rays = np.empty((len(uv), 3))
            pa = np.empty(len(uv))
            for c in set(ci.tolist()):
                sel = ci == c
                rays[sel], _ = models[c].unproject(uv[sel])
                pa[sel] = pixel_angles(models[c], uv[sel])
            est = refine_rig_pose(R0, t0, X, rays, ci, cams_from_rig, pa, params)
            if est.inliers.sum() >= params.min_inliers:
                keep = est.inliers
                est2 = refine_rig_pose(est.R, est.t, X[keep], rays[keep], ci[keep], cams_from_rig, pa[keep], params)
                if est2.inliers.sum() >= params.min_inliers:
                    R[i], t[i] = est2.R, est2.t
                    status[i] = "pnp"
                    inl[i] = int(est2.inliers.sum())
                    rms[i] = est2.rms_px
        with lock:
            done[0] += len(frames)
            if progress is not None:
                progress(done[0] / total, f"localised {done[0]}/{total}")

    # Segments own disjoint frames, so they run in parallel threads (LK, decoding and the
    # small solves release the GIL for most of their time).
    with ThreadPoolExecutor(max(1, threads)) as pool:
        list(pool.map(segment, segments))
    _fill_interpolated(R, t, status)
    return SequencePoses(R, t, status, inl, rms)


def _fill_interpolated(R: NDArray, t: NDArray, status: NDArray) -> None:
    """Frames that could not be localised: interpolate between localised neighbours."""
    good = np.flatnonzero(status != "interpolated")
    if len(good) == 0:
        return
    for i in np.flatnonzero(status == "interpolated"):
        j = np.searchsorted(good, i)
        if j == 0:
            R[i], t[i] = R[good[0]], t[good[0]]
        elif j == len(good):
            R[i], t[i] = R[good[-1]], t[good[-1]]
        else:
            a, b = good[j - 1], good[j]
            R[i], t[i] = _interp_pose(R[a], t[a], R[b], t[b], (i - a) / (b - a))
