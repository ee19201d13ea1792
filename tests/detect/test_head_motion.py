"""The camera's turn between frames from the gyroscope (megovista_core.detect.head_motion)."""

from __future__ import annotations

import numpy as np

from megovista_core.detect.head_motion import camera_turns
from megovista_core.geometry.so3 import so3_exp


def test_a_steady_turn_rotates_world_directions_the_other_way() -> None:
    frames = np.array([0, 50_000_000, 100_000_000], np.int64)          # 20 fps
    imu_ns = np.arange(-10_000_000, 120_000_000, 2_000_000)            # 500 Hz
    w_imu = np.tile([0.0, 1.0, 0.0], (len(imu_ns), 1))                 # 1 rad/s about the IMU's y
    imu_from_cam = so3_exp(np.array([0.3, -0.2, 0.5]))
    turns = camera_turns(frames, imu_ns, w_imu, imu_from_cam)
    assert turns.shape == (3, 3, 3)
    np.testing.assert_allclose(turns[0], np.eye(3))
    # the camera turned by 0.05 rad about its own axis imu_from_cam^T · y: directions turn back
    axis_cam = imu_from_cam.T @ np.array([0.0, 1.0, 0.0])
    expect = so3_exp(-0.05 * axis_cam)
    np.testing.assert_allclose(turns[1], expect, atol=1e-9)
    np.testing.assert_allclose(turns[2], expect, atol=1e-9)
    # a world-fixed direction straight ahead moves opposite the turn in the image
    d = turns[1] @ np.array([0.0, 0.0, 1.0])
    assert np.isclose(np.linalg.norm(d), 1.0) and not np.allclose(d, [0.0, 0.0, 1.0])


def test_no_gyro_means_no_turn() -> None:
    turns = camera_turns(np.array([0, 10, 20]), np.zeros(0, np.int64), np.zeros((0, 3)), np.eye(3))
    np.testing.assert_allclose(turns, np.tile(np.eye(3), (3, 1, 1)))


def test_the_recordings_gyroscope_gives_the_true_turn_of_mid(tiny_episode) -> None:
    """On a simulated recording: MID's turn between frames from its IMU against the truth."""
    from megovista_core.detect.stage import recording_turns
    from megovista_core.labels.trajectory import read_tum
    from megovista_core.recording.reader import Recording

    with Recording(tiny_episode / "recording.mcap") as rec:
        turns = recording_turns(rec)
        ts = rec.frame_timestamps_ns
    assert turns is not None and turns.shape == (len(ts), 3, 3)
    truth = read_tum(tiny_episode / "truth" / "world_from_rig.tum")
    assert np.array_equal(truth.timestamps_ns, ts)
    errs, turned = [], []
    for f in range(1, len(ts)):
        expect = truth.R[f].T @ truth.R[f - 1]                       # rig_now_from_rig_prev
        errs.append(np.degrees(np.arccos(np.clip((np.trace(expect.T @ turns[f]) - 1) / 2, -1, 1))))
        turned.append(np.degrees(np.arccos(np.clip((np.trace(expect) - 1) / 2, -1, 1))))
    # the head turns by a fraction of a degree to degrees per frame; the gyro's answer is far closer
    assert np.median(turned) > 0.1
    assert np.median(errs) < 0.1 * np.median(turned), (np.median(errs), np.median(turned))
