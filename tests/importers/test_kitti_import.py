"""KITTI odometry folders (rendered by the simulator) -> recording + reference."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest

from megovista_core.cli import main
from megovista_core.errors import InputError
from megovista_core.geometry.se3 import Rigid3
from megovista_core.geometry.so3 import so3_exp
from megovista_core.importers.kitti import (KittiImportOptions, decompose_projection,
                                            import_kitti)
from megovista_core.importers.resample import equidistant_target
from megovista_core.labels.trajectory import PoseTrajectory, read_tum, write_tum
from megovista_core.recording.reader import Recording
from megovista_core.recording.validate import validate_recording

from .conftest import Imported, ecc_displacement, rigid_close
from .synth import KittiDataset, render_views


def test_recording_calibration_and_baseline(kitti_small: KittiDataset,
                                            kitti_small_import: Imported) -> None:
    s = validate_recording(kitti_small_import.recording)
    assert s.cameras == ["mid", "right"] and s.num_frames == 12 and s.imu_samples == 0
    assert s.fps == pytest.approx(10.0)
    with Recording(kitti_small_import.recording) as rec:
        cal = rec.calibration
        assert not rec.has_imu and cal.imu_from_rig is None
        assert np.array_equal(rec.frame_timestamps_ns, np.arange(12) * 100_000_000)
    assert rigid_close(cal["right"].cam_from_rig,
                       Rigid3(np.eye(3), np.array([-kitti_small.baseline_m, 0, 0])), 1e-12)
    want = equidistant_target(kitti_small.model)
    for n in ("mid", "right"):
        assert np.allclose(cal[n].model.params, want.params, atol=1e-9)
    assert kitti_small_import.report.camera_map == {"mid": "image_0", "right": "image_1"}


def test_images_are_the_scene_seen_through_the_kb4_calibration(
        kitti_small: KittiDataset, kitti_small_import: Imported) -> None:
    from megovista_core.sim.episode import Episode, SimConfig

    ep = Episode(SimConfig(seed=3, seconds=1.0, fps=10.0, width=64, height=64, workers=1))
    with Recording(kitti_small_import.recording) as rec:
        cal = rec.calibration
        frame = rec.frame(5)
        imported = {n: frame.image(n) for n in cal.names}
    W = kitti_small.world_from_cam0

    def poses(t: float) -> dict[str, Rigid3]:
        w = Rigid3.from_matrix(W[5])
        return {n: w @ cal[n].cam_from_rig.inverse() for n in cal.names}

    direct = render_views(ep, {n: cal[n].model for n in cal.names}, poses, np.array([0.5]),
                          people=False)[0]
    # 80-px-tall views of nearby walls are too flat for an affine fit: a shift, and the grey
    # levels themselves (the periphery is downsampled from the pinhole's denser pixels).
    for n in cal.names:
        a, b = imported[n], cv2.cvtColor(direct[n], cv2.COLOR_BGR2GRAY)
        valid = (a > 0) & (b > 0)
        assert np.median(np.abs(a.astype(int) - b.astype(int))[valid]) <= 1
        assert ecc_displacement(a, b, valid, cv2.MOTION_TRANSLATION) < 0.05
        shifted = cv2.warpAffine(b, np.float32([[1, 0, 0.3], [0, 1, 0]]), b.shape[::-1],
                                 flags=cv2.INTER_CUBIC)
        assert ecc_displacement(a, shifted, valid, cv2.MOTION_TRANSLATION) > 0.2


def test_reference_and_eval_of_the_truth(kitti_small: KittiDataset, kitti_small_import: Imported,
                                         tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    ref = kitti_small_import.reference
    X = json.loads((ref / "cluster_from_rig.json").read_text())
    assert X == Rigid3.identity().to_dict()
    cl = read_tum(ref / "head_cluster.tum")
    W = kitti_small.world_from_cam0
    rel = np.linalg.inv(W[0]) @ W
    assert np.abs(cl.t - rel[:, :3, 3]).max() < 1e-8 and np.abs(cl.R - rel[:, :3, :3]).max() < 1e-8
    labels = tmp_path / "labels"
    labels.mkdir()
    write_tum(labels / "head_trajectory.tum",
              PoseTrajectory(np.arange(12) * 100_000_000, W[:, :3, :3], W[:, :3, 3]))
    assert main(["eval", str(labels), str(ref), "--cluster-from-rig",
                 str(ref / "cluster_from_rig.json"), "--recording",
                 str(kitti_small_import.recording), "--json"]) == 0
    head = json.loads(capsys.readouterr().out)["head"]["full"]
    assert head["n_frames"] == 12 and head["ate_rmse_mm"] < 1e-3
    assert head["fitted_scale"] == pytest.approx(1.0, abs=1e-9)
    assert kitti_small.path_length_m == pytest.approx(2 * np.pi * 1.6, rel=0.02)


def test_without_times_the_frame_rate_is_given(kitti_small: KittiDataset, tmp_path: Path) -> None:
    root = tmp_path / "seq"
    shutil.copytree(kitti_small.root, root)
    (root / "times.txt").unlink()
    for a, b in (("image_0", "image_l"), ("image_1", "image_r")):
        (root / a).rename(root / b)
    rep = import_kitti(root, tmp_path / "rec.mcap", None, KittiImportOptions(fps=20.0,
                                                                             max_frames=5))
    assert rep.frames == 5 and rep.camera_map == {"mid": "image_l", "right": "image_r"}
    with Recording(tmp_path / "rec.mcap") as rec:
        assert np.array_equal(rec.frame_timestamps_ns, np.arange(5) * 50_000_000)


def test_decompose_projection_recovers_pose() -> None:
    K = np.array([[700.0, 0, 600.5], [0, 701.0, 180.2], [0, 0, 1]])
    R = so3_exp(np.array([0.01, -0.02, 0.005]))
    t = np.array([-0.54, 0.003, -0.002])
    model, pose = decompose_projection(K @ np.hstack([R, t[:, None]]), "P1", "calib.txt")
    assert (model.fx, model.fy, model.cx, model.cy) == pytest.approx((700.0, 701.0, 600.5, 180.2))
    assert rigid_close(pose, Rigid3(R, t), 1e-10)
    with pytest.raises(InputError):
        decompose_projection(np.zeros((3, 4)), "P1", "calib.txt")


def test_bad_sequences_are_input_errors(kitti_small: KittiDataset, tmp_path: Path) -> None:
    root = tmp_path / "seq"
    shutil.copytree(kitti_small.root, root)
    calib = (root / "calib.txt").read_text()
    (root / "calib.txt").write_text("\n".join(l for l in calib.splitlines()
                                              if not l.startswith("P1")))
    with pytest.raises(InputError) as e:
        import_kitti(root, tmp_path / "a.mcap")
    assert e.value.field == "P1"
    (root / "calib.txt").write_text(calib)
    (root / "poses.txt").write_text("\n".join((root / "poses.txt").read_text().splitlines()[:-1]))
    with pytest.raises(InputError) as e:
        import_kitti(root, tmp_path / "b.mcap", tmp_path / "ref")
    assert "poses.txt" in str(e.value)
    (root / "image_1" / "000003.png").unlink()
    with pytest.raises(InputError) as e:
        import_kitti(root, tmp_path / "c.mcap")
    assert e.value.field == "images"
