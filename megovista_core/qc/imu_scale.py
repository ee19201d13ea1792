"""The fitted scale of a visual head trajectory by an independent route: the IMU.

The accelerometer measures specific force ``f = R_wiᵀ (a − g) + b`` in the IMU frame (bias
``b``, gravity ``g``); the visual trajectory, if its metric gauge is off by ``s``, has IMU
positions ``p_v = s·p``. Second differences of positions at a step ``h`` are exact integrals
of the acceleration with a triangle kernel,

    p(t + h) − 2 p(t) + p(t − h) = ∫_{−h}^{h} (h − |τ|) a(t + τ) dτ,

so no noisy numerical second derivative of the visual trajectory is needed. The visual gauge
lives in the rig's positions ``p_r`` (the IMU's lever arm ``ℓ = R_wr t_rig_imu`` is metric: the
calibration's translation turned by the scale-free visual rotations), so with the visual
rotations ``R_wi`` (slerped to the IMU's samples) carrying ``f`` into the world,

    D(p_r)(t) = s · (I(t) − D(ℓ)(t)) + G γ − B(t) c,
    I = ∫ k R_wi f,  G = ∫ k,  B = ∫ k R_wi,  k = h − |τ|,

linear in ``s``, the gravity vector of the visual world ``γ = s·g`` (left free: the gravity
alignment's residual tilt does not bias ``s``) and the scaled bias ``c = s·b``. ``s`` is fitted
by robust (Huber-IRLS) least squares over every window whose frames all have a pose; its
uncertainty comes from a delete-one-block jackknife over ~1 s blocks (windows overlap, so the
residual-based formula would be optimistic). ``s > 1``: the visual trajectory is too large.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from megovista_core.camera.rig import RigCalibration
from megovista_core.geometry.so3 import slerp
from megovista_core.labels.trajectory import PoseTrajectory
from megovista_core.recording.reader import ImuData
from megovista_core.params import Params

Array = NDArray[np.float64]


@dataclass(frozen=True, kw_only=True)
class ImuScaleParams(Params):
    """Settings of the IMU scale route.

    Attributes:
        step_s: the second-difference step h, seconds (windows span 2h).
        block_s: jackknife block length, seconds.
        min_windows: fewest windows for an estimate.
        min_excitation_m_s2: below this RMS acceleration of the rig the route is inconclusive.
        max_sigma: an estimate less certain than this (1σ) is inconclusive.
        huber_k: Huber threshold of the IRLS, in robust standard deviations.
        max_frame_gap: largest relative deviation of a window's frame spacing from h.
        min_blocks: fewest jackknife blocks (so ``min_blocks · block_s`` seconds of windows)
            for a conclusive estimate: with fewer the jackknife's spread says little (on a 4 s
            episode it gave ±0.0018 for an error of 0.013).
    """

    step_s: float = 0.25
    block_s: float = 1.0
    min_windows: int = 20
    min_excitation_m_s2: float = 0.05
    max_sigma: float = 0.01
    huber_k: float = 3.0
    max_frame_gap: float = 0.02
    min_blocks: int = 6


@dataclass(frozen=True)
class ScaleEstimate:
    """The IMU route's answer.

    Attributes:
        scale: fitted s (visual ≈ s · true); NaN if no estimate.
        sigma: its 1σ uncertainty (jackknife).
        windows: windows used.
        excitation_m_s2: RMS of the visual trajectory's (kernel-averaged) acceleration over
            the windows, in its own units.
        gravity: (3,) fitted γ / s, the visual world's gravity, m/s².
        bias: (3,) fitted accelerometer bias, m/s².
        residual_rms_m: RMS of the fit's residuals, metres.
        conclusive: enough windows, excitation and certainty to gate on.
        reason: why not conclusive ("" when it is).
    """

    scale: float
    sigma: float
    windows: int
    excitation_m_s2: float
    gravity: Array
    bias: Array
    residual_rms_m: float
    conclusive: bool
    reason: str = ""

    def to_dict(self) -> dict:
        return {"scale": _f(self.scale), "sigma": _f(self.sigma), "windows": self.windows,
                "excitation_m_s2": _f(self.excitation_m_s2),
                "gravity_m_s2": [_f(v) for v in self.gravity], "bias_m_s2": [_f(v) for v in self.bias],
                "residual_rms_m": _f(self.residual_rms_m), "conclusive": self.conclusive,
                "reason": self.reason}


def _f(v: float) -> float | None:
    return None if not np.isfinite(v) else round(float(v), 6)


def _none(reason: str, windows: int = 0) -> ScaleEstimate:
    nan3 = np.full(3, np.nan)
    return ScaleEstimate(np.nan, np.nan, windows, np.nan, nan3, nan3, np.nan, False, reason)


def _imu_trajectory(traj: PoseTrajectory, calibration: RigCalibration) -> tuple[Array, Array]:
    """World-from-IMU rotations and the IMU's lever arm ``R_wr · t_rig_imu`` (world) at the
    trajectory's frames."""
    rig_from_imu = calibration.imu_from_rig.inverse()
    R = traj.R @ rig_from_imu.R
    lever = np.einsum("nij,j->ni", traj.R, rig_from_imu.t)
    return R, lever


