"""The simulator: determinism, file contracts, and physical consistency of what it writes."""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader

from megovista_core.geometry.se3 import Rigid3
from megovista_core.geometry.so3 import angle_between
from megovista_core.labels.hands_table import read_hands_csv
from megovista_core.labels.trajectory import read_tum
from megovista_core.mano.anatomy import pose_to_anatomical, rom_limits_rad
from megovista_core.mano.layer import builtin_hand_layer
from megovista_core.recording.reader import Recording
from megovista_core.recording.validate import validate_recording
from megovista_core.sim.episode import Episode
from megovista_core.sim.imu import GRAVITY
from megovista_core.sim.rig_model import make_device
from tests.conftest import TINY


def test_recording_is_valid_and_opens_with_plain_mcap(tiny_episode: Path) -> None:
    summary = validate_recording(tiny_episode / "recording.mcap")
    assert summary.num_frames == 30
    assert summary.cameras == ["mid", "left", "right"]
    assert abs(summary.fps - 30.0) < 1e-6
    assert abs(summary.imu_rate_hz - 500.0) < 1e-3
    topics = set()
    with open(tiny_episode / "recording.mcap", "rb") as f:
        for _schema, channel, _message in make_reader(f).iter_messages():
            topics.add(channel.topic)
    assert topics == {"/cam/mid", "/cam/left", "/cam/right", "/imu"}


def test_deterministic_per_seed(tmp_path: Path) -> None:
    from megovista_core.sim.episode import simulate_episode

    cfg = replace(TINY, seconds=0.2)
    simulate_episode(cfg, tmp_path / "a")
    simulate_episode(cfg, tmp_path / "b")
    for rel in ("recording.mcap", "detections.jsonl", "reference/head_cluster.tum",
                "reference/hands.csv", "truth/world_from_rig.tum", "truth/hands_world.csv"):
        assert (tmp_path / "a" / rel).read_bytes() == (tmp_path / "b" / rel).read_bytes(), rel
    other = replace(cfg, seed=cfg.seed + 1)
    simulate_episode(other, tmp_path / "c")
    assert (tmp_path / "a" / "recording.mcap").read_bytes() != (tmp_path / "c" / "recording.mcap").read_bytes()


def test_reference_matches_truth_through_cluster_from_rig(tiny_episode: Path) -> None:
    truth = read_tum(tiny_episode / "truth" / "world_from_rig.tum")
    cluster = read_tum(tiny_episode / "reference" / "head_cluster.tum")
    X = Rigid3.from_dict(json.loads((tiny_episode / "truth" / "cluster_from_rig.json").read_text()))
    # Reference samples at 120 Hz coincide with every 30 fps frame (every 4th sample).
    idx = np.searchsorted(cluster.timestamps_ns, truth.timestamps_ns)
    assert np.all(np.abs(cluster.timestamps_ns[idx] - truth.timestamps_ns) <= 1)
    R = cluster.R[idx] @ X.R
    t = cluster.t[idx] + np.einsum("nij,j->ni", cluster.R[idx], X.t)
    assert np.abs(t - truth.t).max() < 1e-6
    assert np.degrees(angle_between(R, truth.R)).max() < 1e-5
    dt = np.diff(cluster.timestamps_ns) * 1e-9
    assert np.allclose(dt, 1 / 120, atol=1e-8)


def test_imu_is_consistent_with_the_motion(tiny_episode: Path) -> None:
    ep = Episode(TINY)
    with Recording(tiny_episode / "recording.mcap") as rec:
        imu = rec.imu()
        calib = rec.calibration
    t = (imu.timestamps_ns - ep.t0_ns) * 1e-9
    head_from_imu = ep.device.head_from_rig @ calib.imu_from_rig.inverse()
    R_wi = ep.motion.rotation(t) @ head_from_imu.R
    # Integrated gyro reproduces the rotation over 0.5 s to within noise and bias.
    i0, i1 = 100, 350
    R = np.eye(3)
    from megovista_core.geometry.so3 import so3_exp
    for k in range(i0, i1):
        R = R @ so3_exp(imu.angular_velocity[k] * (t[k + 1] - t[k]))
    assert np.degrees(angle_between(R, R_wi[i0].T @ R_wi[i1])) < 0.5
    # Specific force in the world is gravity-up plus the (small) head acceleration.
    f_world = np.einsum("nij,nj->ni", R_wi, imu.linear_acceleration)
    assert abs(np.median(f_world[:, 2]) - GRAVITY) < 0.3
    assert np.abs(np.median(f_world[:, :2], axis=0)).max() < 0.3


