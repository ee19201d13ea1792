"""The files of an ASL / EuRoC MAV folder (also TUM-VI's EuRoC export).

Layout (``mav0/`` or its parent may be given)::

    mav0/cam0/data.csv          #timestamp [ns],filename
    mav0/cam0/data/*.png        8- or 16-bit images
    mav0/cam0/sensor.yaml       T_BS (body_from_sensor, 4×4 row-major), resolution,
                                camera_model: pinhole, intrinsics [fu, fv, cu, cv],
                                distortion_model: radial-tangential | equidistant | none,
                                distortion_coefficients
    mav0/imu0/data.csv          #timestamp [ns],w_RS_S_x..z [rad/s],a_RS_S_x..z [m/s²]
    mav0/imu0/sensor.yaml       T_BS
    mav0/state_groundtruth_estimate0/data.csv   #timestamp, p_RS_R xyz [m], q_RS wxyz, ...
    mav0/mocap0/data.csv, mav0/vicon0/data.csv  the same first 8 columns (+ sensor.yaml T_BS)

EuRoC's YAML files start with an OpenCV ``%YAML:1.0`` directive that PyYAML rejects; it is
skipped. Every failure raises :class:`~megovista_core.errors.InputError` naming the file.
"""

from __future__ import annotations

import csv
import math
from pathlib import Path
from typing import Any, Mapping

import numpy as np
import yaml
from numpy.typing import NDArray

from megovista_core.camera.kannala_brandt import KannalaBrandt
from megovista_core.errors import InputError
from megovista_core.geometry.se3 import Rigid3
from megovista_core.geometry.so3 import quat_wxyz_to_matrix
from megovista_core.importers.source_cameras import PinholeRadtan
from megovista_core.labels.trajectory import PoseTrajectory

_ROT_TOL = 1e-4


def mav_root(src: Path) -> Path:
    """The ``mav0`` folder of an ASL dataset given either it or its parent.

    Raises:
        InputError: neither holds ``cam0``.
    """
    src = Path(src)
    for cand in (src, src / "mav0"):
        if (cand / "cam0").is_dir():
            return cand
    raise InputError(f"{src} is not an ASL/EuRoC folder (no cam0/ in it or in mav0/)",
                     topic=str(src), field="mav0/cam0", rule="ASL layout: mav0/cam0/data.csv")


def read_yaml(path: Path) -> dict[str, Any]:
    """A sensor YAML file (an OpenCV ``%YAML:1.0`` first line is skipped).

    Raises:
        InputError: unreadable, not YAML, or not a mapping.
    """
    try:
        text = Path(path).read_text()
    except OSError as e:
        raise InputError(f"cannot read {path}: {e}", topic=str(path),
                         rule="file must exist and be readable") from None
    lines = [ln for ln in text.splitlines() if not ln.lstrip().startswith("%")]
    try:
        d = yaml.safe_load("\n".join(lines))
    except yaml.YAMLError as e:
        raise InputError(f"{path} is not valid YAML: {e}", topic=str(path),
                         rule="file must be YAML") from None
    if not isinstance(d, Mapping):
        raise InputError(f"{path} is not a YAML mapping", topic=str(path), field="(root)",
                         rule="must be a mapping")
    return dict(d)


def _number(v: Any) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


def read_t_bs(d: Mapping[str, Any], src: str) -> Rigid3 | None:
    """``T_BS`` (body_from_sensor) of a sensor YAML, or None when absent.

    Raises:
        InputError: a malformed matrix (not 4×4 rigid with last row [0, 0, 0, 1]).
    """
    if "T_BS" not in d:
        return None
    t = d["T_BS"]
    data = t.get("data") if isinstance(t, Mapping) else t
    if isinstance(data, list) and len(data) == 4 and all(isinstance(r, list) for r in data):
        data = [x for r in data for x in r]
    if not isinstance(data, list) or len(data) != 16 or not all(_number(x) for x in data):
        raise InputError(f"{src}: T_BS must hold 16 numbers", topic=src, field="T_BS.data",
                         rule="4x4 row-major body_from_sensor")
    T = np.asarray(data, dtype=np.float64).reshape(4, 4)
    R = T[:3, :3]
    if (np.abs(T[3] - [0, 0, 0, 1]).max() > 1e-9 or np.abs(R.T @ R - np.eye(3)).max() > _ROT_TOL
            or np.linalg.det(R) <= 0):
        raise InputError(f"{src}: T_BS is not a rigid transform", topic=src, field="T_BS.data",
                         rule="rotation orthonormal with det +1, last row [0, 0, 0, 1]")
    return Rigid3.from_matrix(T)