def _rotations_at(ts_frames: Array, R_frames: Array, ts: Array) -> Array:
    """Slerp of frame rotations to the times ``ts`` (inside the frames' span)."""
    i = np.clip(np.searchsorted(ts_frames, ts, side="right") - 1, 0, len(ts_frames) - 2)
    a = (ts - ts_frames[i]) / (ts_frames[i + 1] - ts_frames[i])
    return slerp(R_frames[i], R_frames[i + 1], np.clip(a, 0.0, 1.0))


def window_system(traj: PoseTrajectory, imu: ImuData, calibration: RigCalibration,
                  params: ImuScaleParams = ImuScaleParams()) -> tuple[Array, Array, Array]:
    """The linear system of every usable window.

    Args:
        traj: visual ``world_from_rig`` at the rig frames (gaps allowed).
        imu: raw IMU samples (the calibration's time offset is applied here).
        calibration: the rig calibration (``imu_from_rig``, ``time_offset_ns``).
        params: settings.

    Returns:
        (A (K, 3, 7), d (K, 3), centres_s (K,)): per window ``d = A θ`` (``d`` the rig's
        second difference) with ``θ = (s, γ, c)``; centres in seconds from the first frame.
    """
    if calibration.imu_from_rig is None or len(imu) < 2 or len(traj) < 3:
        return np.zeros((0, 3, 7)), np.zeros((0, 3)), np.zeros(0)
    imu_c = imu.on_camera_clock(calibration.time_offset_ns)
    t0 = int(traj.timestamps_ns[0])
    tf = (traj.timestamps_ns - t0).astype(np.float64) * 1e-9
    ti = (imu_c.timestamps_ns - t0).astype(np.float64) * 1e-9
    Rf, lever = _imu_trajectory(traj, calibration)
    pf = traj.t
    period = float(np.median(np.diff(tf)))
    m = max(1, round(params.step_s / period))
    f_acc = imu_c.linear_acceleration
    A, d, centres = [], [], []
    n = len(tf)
    for k in range(m, n - m):
        lo, hi = k - m, k + m
        span = tf[hi] - tf[lo]
        h = 0.5 * span
        if abs(tf[k] - tf[lo] - h) > params.max_frame_gap * h or abs(span - 2 * m * period) > params.max_frame_gap * span:
            continue  # a gap in the trajectory (missing poses) or uneven spacing
        if np.any(np.diff(tf[lo:hi + 1]) > 1.5 * period):
            continue
        j0 = np.searchsorted(ti, tf[lo], side="left")
        j1 = np.searchsorted(ti, tf[hi], side="right")
        if j1 - j0 < 8:
            continue
        ts = ti[j0:j1]
        kern = np.clip(h - np.abs(ts - tf[k]), 0.0, None)
        # Trapezoid weights on the (possibly uneven) IMU samples, with the kernel's ends exact.
        w = np.zeros(len(ts))
        dts = np.diff(ts)
        w[:-1] += 0.5 * dts
        w[1:] += 0.5 * dts
        wk = w * kern
        Ri = _rotations_at(tf[lo:hi + 1], Rf[lo:hi + 1], ts)
        I = np.einsum("n,nij,nj->i", wk, Ri, f_acc[j0:j1])
        G = float(wk.sum())
        B = np.einsum("n,nij->ij", wk, Ri)
        row = np.zeros((3, 7))
        # The lever arm comes from the calibration (metric) and the visual rotations (scale
        # free): only the rig's positions carry the visual gauge.
        row[:, 0] = I - (lever[hi] - 2 * lever[k] + lever[lo])
        row[:, 1:4] = G * np.eye(3)
        row[:, 4:7] = -B
        A.append(row)
        d.append(pf[hi] - 2 * pf[k] + pf[lo])
        centres.append(tf[k])
    if not A:
        return np.zeros((0, 3, 7)), np.zeros((0, 3)), np.zeros(0)
    return np.asarray(A), np.asarray(d), np.asarray(centres)


