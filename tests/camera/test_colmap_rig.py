"""COLMAP export: rig_config.json read back by pycolmap, and pycolmap's own fisheye projection.

These tests also pin down facts about pycolmap 4.2.1 that the head stage relies on (see the
docstring of :mod:`megovista_core.camera.colmap_rig`): COLMAP's pixel convention and what it
does with rays at or beyond 90° from the optical axis.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pycolmap
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from megovista_core.camera.colmap_rig import (
    COLMAP_PIXEL_OFFSET,
    colmap_camera,
    export_colmap_rig_config,
    from_colmap_pixels,
    kannala_brandt_from_colmap,
    to_colmap_pixels,
)
from megovista_core.camera.kannala_brandt import KannalaBrandt

SETTINGS = settings(derandomize=True, database=None, deadline=None, max_examples=40,
                    suppress_health_check=[HealthCheck.too_slow])


def _dirs(theta: np.ndarray, phi: np.ndarray) -> np.ndarray:
    return np.stack([np.sin(theta) * np.cos(phi), np.sin(theta) * np.sin(phi), np.cos(theta)], -1)


@pytest.mark.parametrize("offset", [COLMAP_PIXEL_OFFSET, 0.0])
def test_rig_config_read_back_by_pycolmap(rig, tmp_path: Path, offset: float) -> None:
    path = tmp_path / "rig_config.json"
    export_colmap_rig_config(rig, path, pixel_offset=offset)
    raw = json.loads(path.read_text())
    assert isinstance(raw, list) and len(raw) == 1 and len(raw[0]["cameras"]) == 3
    assert raw[0]["cameras"][0] == {
        "image_prefix": "mid/", "ref_sensor": True, "camera_model_name": "OPENCV_FISHEYE",
        "camera_params": [250.0, 251.0, 320.3 + offset, 239.7 + offset, 0.02, -0.005, 0.001, -0.0002]}
    cfgs = pycolmap.read_rig_config(path)
    assert len(cfgs) == 1
    cams = cfgs[0].cameras
    assert [c.image_prefix for c in cams] == ["mid/", "left/", "right/"]
    assert [c.ref_sensor for c in cams] == [True, False, False]
    assert cams[0].cam_from_rig is None
    for c, name in zip(cams, rig.names):
        model = rig[name].model
        assert c.camera.model_name == "OPENCV_FISHEYE"
        want = model.params + np.array([0, 0, offset, offset, 0, 0, 0, 0])
        np.testing.assert_array_equal(c.camera.params, want)
        assert c.camera.has_prior_focal_length
        if name != "mid":
            pose = rig[name].cam_from_rig
            # COLMAP does not normalise the quaternion it reads: the export must be unit.
            assert c.cam_from_rig.rotation.norm() == pytest.approx(1.0, abs=1e-15)
            np.testing.assert_allclose(c.cam_from_rig.rotation.matrix(), pose.R, atol=1e-15)
            np.testing.assert_allclose(c.cam_from_rig.translation, pose.t, atol=1e-15)


def test_rig_config_prefix_format(rig, tmp_path: Path) -> None:
    export_colmap_rig_config(rig, tmp_path / "r.json", image_prefix_fmt="cam_{name}_")
    cams = pycolmap.read_rig_config(tmp_path / "r.json")[0].cameras
    assert [c.image_prefix for c in cams] == ["cam_mid_", "cam_left_", "cam_right_"]


def test_apply_rig_config_groups_frames(rig, tmp_path: Path) -> None:
    """The exported file drives ``apply_rig_config``: one rig, one frame per image stem."""
    export_colmap_rig_config(rig, tmp_path / "rig_config.json")
    db = pycolmap.Database.open(str(tmp_path / "database.db"))
    ids = {}
    for name in rig.names:
        ids[name] = db.write_camera(colmap_camera(rig[name].model))
        for f in range(3):
            db.write_image(pycolmap.Image(name=f"{name}/f{f:06d}.jpg", camera_id=ids[name]))
    pycolmap.apply_rig_config(pycolmap.read_rig_config(tmp_path / "rig_config.json"), db)
    assert db.num_rigs() == 1 and db.num_frames() == 3
    (r,) = db.read_all_rigs()
    assert r.ref_sensor_id.id == ids["mid"]
    for name in ("left", "right"):
        sensor = next(s for s in r.non_ref_sensors if s.id == ids[name])
        np.testing.assert_allclose(r.sensor_from_rig(sensor).matrix(),
                                   rig[name].cam_from_rig.matrix()[:3], atol=1e-15)
    assert all(len(fr.data_ids) == 3 for fr in db.read_all_frames())
    # Cameras keep their size (the rig config has none).
    cam = db.read_camera(ids["left"])
    assert (cam.width, cam.height) == (800, 600)
    db.close()


def test_colmap_camera(fisheye) -> None:
    cam = colmap_camera(fisheye, camera_id=7)
    assert cam.model_name == "OPENCV_FISHEYE" and cam.camera_id == 7
    assert cam.has_prior_focal_length
    assert (cam.width, cam.height) == (fisheye.width, fisheye.height)
    np.testing.assert_array_equal(cam.params[[0, 1, 4, 5, 6, 7]], fisheye.params[[0, 1, 4, 5, 6, 7]])
    np.testing.assert_array_equal(cam.params[2:4], fisheye.params[2:4] + 0.5)
    back = kannala_brandt_from_colmap(cam)
    np.testing.assert_allclose(back.params, fisheye.params, atol=1e-13)
    uv = np.array([[1.0, 2.0]])
    np.testing.assert_array_equal(from_colmap_pixels(to_colmap_pixels(uv)), uv)


@SETTINGS
@given(data=st.data(), seed=st.integers(0, 2**31 - 1))
def test_pycolmap_projection_agrees_in_front(fisheye_strategy, data, seed) -> None:
    """img_from_cam == our project (+0.5 px) to 1e-9 px for all θ < 90°, and its inverse too."""
    model: KannalaBrandt = data.draw(fisheye_strategy)
    cam = colmap_camera(model)
    rng = np.random.default_rng(seed)
    theta = np.concatenate([rng.uniform(0.0, math.pi / 2, 300), [0.0, 1e-8, math.pi / 2 - 1e-6]])
    theta = theta[theta < math.pi / 2]
    p = _dirs(theta, rng.uniform(-math.pi, math.pi, theta.shape)) * rng.uniform(0.1, 10.0, (len(theta), 1))
    ours, valid = model.project(p)
    assert valid.all()
    theirs = cam.img_from_cam(p)
    assert np.abs(from_colmap_pixels(theirs) - ours).max() < 1e-9
    # And COLMAP's unprojection of our pixels gives our rays (up to just below 90°).
    rays = cam.cam_ray_from_img(to_colmap_pixels(ours))
    np.testing.assert_allclose(rays, p / np.linalg.norm(p, axis=-1, keepdims=True), atol=1e-9)


def test_pycolmap_beyond_90_degrees(fisheye) -> None:
    """What pycolmap 4.2.1 does with θ >= 90° (points at or behind the image plane)."""
    cam = colmap_camera(fisheye)
    phi = 0.9
    deg = np.array([90.0, 90.5, 95.0, 100.0, 120.0])
    p = _dirs(np.radians(deg), np.full(len(deg), phi))
    ours, valid = fisheye.project(p)
    assert valid.all()  # our model projects all of them (θ_max ≈ 136°)
    # 1. With the default cheirality check: None / NaN for z <= 0.
    assert all(cam.img_from_cam(x) is None for x in p)
    assert np.isnan(cam.img_from_cam(p)).all()
    # 2. Without it, z < 0 projects like its mirror -X: at 180° - θ on the opposite side.
    theirs = cam.img_from_cam(p[1:], check_cheirality=False)
    mirror, _ = fisheye.project(_dirs(np.radians(180.0 - deg[1:]), np.full(len(deg) - 1, phi + math.pi)))
    np.testing.assert_allclose(from_colmap_pixels(theirs), mirror, atol=1e-6)
    assert np.isnan(cam.img_from_cam(p[:1], check_cheirality=False)).all()  # exactly z = 0
    # 3. Unprojecting the true pixels of those rays gives wrong, forward-facing rays.
    rays = cam.cam_ray_from_img(to_colmap_pixels(ours[1:]))
    assert (rays[:, 2] > 0).all()
    err = np.degrees(np.arccos(np.clip(np.einsum("ni,ni->n", rays, p[1:]), -1, 1)))
    assert (err > 30.0).all()
    # Its normalised "plane" coordinates have norm θ there, not tan θ.
    xy = cam.cam_from_img(to_colmap_pixels(ours[1:]))
    np.testing.assert_allclose(np.linalg.norm(xy, axis=-1), np.radians(deg[1:]), atol=1e-9)


def test_colmap_pixel_convention() -> None:
    """COLMAP's SIFT puts a blob centred on pixel (60, 70) at (60.5, 70.5)."""
    yy, xx = np.mgrid[0:160, 0:160]
    img = np.exp(-((xx - 60.0) ** 2 + (yy - 70.0) ** 2) / (2 * 4.0**2)).astype(np.float32)
    extractor = pycolmap.FeatureExtractor.create(pycolmap.FeatureExtractionOptions(),
                                                 pycolmap.Device.cpu)
    kp, _ = extractor.extract_from_float32_array(img)
    xy = np.array([[k.x, k.y] for k in kp])
    assert len(xy) > 0
    np.testing.assert_allclose(xy.mean(0), [60.0 + COLMAP_PIXEL_OFFSET, 70.0 + COLMAP_PIXEL_OFFSET],
                               atol=0.02)
