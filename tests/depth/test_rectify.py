"""Common-rotation rectification: row alignment, remap tables, caching, the MID grid."""

from __future__ import annotations

import numpy as np
import pytest

from megovista_core.camera.rig import CameraCalibration, RigCalibration
from megovista_core.depth.rectify import (
    RectifiedPair,
    RectifyParams,
    RigRectification,
    calibration_key,
    rectifying_rotation,
    rig_rectification,
)
from megovista_core.errors import InputError
from megovista_core.geometry.se3 import Rigid3
from megovista_core.geometry.so3 import so3_exp
from megovista_core.sim.rig_model import make_device


def _common_correspondences(pair: RectifiedPair, rng: np.random.Generator, n: int = 4000):
    """3D points spread over the pair's whole common view, 0.2–5 m deep, and their fisheye
    pixels in both cameras (projected with the calibration, not with the rectification)."""
    ys, xs = np.nonzero(pair.common_mask)
    pick = rng.choice(len(xs), n, replace=False)
    xy = np.stack([xs[pick], ys[pick]], 1).astype(np.float64) + rng.uniform(-0.5, 0.5, (n, 2))
    z = rng.uniform(0.2, 5.0, n)
    d = pair.view.rays(xy)
    X_rect = d / d[:, 2:3] * z[:, None]
    X_rig = X_rect @ pair.rect_from_rig  # rig_from_rect = rect_from_rig^T
    calib = pair._calib  # type: ignore[attr-defined]
    uv_ref, ok_r = calib["mid"].model.project(calib["mid"].cam_from_rig.apply(X_rig))
    uv_par, ok_p = calib[pair.partner].model.project(calib[pair.partner].cam_from_rig.apply(X_rig))
    return X_rect, uv_ref, uv_par, ok_r & ok_p


@pytest.fixture(scope="module")
def rig() -> RigCalibration:
    return make_device(2, 320, 320).calibration


def _with_calib(pair: RectifiedPair, calib: RigCalibration) -> RectifiedPair:
    pair._calib = calib  # type: ignore[attr-defined]
    return pair


def test_rotation_axes_follow_baseline_and_bisector() -> None:
    b = np.array([-0.064, 0.003, -0.005])
    a1 = np.array([0.0, 0.0, 1.0])
    a2 = so3_exp(np.array([0.02, -0.45, 0.01])) @ a1
    R = rectifying_rotation(b, a1, a2)
    np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-12)
    assert np.linalg.det(R) == pytest.approx(1.0, abs=1e-12)
    np.testing.assert_allclose(R[0], b / np.linalg.norm(b), atol=1e-12)
    bis = a1 + a2
    bis -= (bis @ R[0]) * R[0]
    np.testing.assert_allclose(R[2], bis / np.linalg.norm(bis), atol=1e-12)
    with pytest.raises(InputError):
        rectifying_rotation(np.zeros(3), a1, a2)
    with pytest.raises(InputError):
        rectifying_rotation(np.array([0.0, 0.0, 0.06]), a1, a1)


@pytest.mark.parametrize("partner", ["left", "right"])
def test_rows_align_over_whole_common_view(rig: RigCalibration, partner: str) -> None:
    pair = _with_calib(RectifiedPair(rig, partner, RectifyParams()), rig)
    rng = np.random.default_rng(1)
    X, uv_r, uv_p, ok = _common_correspondences(pair, rng)
    assert ok.mean() > 0.99
    xy_r, ok_r = pair.rect_from_ref_pixels(uv_r[ok])
    xy_p, ok_p = pair.rect_from_partner_pixels(uv_p[ok])
    both = ok_r & ok_p
    assert both.mean() > 0.99
    dy = np.abs(xy_r[both, 1] - xy_p[both, 1])
    assert dy.max() < 0.1, dy.max()
    # Disparity is f·B/Z along the baseline.
    disp = xy_r[both, 0] - xy_p[both, 0]
    np.testing.assert_allclose(disp, pair.fb / X[ok][both, 2], rtol=1e-6, atol=1e-6)


def test_rows_align_with_three_axis_mounting_offset(rig: RigCalibration) -> None:
    """A side camera rotated by several degrees about every axis and shifted off the axis."""
    side = rig["left"]
    rig_from_cam = side.rig_from_cam
    bent = Rigid3(so3_exp(np.radians([4.0, -6.0, 5.0])) @ rig_from_cam.R,
                  rig_from_cam.t + np.array([0.0, 0.008, -0.006]))
    cams = dict(rig.cameras)
    cams["left"] = CameraCalibration("left", side.model, bent.inverse())
    calib = RigCalibration(cams, rig.imu_from_rig, 0)
    pair = _with_calib(RectifiedPair(calib, "left", RectifyParams()), calib)
    X, uv_r, uv_p, ok = _common_correspondences(pair, np.random.default_rng(2))
    xy_r, ok_r = pair.rect_from_ref_pixels(uv_r[ok])
    xy_p, ok_p = pair.rect_from_partner_pixels(uv_p[ok])
    both = ok_r & ok_p
    assert np.abs(xy_r[both, 1] - xy_p[both, 1]).max() < 0.1


