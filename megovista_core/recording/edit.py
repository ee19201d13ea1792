"""Copies of a recording with one part replaced (a re-calibrated rig, a dropped IMU).

Images are copied as encoded bytes (no re-encoding), in order, with the IMU interleaved, so
a copy differs from its source only in what was asked.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from megovista_core.camera.rig import RigCalibration
from megovista_core.recording.reader import Recording
from megovista_core.recording.writer import RecordingWriter


def copy_recording(src: str | Path, dst: str | Path, calibration: RigCalibration | None = None,
                   drop_imu: bool = False) -> Path:
    """Copy ``src`` to ``dst`` with a new calibration and/or without the IMU.

    Args:
        src: source recording.
        dst: the copy (overwritten).
        calibration: the calibration to write instead of the source's (same cameras).
        drop_imu: leave the ``/imu`` topic out (and the calibration's IMU block).

    Returns:
        ``dst``.
    """
    dst = Path(dst)
    with Recording(src) as rec:
        calib = calibration or rec.calibration
        if drop_imu and calib.imu_from_rig is not None:
            calib = RigCalibration(calib.cameras, None, 0, calib.rig_frame, calib.extra)
        imu = None if drop_imu else rec.imu()
        fmt = rec.frame(0).image_format(rec.camera_names[0])
        meta = dict(rec.metadata)
        with RecordingWriter(dst, calib, meta, image_format=fmt) as w:
            pos = 0
            for frame in rec.iter_frames():
                if imu is not None:
                    end = int(np.searchsorted(imu.timestamps_ns, frame.timestamp_ns, side="right"))
                    if end > pos:
                        w.write_imu(imu.timestamps_ns[pos:end], imu.angular_velocity[pos:end],
                                    imu.linear_acceleration[pos:end])
                        pos = end
                w.write_frame(frame.sequence, frame.timestamp_ns, {c: frame.encoded(c) for c in frame.cameras})
            if imu is not None and pos < len(imu):
                w.write_imu(imu.timestamps_ns[pos:], imu.angular_velocity[pos:], imu.linear_acceleration[pos:])
    return dst


def scale_baselines(calib: RigCalibration, factor: float) -> RigCalibration:
    """The calibration with every camera's offset from MID scaled (a wrong baseline)."""
    from megovista_core.camera.rig import CameraCalibration
    from megovista_core.geometry.se3 import Rigid3

    cams = {}
    for name, c in calib.cameras.items():
        rig_from_cam = c.cam_from_rig.inverse()
        scaled = Rigid3(rig_from_cam.R, rig_from_cam.t * factor)
        cams[name] = CameraCalibration(name, c.model, scaled.inverse())
    return RigCalibration(cams, calib.imu_from_rig, calib.time_offset_ns, calib.rig_frame, calib.extra)