def camera_model(d: Mapping[str, Any], src: str) -> KannalaBrandt | PinholeRadtan | None:
    """The camera model of a camera ``sensor.yaml`` (None when it has no intrinsics).

    Raises:
        InputError: an unsupported camera or distortion model, or malformed values.
    """
    if "intrinsics" not in d:
        return None
    cm = d.get("camera_model", "pinhole")
    if cm != "pinhole":
        raise InputError(f"{src}: camera_model {cm!r} is not supported", topic=src,
                         field="camera_model", rule="pinhole (with radial-tangential, "
                         "equidistant or no distortion); pass a Kalibr --calibration otherwise")
    intr = d.get("intrinsics")
    if not isinstance(intr, list) or len(intr) != 4 or not all(_number(x) for x in intr):
        raise InputError(f"{src}: bad intrinsics", topic=src, field="intrinsics",
                         rule="[fu, fv, cu, cv], 4 finite numbers (pixels)")
    if intr[0] <= 0 or intr[1] <= 0:
        raise InputError(f"{src}: non-positive focal length", topic=src, field="intrinsics",
                         rule="fu, fv must be positive")
    res = d.get("resolution")
    if (not isinstance(res, list) or len(res) != 2
            or not all(isinstance(x, int) and not isinstance(x, bool) and x > 0 for x in res)):
        raise InputError(f"{src}: bad resolution", topic=src, field="resolution",
                         rule="[width, height], positive integers")
    dm = d.get("distortion_model", "none")
    coeffs = d.get("distortion_coefficients", [])
    if coeffs is None:
        coeffs = []
    if not isinstance(coeffs, list) or not all(_number(x) for x in coeffs):
        raise InputError(f"{src}: bad distortion_coefficients", topic=src,
                         field="distortion_coefficients", rule="a list of finite numbers")
    fu, fv, cu, cv = (float(x) for x in intr)
    if dm in ("radial-tangential", "radtan", "plumb_bob"):
        if len(coeffs) not in (4, 5):
            raise InputError(f"{src}: radial-tangential needs 4 or 5 coefficients",
                             topic=src, field="distortion_coefficients",
                             rule="[k1, k2, p1, p2(, k3)]")
        return PinholeRadtan(res[0], res[1], fu, fv, cu, cv, np.asarray(coeffs, float))
    if dm in ("equidistant", "fisheye", "kannala-brandt"):
        if len(coeffs) != 4:
            raise InputError(f"{src}: equidistant needs 4 coefficients", topic=src,
                             field="distortion_coefficients", rule="[k1, k2, k3, k4]")
        return KannalaBrandt(res[0], res[1], fu, fv, cu, cv, np.asarray(coeffs, float))
    if dm in ("none", "") and not any(coeffs):
        return PinholeRadtan(res[0], res[1], fu, fv, cu, cv, np.zeros(5))
    raise InputError(f"{src}: distortion_model {dm!r} is not supported", topic=src,
                     field="distortion_model",
                     rule="radial-tangential, equidistant or none")


def _csv_rows(path: Path, min_cols: int) -> list[list[str]]:
    try:
        text = Path(path).read_text(encoding="utf-8-sig")
    except OSError as e:
        raise InputError(f"cannot read {path}: {e}", topic=str(path),
                         rule="file must exist and be readable") from None
    rows = []
    for lineno, row in enumerate(csv.reader(text.splitlines()), 1):
        if not row or row[0].lstrip().startswith("#") or not "".join(row).strip():
            continue
        row = [c.strip() for c in row]
        if len(row) < min_cols:
            raise InputError(f"{path}:{lineno}: expected at least {min_cols} columns, got "
                             f"{len(row)}", topic=str(path), field=f"line {lineno}",
                             rule=f"ASL CSV with {min_cols}+ columns")
        rows.append(row + [str(lineno)])
    return rows


