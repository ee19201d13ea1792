"""Post-hoc inertial gravity alignment (the paper's Motion Tracking C).

Vision is finished first; inertia is read only afterwards and never enters the bundle
adjustment. The gyro bias is taken from the visual rotations. Gravity is then propagated
through the whole IMU stream by a Kalman filter over (velocity, gravity, accelerometer
bias) in the visual frame: the accelerometer drives the velocity, its noise inflated by
| ‖a‖ − g | so that violent motion is trusted less, the (metric) visual trajectory's
velocities are the measurements, and a Rauch–Tung–Striebel pass smooths the whole stream.
The smoothed gravity gives one global rotation into a z-up world (yaw stays free).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
from threadpoolctl import threadpool_limits

from megovista_core.geometry.so3 import so3_exp, so3_log
from megovista_core.params import Params

GRAVITY = 9.81


@dataclass(frozen=True, kw_only=True)
class GravityParams(Params):
    """Attributes:
        accel_sigma: accelerometer noise driving the velocity at rest (m/s²).
        dynamic_scale: | ‖a‖ − g | (m/s²) at which that σ doubles.
        velocity_sigma: σ of the visual velocity measurements (m/s).
        velocity_window_s: Savitzky–Golay window for the visual velocities.
        bias_walk: m/s²/√s. bias_prior: σ of the accelerometer bias prior (m/s²).
        rate_hz: the filter runs on IMU samples averaged down to this rate.
    """

    accel_sigma: float = 0.05
    dynamic_scale: float = 0.5
    velocity_sigma: float = 0.01
    velocity_window_s: float = 0.2
    bias_walk: float = 1e-4
    bias_prior: float = 0.1
    rate_hz: float = 100.0


@dataclass
class GravityResult:
    """Attributes:
        world_from_visual: (3, 3) rotation into the z-up world.
        gravity_visual: (3,) unit gravity direction in the visual frame.
        gyro_bias: (3,) rad/s. accel_bias: (3,) m/s².
        gravity_norm: |g| estimated (m/s²), a consistency check on the metric scale.
        spread_deg: RMS angle of the filter's gravity over the second half of the stream
            about the smoothed estimate (a consistency check).
    """

    world_from_visual: NDArray
    gravity_visual: NDArray
    gyro_bias: NDArray
    accel_bias: NDArray
    gravity_norm: float
    spread_deg: float


def _average_down(t_ns: NDArray, x: NDArray, rate_hz: float) -> tuple[NDArray, NDArray]:
    """Bin-average samples to ``rate_hz``; returns (bin times (M,), means (M, D))."""
    dt = 1e9 / rate_hz
    bins = ((t_ns - t_ns[0]) // dt).astype(np.int64)
    n = int(bins[-1]) + 1
    counts = np.bincount(bins, minlength=n)
    keep = counts > 0
    tm = np.bincount(bins, weights=t_ns.astype(np.float64), minlength=n)[keep] / counts[keep]
    xm = np.stack([np.bincount(bins, weights=x[:, k], minlength=n)[keep] for k in range(x.shape[1])], 1)
    return tm, xm / counts[keep, None]


def gyro_bias_from_vision(frame_ns: NDArray, R_v_imu: NDArray, imu_ns: NDArray, gyro: NDArray) -> NDArray:
    """Median difference between the gyro and the visual angular rate (IMU frame), rad/s."""
    dt = np.diff(frame_ns) * 1e-9
    w_vis = so3_log(np.swapaxes(R_v_imu[:-1], 1, 2) @ R_v_imu[1:]) / dt[:, None]
    csum = np.concatenate([np.zeros((1, 3)), np.cumsum(gyro, axis=0)])
    lo = np.searchsorted(imu_ns, frame_ns[:-1])
    hi = np.searchsorted(imu_ns, frame_ns[1:])
    ok = hi > lo
    if not np.any(ok):
        return np.zeros(3)
    w_imu = (csum[hi[ok]] - csum[lo[ok]]) / (hi[ok] - lo[ok])[:, None]
    return np.median(w_imu - w_vis[ok], axis=0)


def propagate_rotations(imu_ns: NDArray, gyro: NDArray, frame_ns: NDArray, R_frames: NDArray) -> NDArray:
    """``R_visual_from_imu`` (N, 3, 3) at the IMU times: the previous frame's visual rotation
    propagated by the bias-corrected gyro."""
    j = np.clip(np.searchsorted(frame_ns, imu_ns, side="right") - 1, 0, len(frame_ns) - 1)
    out = np.empty((len(imu_ns), 3, 3))
    prev_j = -1
    R = np.eye(3)
    t_prev = 0
    for n in range(len(imu_ns)):
        if j[n] != prev_j:
            R = R_frames[j[n]].copy()
            t_prev = frame_ns[j[n]]
            prev_j = j[n]
        dt = (imu_ns[n] - t_prev) * 1e-9
        if dt > 0:
            R = R @ so3_exp(gyro[n] * dt)
            t_prev = imu_ns[n]
        out[n] = R
    return out


def visual_velocity(frame_ns: NDArray, R_v_rig: NDArray, p_v_rig: NDArray, imu_in_rig: NDArray,
                    window_s: float) -> NDArray:
    """Velocity (F, 3), m/s, of the IMU's origin in the visual frame: a Savitzky–Golay first
    derivative of the metric visual trajectory over ``window_s``."""
    from scipy.signal import savgol_filter

    p = p_v_rig + np.einsum("nij,j->ni", R_v_rig, imu_in_rig)
    if len(p) < 5:
        return np.zeros_like(p)
    dt = float(np.median(np.diff(frame_ns))) * 1e-9
    n = max(5, int(round(window_s / dt)) | 1)
    n = min(n, len(p) if len(p) % 2 == 1 else len(p) - 1)
    return savgol_filter(p, n, 3, deriv=1, delta=dt, axis=0, mode="interp")


def estimate_gravity(t_ns: NDArray, accel: NDArray, R_v_imu: NDArray, frame_ns: NDArray,
                     v_frames: NDArray, params: GravityParams) -> tuple[NDArray, NDArray, NDArray]:
    """Kalman filter + RTS smoother of gravity through the IMU stream.

    State ``x = (v, g, b)``: the IMU's velocity and gravity in the visual frame, and the
    accelerometer bias in the IMU frame; ``v ← v + dt (R_visual_from_imu (f − b) + g)``.

    Args:
        t_ns: (N,) IMU times. accel: (N, 3) m/s². R_v_imu: (N, 3, 3) at the IMU times.
        frame_ns: (F,) frame times. v_frames: (F, 3) visual velocities.
        params: noise model.

    Returns:
        (smoothed gravity in the visual frame (3,) m/s², accelerometer bias (3,),
        forward-filter gravity per filter step (M, 3)).
    """
    tm, fm = _average_down(t_ns, accel, params.rate_hz)
    idx = np.clip(np.searchsorted(t_ns, tm), 0, len(t_ns) - 1)
    Rm = R_v_imu[idx]
    M = len(tm)
    x = np.zeros(9)
    x[:3] = v_frames[0]
    x[3:6] = -(Rm[0] @ fm[0])
    P = np.diag([0.05**2] * 3 + [0.5**2] * 3 + [params.bias_prior**2] * 3)
    H = np.hstack([np.eye(3), np.zeros((3, 6))])
    R_meas = np.eye(3) * params.velocity_sigma**2
    meas_at = np.searchsorted(tm, frame_ns.astype(np.float64))
    meas = {int(k): v for k, v in zip(meas_at, v_frames) if 0 <= k < M}
    xs_f = np.zeros((M, 9))
    Ps_f = np.zeros((M, 9, 9))
    xs_p = np.zeros((M, 9))
    Ps_p = np.zeros((M, 9, 9))
    Fs = np.zeros((M, 9, 9))
    I9 = np.eye(9)
    for k in range(M):
        if k > 0:
            dt = (tm[k] - tm[k - 1]) * 1e-9
            R = Rm[k - 1]
            F = I9.copy()
            F[:3, 3:6] = np.eye(3) * dt
            F[:3, 6:9] = -R * dt
            dyn = abs(np.linalg.norm(fm[k - 1]) - GRAVITY)
            sa = params.accel_sigma * (1.0 + dyn / params.dynamic_scale)
            Q = np.zeros((9, 9))
            Q[:3, :3] = np.eye(3) * (sa * dt) ** 2
            Q[6:, 6:] = np.eye(3) * params.bias_walk**2 * dt
            x = F @ x
            x[:3] += dt * (R @ fm[k - 1])
            P = F @ P @ F.T + Q
            Fs[k] = F
        xs_p[k], Ps_p[k] = x, P
        if k in meas:
            S = H @ P @ H.T + R_meas
            K = P @ H.T @ np.linalg.inv(S)
            x = x + K @ (meas[k] - H @ x)
            P = (I9 - K @ H) @ P
        xs_f[k], Ps_f[k] = x, P
    xs = xs_f[-1].copy()
    for k in range(M - 2, -1, -1):
        C = Ps_f[k] @ Fs[k + 1].T @ np.linalg.inv(Ps_p[k + 1])
        xs = xs_f[k] + C @ (xs - xs_p[k + 1])
    return xs[3:6], xs[6:9], xs_f[:, 3:6]


def align_gravity(frame_ns: NDArray, R_v_rig: NDArray, p_v_rig: NDArray, imu_ns: NDArray, gyro: NDArray,
                  accel: NDArray, imu_from_rig, params: GravityParams = GravityParams()) -> GravityResult:
    """The rotation that takes the visual frame to a z-up world.

    Args:
        frame_ns: (F,) frame times. R_v_rig, p_v_rig: (F, 3, 3), (F, 3) visual
            ``visual_from_rig`` (metric).
        imu_ns: (N,) IMU times on the camera clock. gyro, accel: (N, 3).
        imu_from_rig: the IMU's mounting (Rigid3).
        params: filter settings.
    """
    R_v_imu = R_v_rig @ imu_from_rig.R.T
    inside = (imu_ns >= frame_ns[0]) & (imu_ns <= frame_ns[-1])
    imu_ns, gyro, accel = imu_ns[inside], gyro[inside], accel[inside]
    bg = gyro_bias_from_vision(frame_ns, R_v_imu, imu_ns, gyro)
    R_at = propagate_rotations(imu_ns, gyro - bg, frame_ns, R_v_imu)
    v = visual_velocity(frame_ns, R_v_rig, p_v_rig, imu_from_rig.inverse().t, params.velocity_window_s)
    with threadpool_limits(1):  # thousands of 9×9 products: BLAS threads only cost here
        g_v, b_a, g_track = estimate_gravity(imu_ns, accel, R_at, frame_ns, v, params)
    mean = g_v / np.linalg.norm(g_v)
    half = g_track[len(g_track) // 2:]
    u = half / np.linalg.norm(half, axis=1, keepdims=True)
    spread = float(np.degrees(np.sqrt(np.mean(np.arccos(np.clip(u @ mean, -1, 1)) ** 2))))
    down = np.array([0.0, 0.0, -1.0])
    axis = np.cross(mean, down)
    s, c = np.linalg.norm(axis), float(mean @ down)
    if s < 1e-12:
        R = np.eye(3) if c > 0 else np.diag([1.0, -1.0, -1.0])
    else:
        R = so3_exp(axis / s * np.arctan2(s, c))
    return GravityResult(R, mean, bg, b_a, float(np.linalg.norm(g_v)), spread)