def _irls(A: Array, d: Array, k: float, iters: int = 5) -> tuple[Array, Array]:
    """Huber-IRLS solution of the stacked rows; returns (θ (7,), weights (K,))."""
    Af = A.reshape(-1, 7)
    df = d.reshape(-1)
    w = np.ones(len(A))
    theta = np.linalg.lstsq(Af, df, rcond=None)[0]
    for _ in range(iters):
        r = np.linalg.norm((A @ theta) - d, axis=1)
        scale = 1.4826 * np.median(r) + 1e-12
        w = np.where(r <= k * scale, 1.0, k * scale / np.maximum(r, 1e-300))
        sw = np.sqrt(np.repeat(w, 3))
        theta = np.linalg.lstsq(Af * sw[:, None], df * sw, rcond=None)[0]
    return theta, w


def estimate_imu_scale(traj: PoseTrajectory, imu: ImuData | None, calibration: RigCalibration,
                       params: ImuScaleParams = ImuScaleParams()) -> ScaleEstimate:
    """Fit the visual trajectory's scale against the IMU (see the module docstring).

    Args:
        traj: the head stage's ``world_from_rig`` (metric, at the rig frames).
        imu: the recording's IMU samples, or None (a rig without an IMU).
        calibration: the rig calibration.
        params: settings.

    Returns:
        The estimate; ``conclusive`` False (with a reason) when it cannot be trusted.
    """
    if imu is None or calibration.imu_from_rig is None:
        return _none("no IMU")
    A, d, c = window_system(traj, imu, calibration, params)
    K = len(A)
    if K < params.min_windows:
        return _none(f"{K} usable windows (< {params.min_windows})", K)
    theta, _ = _irls(A, d, params.huber_k)
    s = float(theta[0])
    G = A[:, 0, 1]
    # Excitation: RMS of the visual trajectory's kernel-averaged acceleration (fit-free).
    excitation = float(np.sqrt(np.mean(np.sum((d / G[:, None]) ** 2, axis=1))))
    bad = None
    if excitation < params.min_excitation_m_s2:
        bad = f"excitation {excitation:.3f} m/s² below {params.min_excitation_m_s2}"
    elif not np.isfinite(s) or s <= 0:
        bad = f"no positive scale fits (s = {s:.4g})"
    if bad is not None:
        out = _none(bad, K)
        return ScaleEstimate(out.scale, out.sigma, K, excitation, out.gravity, out.bias,
                             out.residual_rms_m, False, out.reason)
    resid = np.linalg.norm(A @ theta - d, axis=1)
    # Jackknife over blocks.
    span = c[-1] - c[0]
    nb = min(max(round(span / params.block_s), 2), 60)
    edges = np.linspace(c[0], c[-1] + 1e-9, nb + 1)
    block = np.clip(np.searchsorted(edges, c, side="right") - 1, 0, nb - 1)
    est = []
    for b in range(nb):
        keep = block != b
        if keep.sum() >= max(7, params.min_windows // 2):
            est.append(_irls(A[keep], d[keep], params.huber_k, iters=2)[0][0])
    est = np.asarray(est)
    sigma = float(np.sqrt((len(est) - 1) / len(est) * np.sum((est - est.mean()) ** 2))) if len(est) >= 2 else np.inf
    reason = ""
    if nb < params.min_blocks:
        reason = (f"{span:.1f} s of windows: too short to know the uncertainty "
                  f"(< {params.min_blocks} blocks of {params.block_s:g} s)")
    elif excitation < params.min_excitation_m_s2:
        reason = f"excitation {excitation:.3f} m/s² below {params.min_excitation_m_s2}"
    elif not np.isfinite(sigma) or sigma > params.max_sigma:
        reason = f"uncertainty {sigma:.4f} above {params.max_sigma}"
    return ScaleEstimate(s, sigma, K, excitation, theta[1:4] / s, theta[4:7] / s,
                         float(np.sqrt(np.mean(resid ** 2))), reason == "", reason)
