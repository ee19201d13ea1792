"""EuRoC/ASL and TUM-VI folders (rendered by the simulator) -> recording + reference."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest
import yaml

from megovista_core.cli import main
from megovista_core.errors import InputError
from megovista_core.eval.protocol import read_cluster_from_rig
from megovista_core.geometry.se3 import Rigid3
from megovista_core.geometry.so3 import angle_between, so3_log
from megovista_core.importers.asl import AslImportOptions, import_asl
from megovista_core.importers.imu import up_axis_check
from megovista_core.importers.resample import equidistant_target
from megovista_core.labels.trajectory import PoseTrajectory, read_tum, write_tum
from megovista_core.recording.reader import ImuData, Recording
from megovista_core.recording.validate import validate_recording
from megovista_core.sim.episode import SimConfig

from .conftest import Imported, ecc_displacement, rigid_close
from .synth import AslDataset, kalibr_camchain, make_asl, radtan_pair, render_views


def _direct(ds: AslDataset, calib, index: int) -> dict[str, np.ndarray]:
    """Frame ``index`` rendered straight through the imported (KB4) calibration."""
    t = float(ds.frame_t[index])

    def poses(tt: float) -> dict[str, Rigid3]:
        R, p = ds.world_from_rig(np.array([tt]))
        w = Rigid3(R[0], p[0])
        return {n: w @ calib[n].cam_from_rig.inverse() for n in calib.names}

    views = render_views(ds.episode, {n: calib[n].model for n in calib.names}, poses,
                         np.array([t]))[0]
    return {n: cv2.cvtColor(v, cv2.COLOR_BGR2GRAY) for n, v in views.items()}


# ----------------------------------------------------------------------------- EuRoC (radtan)
def test_recording_is_valid_and_the_calibration_exact(asl_radtan: AslDataset,
                                                      asl_radtan_import: Imported) -> None:
    summary = validate_recording(asl_radtan_import.recording)
    assert summary.cameras == ["mid", "left"] and summary.num_frames == 30
    assert summary.fps == pytest.approx(20.0) and summary.imu_rate_hz == pytest.approx(200.0)
    rep = asl_radtan_import.report
    assert rep.camera_map == {"mid": "cam0", "left": "cam1"} and rep.dropped_frames == 0
    with Recording(asl_radtan_import.recording) as rec:
        cal = rec.calibration
        assert rec.metadata["device"] == "euroc (imported)"
        assert np.array_equal(rec.frame_timestamps_ns, asl_radtan.frame_ns)
    for name, src in zip(("mid", "left"), asl_radtan.models):
        m = cal[name].model
        want = equidistant_target(src)
        assert np.all(m.k == 0) and rep.cameras[name]["method"] == "equidistant"
        assert np.allclose(m.params, want.params, rtol=0, atol=1e-12)
    assert rigid_close(cal["left"].cam_from_rig, asl_radtan.cam1_from_cam0, 1e-12)
    # body = IMU (imu0's T_BS is identity): imu_from_rig is cam0's T_BS.
    assert rigid_close(cal.imu_from_rig, asl_radtan.body_from_cam0, 1e-12)
    assert cal.time_offset_ns == 0


def test_images_are_the_scene_seen_through_the_kb4_calibration(asl_radtan: AslDataset,
                                                               asl_radtan_import: Imported) -> None:
    with Recording(asl_radtan_import.recording) as rec:
        cal = rec.calibration
        frame = rec.frame(12)
        imported = {n: frame.image(n) for n in cal.names}
    direct = _direct(asl_radtan, cal, 12)
    for n in cal.names:
        a, b = imported[n], direct[n]
        valid = (a > 0) & (b > 0)
        assert valid.mean() > 0.8
        assert np.median(np.abs(a.astype(int) - b.astype(int))[valid]) <= 2
        assert ecc_displacement(a, b, valid) < 0.1
    # The check can fail: the source (radtan) image read as if it were the KB4 image.
    raw = asl_radtan.images[12]["cam0"]
    assert ecc_displacement(raw, direct["mid"], (raw > 0) & (direct["mid"] > 0)) > 0.5


def test_imu_keeps_frame_and_clock(asl_radtan: AslDataset, asl_radtan_import: Imported) -> None:
    with Recording(asl_radtan_import.recording) as rec:
        imu = rec.imu()
        cal = rec.calibration
    src = np.loadtxt(asl_radtan.root / "mav0" / "imu0" / "data.csv", delimiter=",", dtype=str)
    t_src = src[:, 0].astype(np.int64)
    assert np.array_equal(imu.timestamps_ns, t_src)  # all inside the frames ± 1 s
    assert np.array_equal(imu.angular_velocity, src[:, 1:4].astype(float))
    assert np.array_equal(imu.linear_acceleration, src[:, 4:7].astype(float))
    # Physics in the contract's frame: rotated by world_from_rig · inv(imu_from_rig), the
    # specific force points up at ≈ 9.81 and the gyro matches the truth's angular rate.
    t = (imu.timestamps_ns - asl_radtan.t0_ns) / 1e9
    inside = (t > 0.05) & (t < 1.4)
    R, _ = asl_radtan.world_from_rig(t[inside])
    R_wi = R @ cal.imu_from_rig.R.T
    up = up_axis_check(ImuData(imu.timestamps_ns[inside], imu.angular_velocity[inside],
                               imu.linear_acceleration[inside]), R_wi)
    assert abs(up["mean_specific_force_up"] - 9.81) < 0.3 and up["angle_to_up_deg"] < 3.0
    dt = 1e-3
    Ra, _ = asl_radtan.world_from_rig(t[inside] - dt)
    Rb, _ = asl_radtan.world_from_rig(t[inside] + dt)
    Ra, Rb = Ra @ cal.imu_from_rig.R.T, Rb @ cal.imu_from_rig.R.T
    w_body = so3_log(np.swapaxes(Ra, 1, 2) @ Rb) / (2 * dt)  # body-frame rate
    assert np.median(np.linalg.norm(imu.angular_velocity[inside] - w_body, axis=1)) < 0.02


def test_reference_reproduces_the_simulators_world_from_rig(asl_radtan: AslDataset,
                                                            asl_radtan_import: Imported) -> None:
    ref = asl_radtan_import.reference
    cluster = read_tum(ref / "head_cluster.tum")
    X = read_cluster_from_rig(ref / "cluster_from_rig.json")
    assert rigid_close(X, asl_radtan.body_from_cam0, 1e-12)
    R = cluster.R @ X.R
    p = cluster.t + cluster.R @ X.t
    Rt, pt = asl_radtan.world_from_rig((cluster.timestamps_ns - asl_radtan.t0_ns) / 1e9)
    assert np.abs(p - pt).max() < 1e-6
    assert np.degrees(angle_between(R, Rt)).max() < 1e-6
    info = json.loads((ref / "reference.json").read_text())
    assert info["frames_inside_reference"] == 30


def test_eval_of_the_truth_against_the_imported_reference_is_zero(
        asl_radtan: AslDataset, asl_radtan_import: Imported, tmp_path: Path,
        capsys: pytest.CaptureFixture[str]) -> None:
    R, p = asl_radtan.world_from_rig(asl_radtan.frame_t)
    labels = tmp_path / "labels"
    labels.mkdir()
    write_tum(labels / "head_trajectory.tum", PoseTrajectory(asl_radtan.frame_ns, R, p))
    ref = asl_radtan_import.reference
    assert main(["eval", str(labels), str(ref), "--cluster-from-rig",
                 str(ref / "cluster_from_rig.json"), "--recording",
                 str(asl_radtan_import.recording), "--json"]) == 0
    head = json.loads(capsys.readouterr().out)["head"]["full"]
    assert head["n_frames"] == 30
    assert head["ate_rmse_mm"] < 1e-3 and head["rotation_deg"] < 1e-5
    # The check can fail: a wrong cluster_from_rig shows in the errors.
    wrong = read_cluster_from_rig(ref / "cluster_from_rig.json")
    (tmp_path / "wrong.json").write_text(json.dumps(
        Rigid3(wrong.R, wrong.t + [0.01, 0.0, 0.0]).to_dict()))
    main(["eval", str(labels), str(ref), "--cluster-from-rig", str(tmp_path / "wrong.json"),
          "--recording", str(asl_radtan_import.recording), "--json"])
    assert json.loads(capsys.readouterr().out)["head"]["full"]["ate_rmse_mm"] > 0.1


# ----------------------------------------------------------------------------- Kalibr input
def test_kalibr_calibration_with_radtan_and_a_time_shift(tmp_path: Path) -> None:
    """Sensor files without intrinsics + a Kalibr camchain-imucam with radtan cameras and
    timeshift_cam_imu = 2.5 ms; the IMU clock runs 2.5 ms ahead, one cam1 image is missing."""
    shift = 2_500_000
    ds = make_asl(tmp_path / "ds", radtan_pair(160, 112),
                  cfg=SimConfig(seed=6, day=3, seconds=0.5, width=64, height=64, workers=1),
                  write_intrinsics=False, imu_shift_ns=shift, drop_cam1=(4,))
    chain = kalibr_camchain(ds, tmp_path / "camchain-imucam.yaml", timeshift_s=shift / 1e9)
    imu_yaml = tmp_path / "imu.yaml"
    imu_yaml.write_text(yaml.safe_dump({"accelerometer_noise_density": 0.0028,
                                        "accelerometer_random_walk": 0.00086,
                                        "gyroscope_noise_density": 0.00016,
                                        "gyroscope_random_walk": 0.000022,
                                        "update_rate": 200.0}))
    with pytest.raises(InputError) as e:  # no intrinsics anywhere
        import_asl(ds.root, tmp_path / "x.mcap")
    assert e.value.field == "intrinsics"
    out = tmp_path / "rec.mcap"
    rep = import_asl(ds.root, out, tmp_path / "ref",
                     AslImportOptions(calibration=chain, imu_calibration=imu_yaml))
    assert rep.dropped_frames == 1 and rep.frames == 9
    with Recording(out) as rec:
        cal = rec.calibration
        imu = rec.imu()
        assert 4 * 50_000_000 + ds.t0_ns not in set(rec.frame_timestamps_ns.tolist())
    assert cal.time_offset_ns == -shift
    assert cal.extra["imu_noise"]["gyroscope_noise_density"] == 0.00016
    assert rigid_close(cal["left"].cam_from_rig, ds.cam1_from_cam0, 1e-9)
    assert rigid_close(cal.imu_from_rig, ds.body_from_cam0, 1e-9)
    for name, src in zip(("mid", "left"), ds.models):
        assert np.allclose(cal[name].model.params, equidistant_target(src).params, atol=1e-9)
    # On the camera clock the IMU samples fall at the simulated times.
    assert np.array_equal(imu.on_camera_clock(cal.time_offset_ns).timestamps_ns,
                          ds.ns(ds.imu_t))
    X = read_cluster_from_rig(tmp_path / "ref" / "cluster_from_rig.json")
    assert rigid_close(X, ds.body_from_cam0, 1e-9)


# ----------------------------------------------------------------------------- TUM-VI
def test_tumvi_equidistant_cameras_are_kept(asl_equidistant: AslDataset, tmp_path: Path) -> None:
    out = tmp_path / "rec.mcap"
    rep = import_asl(asl_equidistant.root, out, None, AslImportOptions(flavour="tumvi"))
    assert [rep.cameras[n]["method"] for n in ("mid", "left")] == ["kept", "kept"]
    with Recording(out) as rec:
        cal = rec.calibration
        assert rec.metadata["device"] == "tumvi (imported)"
        for name, src in zip(("mid", "left"), asl_equidistant.models):
            assert np.array_equal(cal[name].model.params, src.params)
        for i in (0, 5):
            f = rec.frame(i)
            for name, key in (("mid", "cam0"), ("left", "cam1")):
                assert np.array_equal(f.image(name), asl_equidistant.images[i][key])  # 16 -> 8 bit
    assert cal["left"].center_in_rig[0] == pytest.approx(-0.11, abs=1e-12)


def test_tumvi_finds_the_dso_camchain(asl_equidistant: AslDataset, tmp_path: Path) -> None:
    root = tmp_path / "dataset-room1_512_16"
    shutil.copytree(asl_equidistant.root, root)
    for cam in ("cam0", "cam1"):  # TUM-VI-like sensor files: T_BS only
        p = root / "mav0" / cam / "sensor.yaml"
        d = yaml.safe_load("\n".join(p.read_text().splitlines()[1:]))
        p.write_text(yaml.safe_dump({"sensor_type": "camera", "T_BS": d["T_BS"]}))
    (root / "dso").mkdir()
    kalibr_camchain(asl_equidistant, root / "dso" / "camchain.yaml")
    rep = import_asl(root, tmp_path / "rec.mcap", None, AslImportOptions(flavour="tumvi"))
    assert any("dso/camchain.yaml" in n for n in rep.notes)
    with Recording(tmp_path / "rec.mcap") as rec:
        assert np.array_equal(rec.calibration.mid.model.params, asl_equidistant.models[0].params)


# ----------------------------------------------------------------------------- bad input
def test_bad_folders_are_input_errors(asl_equidistant: AslDataset, tmp_path: Path) -> None:
    root = tmp_path / "ds"
    shutil.copytree(asl_equidistant.root, root)
    mav = root / "mav0"
    # --reference without a ground truth
    shutil.rmtree(mav / "state_groundtruth_estimate0")
    with pytest.raises(InputError) as e:
        import_asl(root, tmp_path / "b.mcap", tmp_path / "ref")
    assert "state_groundtruth_estimate0" in str(e.value)
    # an unsupported distortion model, named with its field
    p = mav / "cam1" / "sensor.yaml"
    p.write_text(p.read_text().replace("equidistant", "fov"))
    with pytest.raises(InputError) as e:
        import_asl(root, tmp_path / "c.mcap")
    assert e.value.field == "distortion_model" and "cam1" in str(e.value.topic)
    # only one camera
    shutil.rmtree(mav / "cam1")
    with pytest.raises(InputError) as e:
        import_asl(root, tmp_path / "d.mcap")
    assert e.value.field == "cam1"
    with pytest.raises(InputError):
        import_asl(tmp_path / "nowhere", tmp_path / "e.mcap")
