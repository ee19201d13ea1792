"""The real Aria clips of ../shared/realdata/aria/ -> recordings (skipped when absent)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from megovista_core.errors import InputError
from megovista_core.eval.protocol import read_cluster_from_rig
from megovista_core.importers.aria import AriaImportOptions, import_aria
from megovista_core.importers.aria_hands import ARIA_TO_CONTRACT, contract_joints
from megovista_core.importers.imu import up_axis_check
from megovista_core.importers.source_cameras import Fisheye624
from megovista_core.labels.trajectory import read_tum
from megovista_core.recording.reader import ImuData, Recording
from megovista_core.recording.validate import validate_recording

from .conftest import ARIA_GEN1, ARIA_GEN2, Imported, aria_available

pytestmark = [pytest.mark.realdata,
              pytest.mark.skipif(not aria_available(),
                                 reason="needs projectaria_tools and ../shared/realdata/aria/")]


@pytest.fixture(scope="module")
def gen2(tmp_path_factory: pytest.TempPathFactory) -> Imported:
    out = tmp_path_factory.mktemp("aria_gen2")
    rep = import_aria(ARIA_GEN2, out / "gen2.mcap", out / "reference")
    return Imported(rep, out / "gen2.mcap", out / "reference")


def _provider():
    from projectaria_tools.core import data_provider

    return data_provider.create_vrs_data_provider(str(ARIA_GEN2))


def test_fisheye624_matches_projectaria_tools() -> None:
    calib = _provider().get_device_calibration()
    rng = np.random.default_rng(0)
    for label in ("slam-front-left", "slam-front-right", "slam-side-left", "slam-side-right"):
        c = calib.get_camera_calib(label)
        w, h = (int(x) for x in c.get_image_size())
        m = Fisheye624.from_aria_params(c.get_projection_params(), w, h)
        uv = rng.uniform(0, w - 1, (300, 2))
        uv = uv[np.hypot(uv[:, 0] - m.cx, uv[:, 1] - m.cy) < c.get_valid_radius()]
        rays, ok = m.unproject(uv)
        assert ok.all()
        ref = np.array([np.asarray(c.unproject_no_checks(q)).ravel() for q in uv])
        ref /= np.linalg.norm(ref, axis=1, keepdims=True)
        assert np.abs(rays - ref).max() < 1e-12
        ours, _ = m.project(rays)
        theirs = np.array([np.asarray(c.project_no_checks(r)).ravel() for r in rays])
        assert np.abs(ours - theirs).max() < 1e-9


def test_gen2_clip_imports_and_validates(gen2: Imported) -> None:
    s = validate_recording(gen2.recording)
    assert s.cameras == ["mid", "left", "right"] and s.num_frames == 9
    assert s.fps == pytest.approx(30.0, rel=0.01) and s.imu_rate_hz == pytest.approx(799, rel=0.01)
    rep = gen2.report
    assert rep.camera_map == {"mid": "slam-front-left", "left": "slam-side-left",
                              "right": "slam-front-right", "imu": "imu-left"}
    for name in ("mid", "left", "right"):
        cam = rep.cameras[name]
        err = cam["refit_error"]
        # FISHEYE624's tangential and thin-prism terms are beyond KB4: resampled.
        assert 0.1 < err["rms_px"] < 0.5 and 0.3 < err["max_px"] < 1.5
        assert cam["method"] == "refit+resampled" and err["n_unmapped"] == 0
        assert err["n_pixels"] > 240_000
    with Recording(gen2.recording) as rec:
        cal = rec.calibration
        assert rec.metadata["device"] == "aria gen2 (imported)"
    # Extrinsics are Aria's: mid is the device frame's origin camera.
    dc = _provider().get_device_calibration()
    T = np.asarray(dc.get_camera_calib("slam-front-right").get_transform_device_camera()
                   .to_matrix())
    assert np.allclose(cal["right"].rig_from_cam.matrix(), T, atol=1e-9)


def test_gen2_imu_is_specific_force_on_the_device_clock(gen2: Imported) -> None:
    """The accelerometer, carried into the VIO's gravity-aligned odometry frame through the
    imported calibration and reference, reads +9.81 m/s² up."""
    with Recording(gen2.recording) as rec:
        cal = rec.calibration
        imu = rec.imu()
        frames = rec.frame_timestamps_ns.copy()
    assert cal.time_offset_ns == 0
    assert imu.timestamps_ns[0] < frames[0] < frames[-1] < imu.timestamps_ns[-1]
    ref = read_tum(gen2.reference / "head_cluster.tum")
    X = read_cluster_from_rig(gen2.reference / "cluster_from_rig.json")
    k = np.clip(np.searchsorted(ref.timestamps_ns, imu.timestamps_ns), 0, len(ref) - 1)
    R_world_rig = ref.R[k] @ X.R
    R_world_imu = R_world_rig @ cal.imu_from_rig.R.T
    up = up_axis_check(imu, R_world_imu)
    assert abs(up["mean_specific_force_up"] - 9.81) < 0.5 and up["angle_to_up_deg"] < 5.0
    flipped = up_axis_check(ImuData(imu.timestamps_ns, imu.angular_velocity,
                                    -imu.linear_acceleration), R_world_imu)
    assert flipped["mean_specific_force_up"] < -9.0


def test_gen2_hand_tracking_becomes_detections(gen2: Imported) -> None:
    lines = [json.loads(l) for l in Path(gen2.report.detections).read_text().splitlines()]
    with Recording(gen2.recording) as rec:
        frames = rec.frame_timestamps_ns.tolist()
        mid = rec.calibration.mid.model
        rig_from_device = rec.calibration.mid.cam_from_rig  # mid is the device origin
    assert [d["timestamp_ns"] for d in lines] == frames
    hands = [h for d in lines for h in d["hands"]]
    assert len(hands) >= 9 and {h["handedness"] for h in hands} <= {"left", "right"}
    for h in hands:
        kp = np.array(h["keypoints"])
        assert kp.shape == (21, 3) and kp[1, 2] == 0.0  # thumb CMC is not tracked by Aria
        seen = kp[:, 2] > 0
        assert seen.sum() >= 5 and np.all(mid.in_image(kp[seen, :2]))
        u0, v0, u1, v1 = h["bbox"]
        assert np.all((kp[seen, 0] >= u0) & (kp[seen, 0] <= u1) & (kp[seen, 1] >= v0)
                      & (kp[seen, 1] <= v1))
        assert 0.9 < h["score"] <= 1.0
    # The wrist lands where Aria's own model puts it, carried into the KB4 image.
    p = _provider()
    c = p.get_device_calibration().get_camera_calib("slam-front-left")
    sample = p.get_hand_pose_data_by_index(p.get_stream_id_from_label("handtracking"), 4)
    wrist = np.asarray(sample.left_hand.landmark_positions_device)[5]
    uv_aria = np.asarray(c.project_no_checks(rig_from_device.apply(wrist))).ravel()
    ray = np.asarray(c.unproject_no_checks(uv_aria)).ravel()
    uv_kb, _ = mid.project(ray)
    left = next(h for h in lines[4]["hands"] if h["handedness"] == "left")
    assert np.abs(np.array(left["keypoints"][0][:2]) - uv_kb).max() < 1e-6


def test_contract_joint_order_from_aria_landmarks() -> None:
    lm = np.arange(63, dtype=float).reshape(21, 3)
    joints, tracked = contract_joints(lm)
    assert np.array_equal(joints[0], lm[5]) and np.array_equal(joints[4], lm[0])  # wrist, thumb tip
    assert np.array_equal(joints[8], lm[1]) and np.array_equal(joints[20], lm[4])  # tips
    assert np.array_equal(joints[5], lm[8]) and np.array_equal(joints[17], lm[17])  # MCPs
    assert not tracked[1] and tracked.sum() == 20
    assert sorted(a for a in ARIA_TO_CONTRACT if a is not None) == [i for i in range(20)]


def test_gen1_clip_is_a_two_camera_rig(tmp_path: Path) -> None:
    if not ARIA_GEN1.is_file():
        pytest.skip("no Gen1 clip in ../shared/realdata/aria/")
    rep = import_aria(ARIA_GEN1, tmp_path / "gen1.mcap")
    s = validate_recording(tmp_path / "gen1.mcap")
    assert s.cameras == ["mid", "right"] and s.num_frames == 4
    assert rep.camera_map["imu"] == "imu-right" and s.imu_rate_hz == pytest.approx(1000, rel=0.01)
    assert rep.detections is None and any("no on-device hand tracking" in n for n in rep.notes)
    with pytest.raises(InputError):  # Gen1 VRS has no VIO for a reference
        import_aria(ARIA_GEN1, tmp_path / "again.mcap", tmp_path / "ref")


def test_unknown_camera_is_an_input_error(tmp_path: Path) -> None:
    with pytest.raises(InputError) as e:
        import_aria(ARIA_GEN2, tmp_path / "x.mcap", None,
                    AriaImportOptions(cameras={"mid": "slam-front-left", "right": "nope"}))
    assert e.value.field == "right"
