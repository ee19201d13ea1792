"""Kalibr camchain / camchain-imucam / imu.yaml import and export."""

from __future__ import annotations

import copy
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import yaml

from megovista_core.camera.kalibr import export_kalibr_camchain, import_kalibr_camchain
from megovista_core.camera.rig import RigCalibration
from megovista_core.errors import InputError

# Kalibr's own layout (flow-style matrix rows), as kalibr_calibrate_imu_camera writes it.
_IMUCAM_TEMPLATE = """\
cam0:
  T_cam_imu:
  - [0.0148655429818, -0.999880929698, 0.00414029679422, -0.0216401454975]
  - [0.999557249008, 0.0149672133247, 0.025715529948, -0.064676986768]
  - [-0.0257744366974, 0.00375618835797, 0.999660727178, 0.00981073058949]
  - [0.0, 0.0, 0.0, 1.0]
  cam_overlaps: [1]
  camera_model: pinhole
  distortion_coeffs: [0.0034823894022493434, 0.0007150348452162257, -0.0020532361418706202,
    0.00020293673591811182]
  distortion_model: equidistant
  intrinsics: [190.97847715128717, 190.9733070521226, 254.93170605935475, 256.8974428996504]
  resolution: [512, 512]
  rostopic: /cam0/image_raw
  timeshift_cam_imu: -0.0012
cam1:
  T_cam_imu:
{cam1_T_cam_imu}  T_cn_cnm1:
  - [0.999997256477797, -0.002317135723275, -0.0003437347264, 0.110074137800478]
  - [0.002312067192432, 0.999898048507103, -0.014090668452683, -0.000156612054392]
  - [0.000376348913673, 0.014089835846691, 0.999900662638081, 0.000889382785432]
  - [0.0, 0.0, 0.0, 1.0]
  cam_overlaps: [0]
  camera_model: pinhole
  distortion_coeffs: [0.0034003170790442797, 0.001766278153469831, -0.00266312569781606,
    0.0003299517423931039]
  distortion_model: equidistant
  intrinsics: [190.44236969414825, 190.4344384721956, 252.59949716835982, 254.91723064636983]
  resolution: [512, 512]
  rostopic: /cam1/image_raw
  timeshift_cam_imu: -0.0012
"""


def _kalibr_imucam() -> str:
    """The template with cam1's T_cam_imu = T_c1_c0 · T_c0_imu, printed as Kalibr does."""
    d = yaml.safe_load(_IMUCAM_TEMPLATE.replace("{cam1_T_cam_imu}", ""))
    T = np.array(d["cam1"]["T_cn_cnm1"]) @ np.array(d["cam0"]["T_cam_imu"])
    T[3] = [0.0, 0.0, 0.0, 1.0]
    rows = "".join(f"  - [{', '.join(repr(float(x)) for x in row)}]\n" for row in T)
    return _IMUCAM_TEMPLATE.replace("{cam1_T_cam_imu}", rows)


IMUCAM = _kalibr_imucam()

IMU = """\
accelerometer_noise_density: 0.0028     # [ m / s^2 / sqrt(Hz) ]
accelerometer_random_walk: 0.00086      # [ m / s^3 / sqrt(Hz) ]
gyroscope_noise_density: 0.00016        # [ rad / s / sqrt(Hz) ]
gyroscope_random_walk: 0.000022         # [ rad / s^2 / sqrt(Hz) ]
rostopic: /imu0
update_rate: 200.0
"""


@pytest.fixture()
def imucam(tmp_path: Path) -> Path:
    p = tmp_path / "camchain-imucam.yaml"
    p.write_text(IMUCAM)
    return p


def _write(tmp_path: Path, d: Any, name: str = "camchain.yaml") -> Path:
    p = tmp_path / name
    p.write_text(yaml.safe_dump(d, default_flow_style=None))
    return p


def test_import_imucam(imucam: Path, tmp_path: Path) -> None:
    (tmp_path / "imu.yaml").write_text(IMU)
    calib = import_kalibr_camchain(imucam, tmp_path / "imu.yaml", names=("mid", "left"))
    d = yaml.safe_load(IMUCAM)
    assert calib.names == ["mid", "left"]
    mid, left = calib["mid"].model, calib["left"].model
    assert (mid.width, mid.height) == (512, 512)
    np.testing.assert_array_equal(mid.params, d["cam0"]["intrinsics"] + d["cam0"]["distortion_coeffs"])
    np.testing.assert_array_equal(left.params, d["cam1"]["intrinsics"] + d["cam1"]["distortion_coeffs"])
    np.testing.assert_allclose(calib["mid"].cam_from_rig.matrix(), np.eye(4), atol=0)
    # Printed rotations are orthonormal to ~1e-9 only; the import projects them onto SO(3).
    np.testing.assert_allclose(calib["left"].cam_from_rig.matrix(), d["cam1"]["T_cn_cnm1"], atol=1e-8)
    np.testing.assert_allclose(calib.imu_from_rig.inverse().matrix(), d["cam0"]["T_cam_imu"], atol=1e-8)
    # t_imu = t_cam + shift  =>  t_cam = t_imu - shift: offset = +1.2 ms.
    assert calib.time_offset_ns == 1_200_000
    assert calib.extra["imu_noise"] == {
        "accelerometer_noise_density": 0.0028, "accelerometer_random_walk": 0.00086,
        "gyroscope_noise_density": 0.00016, "gyroscope_random_walk": 0.000022,
        "update_rate": 200.0}
    # And it is a valid calibration.json.
    back = RigCalibration.from_json(calib.to_json())
    assert back.extra["imu_noise"] == calib.extra["imu_noise"]


