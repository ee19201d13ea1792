"""calibration.json (DESIGN 4.1): round trip and one test per validation rule."""

from __future__ import annotations

import copy
import json
import math
from typing import Any, Callable

import numpy as np
import pytest

from megovista_core.camera.rig import RigCalibration
from megovista_core.errors import InputError, MegovistaError


def assert_same_rig(a: RigCalibration, b: RigCalibration, tol: float = 1e-12) -> None:
    assert a.names == b.names
    for n in a.names:
        ca, cb = a[n], b[n]
        assert (ca.model.width, ca.model.height) == (cb.model.width, cb.model.height)
        np.testing.assert_allclose(ca.model.params, cb.model.params, rtol=0, atol=tol)
        np.testing.assert_allclose(ca.cam_from_rig.R, cb.cam_from_rig.R, atol=tol)
        np.testing.assert_allclose(ca.cam_from_rig.t, cb.cam_from_rig.t, atol=tol)
    assert (a.imu_from_rig is None) == (b.imu_from_rig is None)
    if a.imu_from_rig is not None:
        np.testing.assert_allclose(a.imu_from_rig.R, b.imu_from_rig.R, atol=tol)
        np.testing.assert_allclose(a.imu_from_rig.t, b.imu_from_rig.t, atol=tol)
    assert a.time_offset_ns == b.time_offset_ns
    assert a.rig_frame == b.rig_frame == "mid"


@pytest.mark.parametrize("variant", ["full", "no_imu", "two_cameras_left", "two_cameras_right"])
def test_json_round_trip(rig_factory, variant, tmp_path) -> None:
    rig = {"full": lambda: rig_factory(),
           "no_imu": lambda: rig_factory(with_imu=False),
           "two_cameras_left": lambda: rig_factory(names=("mid", "left")),
           "two_cameras_right": lambda: rig_factory(names=("mid", "right"))}[variant]()
    back = RigCalibration.from_json(rig.to_json())
    assert_same_rig(rig, back)
    # R -> q -> R is exact to rounding (not bit-exact), and read/write go through files.
    assert_same_rig(back, RigCalibration.from_json(back.to_json()), tol=1e-15)
    rig.write(tmp_path / "calibration.json")
    assert_same_rig(rig, RigCalibration.read(tmp_path / "calibration.json"))


def test_extra_keys_survive_round_trip(rig) -> None:
    d = rig.to_dict()
    d["imu_noise"] = {"gyroscope_noise_density": 1e-4}
    back = RigCalibration.from_dict(d)
    assert back.extra == {"imu_noise": {"gyroscope_noise_density": 1e-4}}
    assert RigCalibration.from_json(back.to_json()).extra == back.extra


def test_rig_helpers(rig) -> None:
    assert rig.names == ["mid", "left", "right"]
    assert rig.stereo_partners() == ["left", "right"]
    lr = rig.cam_from_cam("left", "right")
    x = np.array([0.1, 0.2, 1.5])
    np.testing.assert_allclose(lr.apply(rig["right"].cam_from_rig.apply(x)),
                               rig["left"].cam_from_rig.apply(x), atol=1e-15)
    np.testing.assert_allclose(rig["left"].center_in_rig,
                               rig["left"].rig_from_cam.apply(np.zeros(3)), atol=1e-15)


# --------------------------------------------------------------------------- validation
Mutation = Callable[[dict[str, Any]], None]


def _set(path: str, value: Any) -> Mutation:
    def f(d: dict[str, Any]) -> None:
        keys = path.split(".")
        for k in keys[:-1]:
            d = d[k]
        d[keys[-1]] = value
    return f


def _delete(path: str) -> Mutation:
    def f(d: dict[str, Any]) -> None:
        keys = path.split(".")
        for k in keys[:-1]:
            d = d[k]
        del d[keys[-1]]
    return f