def _int_ns(text: str, path: Path, lineno: str) -> int:
    try:
        return int(text)
    except ValueError:
        try:  # some exports write the nanoseconds as a float
            v = float(text)
        except ValueError:
            v = math.nan
        if not math.isfinite(v) or v != int(v):
            raise InputError(f"{path}:{lineno}: timestamp {text!r} is not integer ns",
                             topic=str(path), field=f"line {lineno}",
                             rule="timestamps are integer nanoseconds") from None
        return int(v)


def read_camera_csv(folder: Path) -> tuple[NDArray[np.int64], list[Path]]:
    """Image timestamps (ns) and files of one camera folder, in time order.

    Raises:
        InputError: missing/malformed ``data.csv`` or no images.
    """
    folder = Path(folder)
    path = folder / "data.csv"
    rows = _csv_rows(path, 2)
    if not rows:
        raise InputError(f"{path} lists no images", topic=str(path), rule="one row per image")
    ts = [_int_ns(r[0], path, r[-1]) for r in rows]
    files = [folder / "data" / r[1] for r in rows]
    order = np.argsort(np.asarray(ts, np.int64), kind="stable")
    return np.asarray(ts, np.int64)[order], [files[i] for i in order]


def read_imu_csv(path: Path) -> tuple[NDArray[np.int64], NDArray[np.float64], NDArray[np.float64]]:
    """(timestamps ns (N,), gyro rad/s (N, 3), accel m/s² (N, 3)) of ``imu0/data.csv``.

    Raises:
        InputError: a malformed row.
    """
    rows = _csv_rows(path, 7)
    if not rows:
        raise InputError(f"{path} holds no IMU samples", topic=str(path), rule="one row per sample")
    t = np.array([_int_ns(r[0], path, r[-1]) for r in rows], np.int64)
    try:
        v = np.array([[float(x) for x in r[1:7]] for r in rows], np.float64)
    except ValueError:
        raise InputError(f"{path}: a value is not a number", topic=str(path),
                         rule="w_x w_y w_z [rad/s], a_x a_y a_z [m/s^2]") from None
    return t, v[:, 0:3], v[:, 3:6]


def read_pose_csv(path: Path) -> PoseTrajectory:
    """An ASL pose CSV (``t_ns, px, py, pz, qw, qx, qy, qz, ...``) as ``R_from_S`` poses.

    Raises:
        InputError: a malformed row, a non-unit quaternion, or repeated timestamps.
    """
    path = Path(path)
    rows = _csv_rows(path, 8)
    if not rows:
        raise InputError(f"{path} holds no poses", topic=str(path), rule="one row per pose")
    t = np.array([_int_ns(r[0], path, r[-1]) for r in rows], np.int64)
    try:
        v = np.array([[float(x) for x in r[1:8]] for r in rows], np.float64)
    except ValueError:
        raise InputError(f"{path}: a value is not a number", topic=str(path),
                         rule="p_x p_y p_z [m], q_w q_x q_y q_z") from None
    qn = np.linalg.norm(v[:, 3:7], axis=1)
    if not np.isfinite(v).all() or np.any(np.abs(qn - 1) > 1e-3):
        bad = int(np.flatnonzero(~np.isfinite(v).all(1) | (np.abs(qn - 1) > 1e-3))[0])
        raise InputError(f"{path}: row {bad + 1} has a non-finite value or a non-unit "
                         "quaternion", topic=str(path), field=f"line {rows[bad][-1]}",
                         rule="unit quaternion (w, x, y, z)")
    order = np.argsort(t, kind="stable")
    t, v = t[order], v[order]
    keep = np.ones(len(t), bool)
    keep[1:] = np.diff(t) > 0
    t, v = t[keep], v[keep]
    return PoseTrajectory(t, quat_wxyz_to_matrix(v[:, 3:7] / np.linalg.norm(v[:, 3:7], axis=1,
                                                                            keepdims=True)),
                          v[:, 0:3])
