"""Keyframe nomination by inertia and verification by vision."""

from __future__ import annotations

import numpy as np

from megovista_core.head.keyframes import KeyframeParams, gyro_rotation_angles, select_keyframes


def _textured(shift: float, size: int = 160) -> np.ndarray:
    rng = np.random.default_rng(0)
    base = (rng.random((size, 3 * size)) * 255).astype(np.uint8)
    import cv2

    base = cv2.GaussianBlur(base, (0, 0), 2.0)
    base = cv2.normalize(base, None, 0, 255, cv2.NORM_MINMAX)
    x0 = int(round(shift))
    return np.ascontiguousarray(base[:, x0:x0 + size])


def test_fast_turn_nominates_and_static_is_rejected() -> None:
    fps, n = 60.0, 180
    ts = (np.arange(n) / fps * 1e9).astype(np.int64)
    imu_t = (np.arange(0, n / fps, 1 / 500) * 1e9).astype(np.int64)
    gyro = np.zeros((len(imu_t), 3))
    accel = np.tile([0.0, 0.0, 9.81], (len(imu_t), 1))
    turning = (imu_t >= 0.5e9) & (imu_t < 1.0e9)
    gyro[turning, 1] = np.radians(120.0)          # a fast turn in the second half-second
    # The image follows the turn: 4 px per frame while turning, still otherwise.
    shift = np.zeros(n)
    for i in range(1, n):
        shift[i] = shift[i - 1] + (4.0 if 30 <= i < 60 else 0.0)
    frames = [_textured(s) for s in shift]
    mask = np.full(frames[0].shape, 255, np.uint8)
    sel = select_keyframes(lambda i: frames[i], ts, (imu_t, gyro, accel), mask, KeyframeParams())
    kf = np.array(sel.indices)
    during = kf[(kf >= 30) & (kf < 62)]
    assert len(during) >= 4                     # 60° in 0.5 s at 12° per keyframe
    assert sel.rejected_static >= 1             # the still stretches nominate by time only
    assert kf[0] == 0 and kf[-1] == n - 1


def test_gyro_integration_between_frames() -> None:
    ts = (np.arange(5) / 10 * 1e9).astype(np.int64)
    imu_t = (np.arange(0, 0.5, 1 / 1000) * 1e9).astype(np.int64)
    gyro = np.tile([0.0, 0.0, 1.0], (len(imu_t), 1))
    dR = gyro_rotation_angles(imu_t, gyro, ts)
    from megovista_core.geometry.so3 import so3_log

    angles = np.linalg.norm(so3_log(dR), axis=1)
    assert np.allclose(angles[1:], 0.1, atol=2e-3)