def test_device_geometry_per_day() -> None:
    d0 = make_device(0, 400, 400)
    d0b = make_device(0, 400, 400)
    d1 = make_device(1, 400, 400)
    assert d0.calibration.to_json() == d0b.calibration.to_json()
    assert d0.calibration.to_json() != d1.calibration.to_json()
    for dev in (d0, d1):
        for side in ("left", "right"):
            cam = dev.calibration[side]
            c = cam.center_in_rig
            assert 0.06 <= abs(c[0]) <= 0.08 + 1e-3         # lateral offset in the MID frame
            yaw = np.degrees(np.arccos(cam.cam_from_rig.R[2, 2]))
            assert 20 <= yaw <= 36
        mid = dev.calibration.mid.model
        # The 190° lens: 95° from the axis lands inside the image.
        r95 = mid.radius(np.radians(95.0)) * mid.fx
        assert 0.4 * 400 < r95 < 0.5 * 400
    # Days differ by small mounting offsets only.
    rel = d0.calibration["left"].cam_from_rig.inverse().t - d1.calibration["left"].cam_from_rig.inverse().t
    assert np.linalg.norm(rel) < 0.005
    assert d0.cluster_from_rig.to_dict() != d1.cluster_from_rig.to_dict()


def test_head_motion_is_rotation_dominated_and_smooth() -> None:
    ep = Episode(replace(TINY, seconds=30.0, seed=2))
    t = np.arange(0, 30, 1 / 500)
    w = np.degrees(np.linalg.norm(ep.motion.angular_velocity_world(t), axis=1))
    assert 100 < w.max() < 260
    R, p = ep.world_from_rig(t)
    yaw = np.degrees(np.unwrap(np.arctan2(R[:, 1, 2], R[:, 0, 2])))
    assert 40 < np.ptp(yaw) < 150
    assert np.ptp(p, axis=0).max() < 0.4      # centimetres to decimetres, never metres
    # C² smooth: second differences of position stay small at 500 Hz.
    acc = np.diff(p, 2, axis=0) * 500**2
    assert np.abs(acc).max() < 30.0


def test_hands_in_reach_and_within_range_of_motion(tiny_episode: Path) -> None:
    ep = Episode(TINY)
    hands = read_hands_csv(tiny_episode / "truth" / "hands_world.csv")
    _, p = ep.world_from_rig(ep.frame_times)
    for side, h in hands.items():
        d = np.linalg.norm(h.joints[:, 0] - p, axis=1)
        assert d.min() > 0.2 and d.max() < 0.65
    mano = np.load(tiny_episode / "truth" / "hands_mano.npz")
    lim = rom_limits_rad()
    for side in ("left", "right"):
        layer = builtin_hand_layer(side)
        j = layer.joints_numpy(mano[f"{side}_global_orient"], mano[f"{side}_hand_pose"],
                               mano[f"{side}_betas"], mano[f"{side}_transl"])
        assert np.abs(j - hands[side].joints).max() < 1e-5
        ang = pose_to_anatomical(mano[f"{side}_hand_pose"], side)
        flex = ang[..., 0]
        assert np.all(flex >= lim[:, 0, 0] - np.radians(5)) and np.all(flex <= lim[:, 0, 1] + np.radians(5))
    by = read_hands_csv(tiny_episode / "truth" / "bystanders_world.csv")
    assert set(by) == {"bystander0_left", "bystander0_right"}
    for h in by.values():
        d = np.linalg.norm(h.joints[:, 0] - p, axis=1)
        assert d.min() > 0.7 and d.max() < 1.6