def test_time_offset_convention() -> None:
    """An IMU sample at t_imu is, on the camera clock, t_imu + time_offset_ns."""
    shift = 0.0123  # Kalibr: t_imu = t_cam + shift
    t_cam = 5.0
    t_imu = t_cam + shift
    offset_ns = int(round(-shift * 1e9))
    assert round(t_imu * 1e9) + offset_ns == round(t_cam * 1e9)


def test_chain_of_three(rig, tmp_path: Path) -> None:
    """T_cn_cnm1 is relative to the previous camera, not to cam0."""
    path = tmp_path / "camchain-imucam.yaml"
    export_kalibr_camchain(rig, path)
    d = yaml.safe_load(path.read_text())
    T21 = np.array(d["cam2"]["T_cn_cnm1"])
    want = rig["right"].cam_from_rig.matrix() @ np.linalg.inv(rig["left"].cam_from_rig.matrix())
    np.testing.assert_allclose(T21, want, atol=1e-14)
    calib = import_kalibr_camchain(path)
    np.testing.assert_allclose(calib["right"].cam_from_rig.matrix(), rig["right"].cam_from_rig.matrix(),
                               atol=1e-13)


@pytest.mark.parametrize("with_imu", [True, False])
def test_export_import_round_trip(rig_factory, tmp_path: Path, with_imu: bool) -> None:
    rig = rig_factory(with_imu=with_imu)
    rig.extra["imu_noise"] = {"accelerometer_noise_density": 0.002, "accelerometer_random_walk": 3e-4,
                              "gyroscope_noise_density": 1.7e-4, "gyroscope_random_walk": 2e-6}
    export_kalibr_camchain(rig, tmp_path / "camchain.yaml", imu_path=tmp_path / "imu.yaml")
    back = import_kalibr_camchain(tmp_path / "camchain.yaml", tmp_path / "imu.yaml")
    assert back.names == rig.names
    for n in rig.names:
        np.testing.assert_array_equal(back[n].model.params, rig[n].model.params)
        np.testing.assert_allclose(back[n].cam_from_rig.matrix(), rig[n].cam_from_rig.matrix(), atol=1e-13)
    assert back.time_offset_ns == rig.time_offset_ns
    if with_imu:
        np.testing.assert_allclose(back.imu_from_rig.matrix(), rig.imu_from_rig.matrix(), atol=1e-13)
    else:
        assert back.imu_from_rig is None
    assert back.extra["imu_noise"] == rig.extra["imu_noise"]


def test_imu0_wrapped_noise_file(imucam: Path, tmp_path: Path) -> None:
    p = tmp_path / "imu.yaml"
    p.write_text(yaml.safe_dump({"imu0": yaml.safe_load(IMU)}))
    assert import_kalibr_camchain(imucam, p).extra["imu_noise"]["gyroscope_random_walk"] == 2.2e-5


def test_differing_timeshifts_are_kept(imucam: Path, tmp_path: Path) -> None:
    d = yaml.safe_load(IMUCAM)
    d["cam1"]["timeshift_cam_imu"] = -0.0013
    calib = import_kalibr_camchain(_write(tmp_path, d))
    assert calib.time_offset_ns == 1_200_000  # cam0's
    assert calib.extra["timeshift_cam_imu_s"] == {"mid": -0.0012, "left": -0.0013}


def _mut(path: str, value: Any = None, delete: bool = False):
    def f(d: dict[str, Any]) -> None:
        keys = path.split(".")
        for k in keys[:-1]:
            d = d[k]
        if delete:
            del d[keys[-1]]
        else:
            d[keys[-1]] = value
    return f