CASES: list[tuple[str, Mutation, str]] = [
    # (id, mutation, field named by the error)
    ("missing_format_version", _delete("format_version"), "format_version"),
    ("missing_cameras", _delete("cameras"), "cameras"),
    ("missing_rig_frame", _delete("rig_frame"), "rig_frame"),
    ("format_version_2", _set("format_version", 2), "format_version"),
    ("format_version_string", _set("format_version", "1"), "format_version"),
    ("format_version_bool", _set("format_version", True), "format_version"),
    ("rig_frame_left", _set("rig_frame", "left"), "rig_frame"),
    ("cameras_not_object", _set("cameras", [1, 2]), "cameras"),
    ("unknown_camera", _set("cameras.top", {}), "cameras.top"),
    ("no_mid", _delete("cameras.mid"), "cameras.mid"),
    ("single_camera", lambda d: (d["cameras"].pop("left"), d["cameras"].pop("right")), "cameras"),
    ("camera_not_object", _set("cameras.left", 3), "cameras.left"),
    ("missing_camera_key", _delete("cameras.left.fy"), "cameras.left.fy"),
    ("missing_cam_from_rig", _delete("cameras.right.cam_from_rig"), "cameras.right.cam_from_rig"),
    ("bad_model_name", _set("cameras.left.model", "OPENCV_FISHEYE"), "cameras.left.model"),
    ("width_bool", _set("cameras.mid.width", True), "cameras.mid.width"),
    ("width_float", _set("cameras.mid.width", 640.0), "cameras.mid.width"),
    ("height_zero", _set("cameras.mid.height", 0), "cameras.mid.height"),
    ("fx_negative", _set("cameras.left.fx", -1.0), "cameras.left.fx"),
    ("fy_string", _set("cameras.left.fy", "300"), "cameras.left.fy"),
    ("fx_bool", _set("cameras.left.fx", True), "cameras.left.fx"),
    ("cx_nan", _set("cameras.right.cx", math.nan), "cameras.right.cx"),
    ("cy_infinite", _set("cameras.right.cy", math.inf), "cameras.right.cy"),
    ("k_length_3", _set("cameras.mid.k", [0.0, 0.0, 0.0]), "cameras.mid.k"),
    ("k_length_5", _set("cameras.mid.k", [0.0] * 5), "cameras.mid.k"),
    ("k_bool_entry", _set("cameras.mid.k", [0.0, True, 0.0, 0.0]), "cameras.mid.k"),
    ("k_not_list", _set("cameras.mid.k", 0.1), "cameras.mid.k"),
    ("pose_not_object", _set("cameras.left.cam_from_rig", [1, 0, 0, 0]), "cameras.left.cam_from_rig"),
    ("qvec_length", _set("cameras.left.cam_from_rig.qvec_wxyz", [1.0, 0.0, 0.0]),
     "cameras.left.cam_from_rig.qvec_wxyz"),
    ("qvec_non_unit", _set("cameras.left.cam_from_rig.qvec_wxyz", [0.9, 0.1, 0.0, 0.0]),
     "cameras.left.cam_from_rig.qvec_wxyz"),
    ("qvec_zero", _set("cameras.left.cam_from_rig.qvec_wxyz", [0.0, 0.0, 0.0, 0.0]),
     "cameras.left.cam_from_rig.qvec_wxyz"),
    ("tvec_string_entry", _set("cameras.left.cam_from_rig.tvec", [0.0, "a", 0.0]),
     "cameras.left.cam_from_rig.tvec"),
    ("mid_rotated", _set("cameras.mid.cam_from_rig.qvec_wxyz", [0.0, 1.0, 0.0, 0.0]),
     "cameras.mid.cam_from_rig"),
    ("mid_translated", _set("cameras.mid.cam_from_rig.tvec", [0.01, 0.0, 0.0]),
     "cameras.mid.cam_from_rig"),
    ("imu_without_pose", _set("imu", {"time_offset_ns": 0}), "imu.imu_from_rig"),
    ("imu_not_object", _set("imu", 5), "imu.imu_from_rig"),
    ("imu_pose_bad", _set("imu.imu_from_rig.tvec", [0.0, 0.0]), "imu.imu_from_rig.tvec"),
    ("time_offset_float", _set("imu.time_offset_ns", 1.5), "imu.time_offset_ns"),
    ("time_offset_bool", _set("imu.time_offset_ns", False), "imu.time_offset_ns"),
    ("time_offset_string", _set("imu.time_offset_ns", "0"), "imu.time_offset_ns"),
]


@pytest.mark.parametrize("mutate, fieldname", [c[1:] for c in CASES], ids=[c[0] for c in CASES])
def test_validation_rule(rig, mutate, fieldname) -> None:
    d = copy.deepcopy(rig.to_dict())
    mutate(d)
    with pytest.raises(InputError) as exc:
        RigCalibration.from_dict(d, source="rec.mcap:calibration.json")
    err = exc.value
    assert err.field == fieldname
    assert err.topic == "rec.mcap:calibration.json"
    assert err.rule
    assert fieldname in str(err)
    # The same through JSON text (NaN/inf aside, which json.dumps writes as NaN/Infinity).
    with pytest.raises(InputError) as exc2:
        RigCalibration.from_json(json.dumps(d))
    assert exc2.value.field == fieldname


def test_valid_variants_accepted(rig) -> None:
    d = rig.to_dict()
    # A slightly non-normalised quaternion (printing precision) is accepted and normalised.
    q = np.array(d["cameras"]["left"]["cam_from_rig"]["qvec_wxyz"]) * (1 + 5e-4)
    d["cameras"]["left"]["cam_from_rig"]["qvec_wxyz"] = q.tolist()
    back = RigCalibration.from_dict(d)
    np.testing.assert_allclose(back["left"].cam_from_rig.R, rig["left"].cam_from_rig.R, atol=1e-12)
    # imu null or absent: no IMU; time_offset_ns absent: 0.
    d2 = rig.to_dict()
    d2["imu"] = None
    assert RigCalibration.from_dict(d2).imu_from_rig is None
    d3 = rig.to_dict()
    del d3["imu"]["time_offset_ns"]
    assert RigCalibration.from_dict(d3).time_offset_ns == 0


@pytest.mark.parametrize("text, fieldname", [
    ("{not json", None), (b"\xff\xfe", None), ("[1, 2]", "(root)"), ('"x"', "(root)"),
])
def test_not_an_object(text, fieldname) -> None:
    with pytest.raises(InputError) as exc:
        RigCalibration.from_json(text)
    assert exc.value.field == fieldname
    assert exc.value.topic == "calibration.json"
    assert isinstance(exc.value, MegovistaError)
