"""The rig calibration of DESIGN 4.1: cameras with ``cam_from_rig``, the IMU, JSON I/O.

The rig frame is the MID camera frame. Reading validates every key and raises an
:class:`~megovista_core.errors.InputError` naming the field and the rule it broke.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping

import numpy as np

from megovista_core.camera.kannala_brandt import MODEL_NAME, KannalaBrandt
from megovista_core.errors import InputError
from megovista_core.geometry.se3 import Rigid3

CAMERA_NAMES = ("mid", "left", "right")
CALIBRATION_FILE = "calibration.json"
FORMAT_VERSION = 1


@dataclass(frozen=True)
class CameraCalibration:
    """One camera of the rig.

    Attributes:
        name: ``mid``, ``left`` or ``right``.
        model: intrinsics (Kannala–Brandt).
        cam_from_rig: extrinsics; identity for ``mid``.
    """

    name: str
    model: KannalaBrandt
    cam_from_rig: Rigid3

    @property
    def rig_from_cam(self) -> Rigid3:
        return self.cam_from_rig.inverse()

    @property
    def center_in_rig(self) -> np.ndarray:
        """Optical centre in the rig frame, metres."""
        return self.cam_from_rig.inverse().t


@dataclass(frozen=True)
class RigCalibration:
    """A factory calibration.

    Attributes:
        cameras: name -> camera, ``mid`` first.
        imu_from_rig: IMU extrinsics (``None`` for a rig without an IMU).
        time_offset_ns: added to IMU timestamps to put them on the camera clock.
        rig_frame: always ``mid``.
        extra: further top-level keys (JSON values), kept through ``from_dict``/``to_dict``;
            e.g. ``imu_noise`` from a Kalibr import.
    """

    cameras: dict[str, CameraCalibration]
    imu_from_rig: Rigid3 | None = None
    time_offset_ns: int = 0
    rig_frame: str = "mid"
    extra: dict[str, Any] = field(default_factory=dict)

    @property
    def names(self) -> list[str]:
        return [n for n in CAMERA_NAMES if n in self.cameras]

    @property
    def mid(self) -> CameraCalibration:
        return self.cameras["mid"]

    def __getitem__(self, name: str) -> CameraCalibration:
        return self.cameras[name]

    def stereo_partners(self) -> list[str]:
        """Side cameras present (``left``, ``right``)."""
        return [n for n in ("left", "right") if n in self.cameras]

    def cam_from_cam(self, dst: str, src: str) -> Rigid3:
        """``dst_from_src`` between two cameras of the rig."""
        return self.cameras[dst].cam_from_rig @ self.cameras[src].cam_from_rig.inverse()

    # ------------------------------------------------------------------ JSON
    def to_dict(self) -> dict[str, Any]:
        cams = {}
        for n in self.names:
            c = self.cameras[n]
            d = c.model.to_dict()
            d["cam_from_rig"] = c.cam_from_rig.to_dict()
            cams[n] = d
        out: dict[str, Any] = {"format_version": FORMAT_VERSION, "cameras": cams}
        if self.imu_from_rig is not None:
            out["imu"] = {"imu_from_rig": self.imu_from_rig.to_dict(),
                          "time_offset_ns": int(self.time_offset_ns)}
        out["rig_frame"] = self.rig_frame
        # Unknown top-level keys read by from_dict (e.g. imu_noise) are written back.
        for key, value in self.extra.items():
            out.setdefault(key, value)
        return out

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), indent=2)

    def write(self, path: str | Path) -> None:
        Path(path).write_text(self.to_json())

    @staticmethod
    def from_json(text: str | bytes, source: str = CALIBRATION_FILE) -> "RigCalibration":
        try:
            d = json.loads(text)
        except (ValueError, UnicodeDecodeError) as e:
            raise InputError(f"calibration is not valid JSON: {e}", topic=source,
                             rule="calibration must be a JSON object") from None
        return RigCalibration.from_dict(d, source=source)

    @staticmethod
    def read(path: str | Path) -> "RigCalibration":
        p = Path(path)
        return RigCalibration.from_json(p.read_bytes(), source=str(p))

    @staticmethod
    def from_dict(d: Any, source: str = CALIBRATION_FILE) -> "RigCalibration":
        """Parse and validate a calibration dictionary (DESIGN 4.1).

        Raises:
            InputError: naming the field and the rule on any violation.
        """
        def fail(fieldname: str, rule: str, msg: str | None = None) -> InputError:
            return InputError(msg or f"invalid calibration field {fieldname}", topic=source,
                              field=fieldname, rule=rule)

        if not isinstance(d, Mapping):
            raise fail("(root)", "calibration must be a JSON object")
        for key in ("format_version", "cameras", "rig_frame"):
            if key not in d:
                raise fail(key, "required key missing", f"calibration has no '{key}'")
        fv = d["format_version"]
        if not isinstance(fv, int) or isinstance(fv, bool) or fv != FORMAT_VERSION:
            raise fail("format_version", f"must be {FORMAT_VERSION}",
                       f"unsupported calibration format_version {d['format_version']!r}")
        if d["rig_frame"] != "mid":
            raise fail("rig_frame", "must be 'mid'", f"rig_frame is {d['rig_frame']!r}")
        cams_in = d["cameras"]
        if not isinstance(cams_in, Mapping):
            raise fail("cameras", "must be an object of camera name -> camera")
        unknown = [n for n in cams_in if n not in CAMERA_NAMES]
        if unknown:
            raise fail(f"cameras.{unknown[0]}", f"camera names are {', '.join(CAMERA_NAMES)}",
                       f"unknown camera {unknown[0]!r}")
        if "mid" not in cams_in:
            raise fail("cameras.mid", "the rig needs a mid camera", "calibration has no mid camera")
        if not any(n in cams_in for n in ("left", "right")):
            raise fail("cameras", "the rig needs mid and at least one of left, right",
                       "calibration has only one camera")
        cameras: dict[str, CameraCalibration] = {}
        for name in CAMERA_NAMES:
            if name not in cams_in:
                continue
            cameras[name] = _parse_camera(name, cams_in[name], fail)
        mid_pose = cameras["mid"].cam_from_rig
        if (np.abs(mid_pose.R - np.eye(3)).max() > 1e-9 or np.abs(mid_pose.t).max() > 1e-9):
            raise fail("cameras.mid.cam_from_rig", "mid's cam_from_rig is identity",
                       "the rig frame is the mid camera frame, but mid's cam_from_rig is not identity")
        imu = None
        offset = 0
        if "imu" in d and d["imu"] is not None:
            imu_d = d["imu"]
            if not isinstance(imu_d, Mapping) or "imu_from_rig" not in imu_d:
                raise fail("imu.imu_from_rig", "required key missing", "imu has no imu_from_rig")
            imu = _parse_pose(imu_d["imu_from_rig"], "imu.imu_from_rig", fail)
            offset = imu_d.get("time_offset_ns", 0)
            if not isinstance(offset, int) or isinstance(offset, bool):
                raise fail("imu.time_offset_ns", "must be an integer (nanoseconds)")
        known = {"format_version", "cameras", "imu", "rig_frame"}
        extra = {k: v for k, v in d.items() if k not in known}
        return RigCalibration(cameras, imu, int(offset), "mid", extra)


def _number(v: Any) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


def _parse_pose(p: Any, where: str, fail: Any) -> Rigid3:
    if not isinstance(p, Mapping):
        raise fail(where, "must be {qvec_wxyz: [4], tvec: [3]}")
    for key, n in (("qvec_wxyz", 4), ("tvec", 3)):
        v = p.get(key)
        if not isinstance(v, list) or len(v) != n or not all(_number(x) for x in v):
            raise fail(f"{where}.{key}", f"must be a list of {n} finite numbers")
    q = np.asarray(p["qvec_wxyz"], dtype=np.float64)
    if abs(np.linalg.norm(q) - 1.0) > 1e-3:
        raise fail(f"{where}.qvec_wxyz", "must be a unit quaternion (w, x, y, z)")
    return Rigid3.from_qvec_tvec(q, p["tvec"])


def _parse_camera(name: str, c: Any, fail: Any) -> CameraCalibration:
    where = f"cameras.{name}"
    if not isinstance(c, Mapping):
        raise fail(where, "must be an object")
    for key in ("model", "width", "height", "fx", "fy", "cx", "cy", "k", "cam_from_rig"):
        if key not in c:
            raise fail(f"{where}.{key}", "required key missing", f"camera {name} has no '{key}'")
    if c["model"] != MODEL_NAME:
        raise fail(f"{where}.model", f"must be {MODEL_NAME}", f"camera {name} model is {c['model']!r}")
    for key in ("width", "height"):
        if not isinstance(c[key], int) or isinstance(c[key], bool) or c[key] <= 0:
            raise fail(f"{where}.{key}", "must be a positive integer")
    for key in ("fx", "fy"):
        if not _number(c[key]) or c[key] <= 0:
            raise fail(f"{where}.{key}", "must be a positive number (pixels)")
    for key in ("cx", "cy"):
        if not _number(c[key]):
            raise fail(f"{where}.{key}", "must be a finite number (pixels)")
    k = c["k"]
    if not isinstance(k, list) or len(k) != 4 or not all(_number(x) for x in k):
        raise fail(f"{where}.k", "must be a list of 4 finite numbers [k1, k2, k3, k4]")
    model = KannalaBrandt.from_dict(c)
    pose = _parse_pose(c["cam_from_rig"], f"{where}.cam_from_rig", fail)
    return CameraCalibration(name, model, pose)
