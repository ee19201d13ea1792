"""Kalibr calibration files <-> :class:`~megovista_core.camera.rig.RigCalibration`.

Kalibr writes ``camchain.yaml`` (cameras only) and ``camchain-imucam.yaml`` (cameras plus the
IMU). Each camera ``camN`` holds::

    camera_model: pinhole            # only pinhole + equidistant is our KANNALA_BRANDT4
    distortion_model: equidistant
    distortion_coeffs: [k1, k2, k3, k4]
    intrinsics: [fu, fv, pu, pv]     # pixels
    resolution: [width, height]      # pixels
    T_cn_cnm1: 4x4                   # camN from cam(N-1), metres (N >= 1)
    T_cam_imu: 4x4                   # camN from imu (imucam file only)
    timeshift_cam_imu: s             # t_imu = t_cam + shift, seconds (imucam file only)

Kalibr's ``equidistant`` model is OpenCV's fisheye model, i.e. exactly our Kannala–Brandt
``r(θ) = θ (1 + k1 θ² + k2 θ⁴ + k3 θ⁶ + k4 θ⁸)``, and Kalibr, like us, puts pixel centres at
integer coordinates, so intrinsics carry over unchanged.

Mapping: ``cam0`` is the rig (MID) frame; ``camN``'s ``cam_from_rig`` is the chained product
``T_cn_cnm1 · ... · T_c1_c0``; ``imu_from_rig = inverse(T_cam0_imu)``; our ``time_offset_ns``
(added to IMU timestamps to put them on the camera clock) is ``round(-timeshift_cam_imu · 1e9)``.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np
import yaml

from megovista_core.camera.kannala_brandt import KannalaBrandt
from megovista_core.camera.rig import CAMERA_NAMES, CameraCalibration, RigCalibration
from megovista_core.errors import InputError
from megovista_core.geometry.se3 import Rigid3

#: Kalibr imu.yaml keys returned in ``RigCalibration.extra["imu_noise"]`` (SI units:
#: m/s²/√Hz, m/s³/√Hz, rad/s/√Hz, rad/s²/√Hz, Hz).
IMU_NOISE_KEYS = ("accelerometer_noise_density", "accelerometer_random_walk",
                  "gyroscope_noise_density", "gyroscope_random_walk")
IMU_OPTIONAL_KEYS = ("update_rate",)

_ROT_TOL = 1e-4     # orthonormality / consistency tolerance on rotations (unitless, ~rad)
_TRANS_TOL = 1e-4   # consistency tolerance on translations, metres


def _number(v: Any) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


def _load_yaml(path: Path) -> Any:
    try:
        text = path.read_text()
    except OSError as e:
        raise InputError(f"cannot read Kalibr file: {e}", topic=str(path),
                         rule="file must exist and be readable") from None
    try:
        return yaml.safe_load(text)
    except yaml.YAMLError as e:
        raise InputError(f"Kalibr file is not valid YAML: {e}", topic=str(path),
                         rule="file must be YAML") from None


def _matrix(v: Any, where: str, src: str) -> Rigid3:
    """Validate a 4x4 rigid transform given as nested lists."""
    def fail(rule: str) -> InputError:
        return InputError(f"malformed transform {where}", topic=src, field=where, rule=rule)

    if (not isinstance(v, list) or len(v) != 4
            or not all(isinstance(row, list) and len(row) == 4 for row in v)):
        raise fail("must be a 4x4 matrix (list of 4 rows of 4 numbers)")
    if not all(_number(x) for row in v for x in row):
        raise fail("must contain only finite numbers")
    T = np.asarray(v, dtype=np.float64)
    if np.abs(T[3] - np.array([0.0, 0.0, 0.0, 1.0])).max() > 1e-9:
        raise fail("last row must be [0, 0, 0, 1]")
    R = T[:3, :3]
    if np.abs(R.T @ R - np.eye(3)).max() > _ROT_TOL or np.linalg.det(R) <= 0:
        raise fail("upper-left 3x3 must be a rotation (orthonormal, det +1)")
    return Rigid3.from_matrix(T)


def _numbers(c: Mapping[str, Any], key: str, n: int, where: str, src: str) -> list[float]:
    v = c.get(key)
    if not isinstance(v, list) or len(v) != n or not all(_number(x) for x in v):
        raise InputError(f"camera {where} has a bad '{key}'", topic=src, field=f"{where}.{key}",
                         rule=f"must be a list of {n} finite numbers")
    return [float(x) for x in v]


def _camera_keys(d: Mapping[str, Any], src: str) -> list[str]:
    keys = sorted((k for k in d if isinstance(k, str) and k.startswith("cam")
                   and k[3:].isdigit()), key=lambda k: int(k[3:]))
    for i, k in enumerate(keys):
        if k != f"cam{i}":
            raise InputError(f"Kalibr cameras are not numbered cam0..cam{len(keys) - 1}",
                             topic=src, field=f"cam{i}", rule="cameras are cam0, cam1, ... in order")
    if len(keys) < 2:
        raise InputError("Kalibr camchain has fewer than 2 cameras", topic=src,
                         field="cam1" if keys else "cam0",
                         rule="the rig needs mid and at least one of left, right")
    return keys


def _parse_model(c: Any, where: str, src: str) -> KannalaBrandt:
    if not isinstance(c, Mapping):
        raise InputError(f"camera {where} is not a mapping", topic=src, field=where,
                         rule="must be a mapping")
    if c.get("camera_model") != "pinhole":
        raise InputError(f"camera {where} model is {c.get('camera_model')!r}", topic=src,
                         field=f"{where}.camera_model",
                         rule="must be 'pinhole' (with distortion_model 'equidistant')")
    if c.get("distortion_model") != "equidistant":
        raise InputError(f"camera {where} distortion model is {c.get('distortion_model')!r}",
                         topic=src, field=f"{where}.distortion_model",
                         rule="must be 'equidistant' (Kannala–Brandt / OpenCV fisheye)")
    fu, fv, pu, pv = _numbers(c, "intrinsics", 4, where, src)
    if fu <= 0 or fv <= 0:
        raise InputError(f"camera {where} has non-positive focal length", topic=src,
                         field=f"{where}.intrinsics", rule="fu, fv must be positive")
    k = _numbers(c, "distortion_coeffs", 4, where, src)
    res = c.get("resolution")
    if (not isinstance(res, list) or len(res) != 2
            or not all(isinstance(x, int) and not isinstance(x, bool) and x > 0 for x in res)):
        raise InputError(f"camera {where} has a bad 'resolution'", topic=src,
                         field=f"{where}.resolution", rule="must be [width, height], positive integers")
    return KannalaBrandt(res[0], res[1], fu, fv, pu, pv, np.asarray(k))


def _parse_imu_noise(path: Path) -> dict[str, float]:
    src = str(path)
    d = _load_yaml(path)
    if isinstance(d, Mapping) and "imu0" in d and isinstance(d["imu0"], Mapping):
        d = d["imu0"]
    if not isinstance(d, Mapping):
        raise InputError("Kalibr imu.yaml is not a mapping", topic=src, field="(root)",
                         rule="must be a mapping")
    out: dict[str, float] = {}
    for key in IMU_NOISE_KEYS + IMU_OPTIONAL_KEYS:
        if key not in d:
            if key in IMU_OPTIONAL_KEYS:
                continue
            raise InputError(f"Kalibr imu.yaml has no '{key}'", topic=src, field=key,
                             rule="required key missing")
        v = d[key]
        if not _number(v) or v < 0:
            raise InputError(f"Kalibr imu.yaml '{key}' is {v!r}", topic=src, field=key,
                             rule="must be a non-negative finite number")
        out[key] = float(v)
    return out


def import_kalibr_camchain(camchain_path: str | Path, imu_path: str | Path | None = None,
                           names: Sequence[str] = ("mid", "left", "right")) -> RigCalibration:
    """Read a Kalibr ``camchain.yaml`` / ``camchain-imucam.yaml`` as a rig calibration.

    Args:
        camchain_path: Kalibr camera chain; with ``T_cam_imu`` on ``cam0`` it also gives the IMU.
        imu_path: optional Kalibr ``imu.yaml``; its noise densities and random walks (and
            ``update_rate`` if present) go to ``extra["imu_noise"]``.
        names: our camera name for ``cam0``, ``cam1``, ...; the first must be ``mid``.

    Returns:
        The calibration; ``mid`` (``cam0``) is the rig frame. When the cameras' timeshifts
        differ, ``cam0``'s is used and all are kept in ``extra["timeshift_cam_imu_s"]``.

    Raises:
        InputError: naming the file and the field, for an unsupported camera or distortion
            model, fewer than 2 cameras, a malformed matrix or inconsistent IMU extrinsics.
    """
    path = Path(camchain_path)
    src = str(path)
    names = tuple(names)
    if (not names or names[0] != "mid" or len(set(names)) != len(names)
            or any(n not in CAMERA_NAMES for n in names)):
        raise InputError(f"bad camera names {names!r}", topic=src, field="names",
                         rule=f"unique names from {', '.join(CAMERA_NAMES)}, mid first")
    d = _load_yaml(path)
    if not isinstance(d, Mapping):
        raise InputError("Kalibr camchain is not a mapping of cam0, cam1, ...", topic=src,
                         field="(root)", rule="must be a mapping")
    keys = _camera_keys(d, src)
    if len(keys) > len(names):
        raise InputError(f"Kalibr camchain has {len(keys)} cameras but only {len(names)} names",
                         topic=src, field=keys[len(names)], rule="one name per camera")

    cameras: dict[str, CameraCalibration] = {}
    cam_from_rig = Rigid3.identity()
    for i, key in enumerate(keys):
        c = d[key]
        model = _parse_model(c, key, src)
        if i > 0:
            if "T_cn_cnm1" not in c:
                raise InputError(f"camera {key} has no 'T_cn_cnm1'", topic=src,
                                 field=f"{key}.T_cn_cnm1", rule="required key missing")
            cam_from_rig = _matrix(c["T_cn_cnm1"], f"{key}.T_cn_cnm1", src) @ cam_from_rig
        cameras[names[i]] = CameraCalibration(names[i], model, cam_from_rig)

    imu_from_rig: Rigid3 | None = None
    offset_ns = 0
    extra: dict[str, Any] = {}
    with_imu = [k for k in keys if "T_cam_imu" in d[k]]
    if with_imu:
        if "T_cam_imu" not in d["cam0"]:
            raise InputError("cam0 has no 'T_cam_imu' while other cameras do", topic=src,
                             field="cam0.T_cam_imu", rule="the rig camera carries the IMU extrinsics")
        cam0_from_imu = _matrix(d["cam0"]["T_cam_imu"], "cam0.T_cam_imu", src)
        imu_from_rig = cam0_from_imu.inverse()
        shifts: dict[str, float] = {}
        for i, key in enumerate(keys):
            c = d[key]
            if key != "cam0" and "T_cam_imu" in c:
                got = _matrix(c["T_cam_imu"], f"{key}.T_cam_imu", src)
                want = cameras[names[i]].cam_from_rig @ cam0_from_imu
                if (np.abs(got.R - want.R).max() > _ROT_TOL
                        or np.abs(got.t - want.t).max() > _TRANS_TOL):
                    raise InputError(f"{key}.T_cam_imu disagrees with the T_cn_cnm1 chain",
                                     topic=src, field=f"{key}.T_cam_imu",
                                     rule="T_cam_imu must equal T_cn_c0 · T_c0_imu")
            if "timeshift_cam_imu" in c:
                v = c["timeshift_cam_imu"]
                if not _number(v):
                    raise InputError(f"{key}.timeshift_cam_imu is {v!r}", topic=src,
                                     field=f"{key}.timeshift_cam_imu",
                                     rule="must be a finite number (seconds)")
                shifts[names[i]] = float(v)
        shift0 = shifts.get("mid", 0.0)
        offset_ns = int(round(-shift0 * 1e9))
        if len(set(shifts.values())) > 1:
            extra["timeshift_cam_imu_s"] = shifts
    if imu_path is not None:
        extra["imu_noise"] = _parse_imu_noise(Path(imu_path))
    return RigCalibration(cameras, imu_from_rig, offset_ns, "mid", extra)


def _rows(T: Rigid3) -> list[list[float]]:
    return [[float(x) for x in row] for row in T.matrix()]


def export_kalibr_camchain(calib: RigCalibration, path: str | Path,
                           imu_path: str | Path | None = None) -> None:
    """Write a rig calibration as a Kalibr camchain (the imucam form when it has an IMU).

    Cameras are written in the order ``calib.names`` (mid first) as ``cam0, cam1, ...``;
    :func:`import_kalibr_camchain` with the same names reads it back.

    Args:
        calib: the calibration.
        path: output ``camchain.yaml`` (``camchain-imucam.yaml`` when ``calib`` has an IMU).
        imu_path: if given and ``calib.extra["imu_noise"]`` exists, a Kalibr ``imu.yaml``
            with those values is written there.
    """
    out: dict[str, Any] = {}
    names = calib.names
    for i, name in enumerate(names):
        cam = calib.cameras[name]
        m = cam.model
        c: dict[str, Any] = {
            "camera_model": "pinhole",
            "distortion_model": "equidistant",
            "distortion_coeffs": [float(x) for x in m.k],
            "intrinsics": [m.fx, m.fy, m.cx, m.cy],
            "resolution": [m.width, m.height],
            "rostopic": f"/cam/{name}",
        }
        if i > 0:
            c["T_cn_cnm1"] = _rows(calib.cam_from_cam(name, names[i - 1]))
        if calib.imu_from_rig is not None:
            c["T_cam_imu"] = _rows(cam.cam_from_rig @ calib.imu_from_rig.inverse())
            c["timeshift_cam_imu"] = -int(calib.time_offset_ns) / 1e9
        out[f"cam{i}"] = c
    Path(path).write_text(yaml.safe_dump(out, default_flow_style=None, sort_keys=False))
    noise = calib.extra.get("imu_noise")
    if imu_path is not None and noise:
        imu = {"rostopic": "/imu", **{k: float(v) for k, v in noise.items()}}
        Path(imu_path).write_text(yaml.safe_dump(imu, sort_keys=False))
