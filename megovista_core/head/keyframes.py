"""Keyframe selection: inertia nominates, vision verifies.

Gyro rotation and accelerometer energy since the last accepted keyframe nominate candidates
cheaply, so no fast turn is missed; Lucas–Kanade tracking of corners from the last
accepted keyframe then rejects candidates that are poorly tracked (too far: an earlier frame
is taken instead) or static (too little image motion). Without an IMU, the LK flow magnitude
and track loss nominate on their own.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np
from numpy.typing import NDArray

from megovista_core.geometry.so3 import so3_exp, so3_log
from megovista_core.params import Params


@dataclass(frozen=True, kw_only=True)
class KeyframeParams(Params):
    """Thresholds of keyframe selection.

    Attributes:
        rotation_deg: gyro rotation since the last keyframe that nominates a candidate.
        accel_energy: ∫ | ‖a‖ − g | dt (m/s) since the last keyframe that nominates one.
        max_interval_s: a candidate is nominated at least this often.
        min_flow_px: median LK flow below this is static: the candidate is rejected.
        nominate_flow_px: without an IMU, median flow that nominates a candidate.
        min_tracked: fraction of corners that must survive tracking from the keyframe.
        corners: corners tracked per check. window: LK window (pixels).
    """

    rotation_deg: float = 12.0
    accel_energy: float = 0.15
    max_interval_s: float = 0.6
    min_flow_px: float = 1.5
    nominate_flow_px: float = 25.0
    min_tracked: float = 0.55
    corners: int = 300
    window: int = 21


def gyro_rotation_angles(t_ns: NDArray, gyro: NDArray, frame_ns: NDArray) -> NDArray:
    """Rotation angle (rad) integrated from the gyro between consecutive frames.

    Args:
        t_ns: (N,) IMU timestamps on the camera clock. gyro: (N, 3) rad/s.
        frame_ns: (F,) frame timestamps.

    Returns:
        (F, 3, 3) rotations ``R_imu(frame_0)ᵀ R_imu(frame_i)``-style increments: entry i is
        the rotation from frame i−1 to frame i in the IMU frame (identity for i = 0).
    """
    out = np.tile(np.eye(3), (len(frame_ns), 1, 1))
    if len(t_ns) < 2:
        return out
    t = (t_ns - frame_ns[0]) * 1e-9
    tf = (frame_ns - frame_ns[0]) * 1e-9
    for i in range(1, len(frame_ns)):
        a, b = tf[i - 1], tf[i]
        lo = np.searchsorted(t, a, side="right")
        hi = np.searchsorted(t, b, side="left")
        edges = np.concatenate([[a], t[lo:hi], [b]])
        idx = np.clip(np.searchsorted(t, 0.5 * (edges[:-1] + edges[1:])) - 1, 0, len(t) - 1)
        R = np.eye(3)
        for w, dt in zip(gyro[idx], np.diff(edges)):
            R = R @ so3_exp(w * dt)
        out[i] = R
    return out


def accel_energy_per_frame(t_ns: NDArray, accel: NDArray, frame_ns: NDArray, g: float = 9.81) -> NDArray:
    """∫ | ‖a‖ − g | dt over each frame interval (m/s); entry 0 is 0."""
    out = np.zeros(len(frame_ns))
    if len(t_ns) < 2:
        return out
    dev = np.abs(np.linalg.norm(accel, axis=1) - g)
    cum = np.concatenate([[0.0], np.cumsum(0.5 * (dev[1:] + dev[:-1]) * np.diff(t_ns) * 1e-9)])
    at = np.interp(frame_ns, t_ns, cum)
    out[1:] = np.diff(at)
    return out


@dataclass
class KeyframeTracker:
    """LK checks against the last accepted keyframe (MID camera)."""

    params: KeyframeParams
    mask: NDArray
    ref_gray: NDArray | None = None
    ref_pts: NDArray | None = None
    _eq: object = field(default=None, repr=False)

    def set_reference(self, gray: NDArray) -> None:
        self.ref_gray = gray
        pts = cv2.goodFeaturesToTrack(gray, self.params.corners, 0.01, 10, mask=self.mask)
        self.ref_pts = pts if pts is not None else np.zeros((0, 1, 2), np.float32)

    def check(self, gray: NDArray) -> tuple[float, float]:
        """(tracked fraction, median flow in pixels) from the reference to ``gray``."""
        if self.ref_pts is None or len(self.ref_pts) < 8:
            return 0.0, 0.0
        w = self.params.window
        p1, st, _ = cv2.calcOpticalFlowPyrLK(self.ref_gray, gray, self.ref_pts, None, winSize=(w, w), maxLevel=3)
        p0b, stb, _ = cv2.calcOpticalFlowPyrLK(gray, self.ref_gray, p1, None, winSize=(w, w), maxLevel=3)
        ok = (st[:, 0] == 1) & (stb[:, 0] == 1) & (np.linalg.norm(p0b - self.ref_pts, axis=2)[:, 0] < 1.0)
        if not np.any(ok):
            return 0.0, 0.0
        flow = np.linalg.norm(p1[ok] - self.ref_pts[ok], axis=2)[:, 0]
        return float(ok.mean()), float(np.median(flow))


@dataclass
class KeyframeSelection:
    """Selected keyframes and how they were chosen.

    Attributes:
        indices: frame indices of keyframes (sorted, first and last frame included).
        nominated: number of candidates nominated. rejected_static / backtracked: counts.
    """

    indices: list[int]
    nominated: int = 0
    rejected_static: int = 0
    backtracked: int = 0


def select_keyframes(gray_frames, frame_ns: NDArray, imu: tuple[NDArray, NDArray, NDArray] | None,
                     mask: NDArray, params: KeyframeParams = KeyframeParams()) -> KeyframeSelection:
    """Choose keyframes over a sequence.

    Args:
        gray_frames: callable ``i -> (H, W) uint8`` MID image of frame i.
        frame_ns: (F,) frame timestamps (camera clock).
        imu: (t_ns on the camera clock, gyro (N,3), accel (N,3)) or None.
        mask: (H, W) uint8 region to track in.
        params: thresholds.
    """
    F = len(frame_ns)
    if imu is not None and len(imu[0]) > 1:
        dR = gyro_rotation_angles(imu[0], imu[1], frame_ns)
        energy = accel_energy_per_frame(imu[0], imu[2], frame_ns)
    else:
        dR, energy = None, None
    tracker = KeyframeTracker(params, mask)
    tracker.set_reference(gray_frames(0))
    sel = KeyframeSelection([0])
    R_acc = np.eye(3)
    e_acc = 0.0
    last = 0
    last_good = 0
    i = 1
    while i < F:
        if dR is not None:
            R_acc = R_acc @ dR[i]
            e_acc += energy[i]
        dt = (frame_ns[i] - frame_ns[last]) * 1e-9
        angle = np.degrees(np.linalg.norm(so3_log(R_acc))) if dR is not None else 0.0
        nominated = (angle >= params.rotation_deg or e_acc >= params.accel_energy
                     or dt >= params.max_interval_s)
        need_check = nominated or dR is None
        if not need_check:
            i += 1
            continue
        gray = gray_frames(i)
        tracked, flow = tracker.check(gray)
        if dR is None and not nominated:
            nominated = flow >= params.nominate_flow_px or tracked < params.min_tracked + 0.15
        if tracked >= params.min_tracked:
            last_good = i
        if not nominated:
            i += 1
            continue
        sel.nominated += 1
        if tracked < params.min_tracked and last_good > last:
            # Too far already: take the last frame that still tracked well.
            choice = last_good
            sel.backtracked += 1
        elif flow < params.min_flow_px and dt < 4 * params.max_interval_s:
            sel.rejected_static += 1
            i += 1
            continue
        else:
            choice = i
        sel.indices.append(choice)
        last = last_good = choice
        tracker.set_reference(gray_frames(choice))
        R_acc = np.eye(3)
        e_acc = 0.0
        i = choice + 1
    if sel.indices[-1] != F - 1:
        sel.indices.append(F - 1)
    return sel