@pytest.mark.parametrize("which", ["ref", "partner"])
def test_remap_tables_match_the_analytic_map(rig: RigCalibration, which: str) -> None:
    """The tables (rectified pixel -> fisheye pixel) invert the analytic rectification."""
    pair = RectifiedPair(rig, "right", RectifyParams())
    table = pair.map_ref if which == "ref" else pair.map_partner
    valid = pair.valid_ref if which == "ref" else pair.valid_partner
    ys, xs = np.nonzero(valid)
    rng = np.random.default_rng(3)
    pick = rng.choice(len(xs), 3000, replace=False)
    uv = table[ys[pick], xs[pick]].astype(np.float64)
    fn = pair.rect_from_ref_pixels if which == "ref" else pair.rect_from_partner_pixels
    xy, ok = fn(uv)
    assert ok.all()
    err = np.hypot(xy[:, 0] - xs[pick], xy[:, 1] - ys[pick])
    # float32 tables: the round trip is exact to the storage precision.
    assert err.max() < 0.02, err.max()


def test_rectified_images_of_a_point_pattern_share_rows(rig: RigCalibration) -> None:
    """Through the images: small bright blobs at known 3D points, rectified with the remap
    tables, have the same row centroid in both rectified images."""
    pair = _with_calib(RectifiedPair(rig, "left", RectifyParams()), rig)
    X, uv_r, uv_p, ok = _common_correspondences(pair, np.random.default_rng(4), n=3000)
    # Keep points well inside both fisheyes and well separated in the reference.
    sel = np.flatnonzero(ok)[:400]
    imgs = {}
    for name, uv in (("mid", uv_r[sel]), ("left", uv_p[sel])):
        m = rig[name].model
        uu, vv = np.meshgrid(np.arange(m.width), np.arange(m.height))
        img = np.zeros((m.height, m.width), np.float64)
        for u, v in uv:
            img += np.exp(-((uu - u) ** 2 + (vv - v) ** 2) / (2 * 0.9 ** 2))
        imgs[name] = np.clip(img * 200, 0, 255).astype(np.float32)
    a, b = pair.rectify(imgs["mid"], imgs["left"])
    xy_r, _ = pair.rect_from_ref_pixels(uv_r[sel])
    xy_p, _ = pair.rect_from_partner_pixels(uv_p[sel])
    dys = []
    for (xr, yr), (xp, yp) in zip(xy_r, xy_p):
        cr = _centroid(a, xr, yr)
        cp = _centroid(b, xp, yp)
        if cr is not None and cp is not None:
            dys.append(cr[1] - cp[1])
    dys = np.array(dys)
    assert len(dys) > 50
    # Blob centroids carry the warp's own small bias (identical in both images up to the
    # local stretch); rows agree to a tenth of a pixel.
    assert np.median(np.abs(dys)) < 0.1, np.median(np.abs(dys))


def _centroid(img: np.ndarray, x: float, y: float, r: int = 3):
    xi, yi = int(round(x)), int(round(y))
    if xi - r < 0 or yi - r < 0 or xi + r >= img.shape[1] or yi + r >= img.shape[0]:
        return None
    w = img[yi - r:yi + r + 1, xi - r:xi + r + 1].astype(np.float64)
    if w.sum() < 50 or w.max() >= 250:
        return None
    gy, gx = np.mgrid[-r:r + 1, -r:r + 1]
    return xi + (w * gx).sum() / w.sum(), yi + (w * gy).sum() / w.sum()


def test_mid_grid_is_the_same_ray(rig: RigCalibration) -> None:
    pair = RectifiedPair(rig, "left", RectifyParams())
    grid = pair.mid_grid
    v, u = np.nonzero(grid.inside)
    pick = np.random.default_rng(5).choice(len(u), 2000, replace=False)
    uv = np.stack([u[pick], v[pick]], 1).astype(np.float64)
    rays_mid, _ = rig.mid.model.unproject(uv)
    rect_dirs = pair.view.rays(grid.xy[v[pick], u[pick]].astype(np.float64))
    back = rect_dirs @ pair.ref_from_rect.T
    ang = np.degrees(np.arccos(np.clip((back * rays_mid).sum(1), -1, 1)))
    assert ang.max() < 1e-3
    np.testing.assert_allclose(grid.ray_z[v[pick], u[pick]], (rays_mid @ pair.ref_from_rect)[:, 2], atol=1e-6)


def test_common_views_lie_left_and_right_of_centre(rig: RigCalibration) -> None:
    rect = RigRectification(rig, RectifyParams(half_fov_x_deg=55, half_fov_y_deg=55))
    cx = rig.mid.model.cx
    left_u = np.nonzero(rect.pairs["left"].mid_grid.inside)[1].mean()
    right_u = np.nonzero(rect.pairs["right"].mid_grid.inside)[1].mean()
    assert left_u < cx - 5 < cx + 5 < right_u


def test_cache_is_keyed_by_calibration_and_params(rig: RigCalibration) -> None:
    a = rig_rectification(rig, RectifyParams(focal_scale=0.5))
    b = rig_rectification(RigCalibration.from_dict(rig.to_dict()), RectifyParams(focal_scale=0.5))
    assert a is b
    c = rig_rectification(rig, RectifyParams(focal_scale=0.25))
    assert c is not a
    other = make_device(7, 320, 320).calibration
    assert calibration_key(other) != calibration_key(rig)
    assert rig_rectification(other, RectifyParams(focal_scale=0.5)) is not a


def test_rig_without_side_camera_is_refused(rig: RigCalibration) -> None:
    only_mid = RigCalibration({"mid": rig.mid}, None, 0)
    with pytest.raises(InputError) as e:
        RigRectification(only_mid, RectifyParams())
    assert e.value.field == "cameras"
    with pytest.raises(InputError):
        RectifiedPair(only_mid, "left", RectifyParams())
    with pytest.raises(InputError):
        RectifyParams(focal_scale=0.0).validate()