def test_detections_follow_the_contract(tiny_episode: Path) -> None:
    lines = [json.loads(x) for x in (tiny_episode / "detections.jsonl").read_text().splitlines()]
    with Recording(tiny_episode / "recording.mcap") as rec:
        ts = rec.frame_timestamps_ns
    assert [d["timestamp_ns"] for d in lines] == list(ts)
    n_hands = 0
    for d in lines:
        for h in d["hands"]:
            n_hands += 1
            assert set(h) == {"bbox", "score", "handedness", "keypoints"}
            u0, v0, u1, v1 = h["bbox"]
            assert 0 <= u0 < u1 < 160 and 0 <= v0 < v1 < 160
            assert h["handedness"] in ("left", "right")
            assert len(h["keypoints"]) == 21 and all(len(k) == 3 for k in h["keypoints"])
            assert 0 < h["score"] <= 1
    assert n_hands >= len(lines)  # the wearer's hands are in view most of the time


def test_rendered_geometry_matches_the_model(tiny_episode: Path) -> None:
    """Projected truth joints land on their hand in the id buffer; ranges are exact."""
    ep = Episode(TINY)
    renderer = ep.renderer()
    outs, states = ep.render(renderer, 10)
    mid = outs["mid"]
    model = ep.device.calibration.mid.model
    cam_from_world = ep.world_from_cam(float(ep.frame_times[10]), "mid").inverse()
    gaps = []
    for side, gid in (("left", 1), ("right", 2)):
        jc = cam_from_world.apply(states["wearer"][side].joints[0])
        uv, valid = model.project(jc)
        ok = valid & model.in_image(uv, margin=1)
        for (u, v), p in zip(uv[ok], jc[ok]):
            px = int(round(u)), int(round(v))
            if mid.ids[px[1], px[0]] == gid:
                gaps.append(np.linalg.norm(p) - mid.range[px[1], px[0]])
    # The skin lies in front of the bone axis by a finger's, the palm's or the wrist's half-
    # thickness (self-occlusion aside).
    assert len(gaps) >= 5
    assert min(gaps) > -0.01 and 0.0 < np.median(gaps) < 0.03
    # Pixels beyond the 95° half-field are black and have no range.
    rays, valid = model.pixel_grid_rays()
    outside = np.degrees(np.arccos(np.clip(rays[..., 2], -1, 1))) > 95.5
    assert np.all(mid.image[outside] == 0) and np.all(np.isinf(mid.range[outside]))
    # A floor pixel: the range is the analytic ray–plane distance.
    world_from_cam = cam_from_world.inverse()
    d_world = rays @ world_from_cam.R.T
    floor_t = -world_from_cam.t[2] / np.where(d_world[..., 2] < -1e-6, d_world[..., 2], np.nan)
    room_pix = (mid.ids == 0) & np.isfinite(floor_t) & (np.abs(mid.range - floor_t) < 1e-3)
    assert room_pix.sum() > 20


def test_invalid_configurations_are_refused() -> None:
    from megovista_core.errors import InputError

    for bad in (replace(TINY, seconds=0), replace(TINY, width=10), replace(TINY, cameras=("mid",)),
                replace(TINY, image_format="bmp"), replace(TINY, bystanders=-1)):
        with pytest.raises(InputError):
            bad.validate()


def test_two_camera_rig_without_imu(tmp_path: Path) -> None:
    from megovista_core.sim.episode import simulate_episode

    cfg = replace(TINY, seconds=0.3, cameras=("mid", "right"), with_imu=False, bystanders=0)
    simulate_episode(cfg, tmp_path)
    s = validate_recording(tmp_path / "recording.mcap")
    assert s.cameras == ["mid", "right"] and s.imu_samples == 0


def test_touch_brings_a_bystander_hand_to_the_wearer() -> None:
    ep = Episode(replace(TINY, seconds=6.0, touch=True, bystanders=1))
    t = np.array([0.5, 0.35 * 6.0 + 0.75])      # before, and in the middle of the touch
    st = ep.hand_states(t)
    d = np.linalg.norm(st["bystander0"]["right"].joints[:, 9] - st["wearer"]["left"].joints[:, 9], axis=1)
    assert d[0] > 0.3 and d[1] < 0.05
    plain = Episode(replace(TINY, seconds=6.0, bystanders=1)).hand_states(t)
    assert np.allclose(plain["wearer"]["left"].joints, st["wearer"]["left"].joints)