BAD = [
    ("radtan", _mut("cam1.distortion_model", "radtan"), "cam1.distortion_model"),
    ("omni", _mut("cam0.camera_model", "omni"), "cam0.camera_model"),
    ("ds", _mut("cam1.camera_model", "ds"), "cam1.camera_model"),
    ("one_camera", _mut("cam1", delete=True), "cam1"),
    ("gap_in_numbering", lambda d: d.update(cam2=d.pop("cam1")), "cam1"),
    ("intrinsics_3", _mut("cam0.intrinsics", [190.0, 190.0, 250.0]), "cam0.intrinsics"),
    ("focal_negative", _mut("cam0.intrinsics", [-190.0, 190.0, 250.0, 250.0]), "cam0.intrinsics"),
    ("coeffs_5", _mut("cam1.distortion_coeffs", [0.0] * 5), "cam1.distortion_coeffs"),
    ("resolution_float", _mut("cam0.resolution", [512.0, 512]), "cam0.resolution"),
    ("no_T_cn_cnm1", _mut("cam1.T_cn_cnm1", delete=True), "cam1.T_cn_cnm1"),
    ("T_3x4", lambda d: d["cam1"]["T_cn_cnm1"].pop(), "cam1.T_cn_cnm1"),
    ("T_row_short", lambda d: d["cam1"]["T_cn_cnm1"][0].pop(), "cam1.T_cn_cnm1"),
    ("T_string", lambda d: d["cam1"]["T_cn_cnm1"][1].__setitem__(2, "x"), "cam1.T_cn_cnm1"),
    ("T_last_row", lambda d: d["cam1"]["T_cn_cnm1"][3].__setitem__(0, 0.1), "cam1.T_cn_cnm1"),
    ("T_not_rotation", lambda d: d["cam1"]["T_cn_cnm1"][0].__setitem__(0, 1.1), "cam1.T_cn_cnm1"),
    ("T_reflection", lambda d: [row.__setitem__(0, -row[0]) for row in d["cam1"]["T_cn_cnm1"][:3]],
     "cam1.T_cn_cnm1"),
    ("T_cam_imu_malformed", _mut("cam0.T_cam_imu", [[1, 0, 0, 0]]), "cam0.T_cam_imu"),
    ("T_cam_imu_only_on_cam1", _mut("cam0.T_cam_imu", delete=True), "cam0.T_cam_imu"),
    ("T_cam_imu_inconsistent",
     lambda d: d["cam1"]["T_cam_imu"][0].__setitem__(3, d["cam1"]["T_cam_imu"][0][3] + 0.01),
     "cam1.T_cam_imu"),
    ("timeshift_string", _mut("cam0.timeshift_cam_imu", "0.1"), "cam0.timeshift_cam_imu"),
]


@pytest.mark.parametrize("mutate, fieldname", [b[1:] for b in BAD], ids=[b[0] for b in BAD])
def test_rejects(tmp_path: Path, mutate, fieldname: str) -> None:
    d = copy.deepcopy(yaml.safe_load(IMUCAM))
    mutate(d)
    path = _write(tmp_path, d)
    with pytest.raises(InputError) as exc:
        import_kalibr_camchain(path)
    assert exc.value.field == fieldname
    assert exc.value.topic == str(path)
    assert str(path) in str(exc.value) and fieldname in str(exc.value)


def test_rejects_files(tmp_path: Path, imucam: Path) -> None:
    with pytest.raises(InputError) as exc:
        import_kalibr_camchain(tmp_path / "missing.yaml")
    assert exc.value.rule == "file must exist and be readable"
    (tmp_path / "bad.yaml").write_text("cam0: [unclosed")
    with pytest.raises(InputError, match="YAML"):
        import_kalibr_camchain(tmp_path / "bad.yaml")
    (tmp_path / "list.yaml").write_text("- 1\n- 2\n")
    with pytest.raises(InputError) as exc:
        import_kalibr_camchain(tmp_path / "list.yaml")
    assert exc.value.field == "(root)"
    (tmp_path / "imu.yaml").write_text("gyroscope_noise_density: 0.1\n")
    with pytest.raises(InputError) as exc:
        import_kalibr_camchain(imucam, tmp_path / "imu.yaml")
    assert exc.value.field == "accelerometer_noise_density"
    assert exc.value.topic == str(tmp_path / "imu.yaml")
    (tmp_path / "imu.yaml").write_text(IMU.replace("0.0028", "-0.0028"))
    with pytest.raises(InputError) as exc:
        import_kalibr_camchain(imucam, tmp_path / "imu.yaml")
    assert exc.value.field == "accelerometer_noise_density"


@pytest.mark.parametrize("names", [("left", "mid"), ("mid", "mid"), ("mid", "top"), ()])
def test_rejects_bad_names(imucam: Path, names) -> None:
    with pytest.raises(InputError) as exc:
        import_kalibr_camchain(imucam, names=names)
    assert exc.value.field == "names"


def test_more_cameras_than_names(tmp_path: Path) -> None:
    d = yaml.safe_load(IMUCAM)
    for i in (2, 3):
        d[f"cam{i}"] = copy.deepcopy(d["cam1"])
        d[f"cam{i}"]["T_cn_cnm1"] = np.eye(4).tolist()
        d[f"cam{i}"]["T_cam_imu"] = d["cam1"]["T_cam_imu"]
    with pytest.raises(InputError) as exc:
        import_kalibr_camchain(_write(tmp_path, d))
    assert exc.value.field == "cam3"
