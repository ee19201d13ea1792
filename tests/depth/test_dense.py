"""Dense fused depth on ray-cast planes: flat, at the right depth, pixel-aligned with MID."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from megovista_core.camera.rig import RigCalibration
from megovista_core.depth import DenseParams, DepthParams, DepthRig, dense_depth
from megovista_core.depth.fusion import sample_disparity
from tests.depth.conftest import Plane, render_rig

# Test images are 256 px (f ≈ 75 px/rad): disparities of ~10 px at 0.45 m, so 1 % of depth
# is 0.1 px of disparity. The dense views keep MID's resolution here (focal scale 1).

pytestmark = pytest.mark.slow  # dense depth on rendered frames

PARAMS = replace(DepthParams(), dense=DenseParams(focal_scale=1.0))


def _points(calib: RigCalibration, rng_map: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    m = calib.mid.model
    rays, ok = m.pixel_grid_rays()
    good = ok & np.isfinite(rng_map)
    return rays[good] * rng_map[good][:, None], good


def _theta(calib: RigCalibration) -> np.ndarray:
    rays, _ = calib.mid.model.pixel_grid_rays()
    return np.degrees(np.arccos(np.clip(rays[..., 2], -1, 1)))


def _fit_plane(X: np.ndarray) -> tuple[np.ndarray, float, np.ndarray]:
    """Robust (trimmed, refitted) total-least-squares plane ``n·X = d``."""
    keep = np.ones(len(X), bool)
    for _ in range(4):
        c = X[keep].mean(0)
        _, _, vt = np.linalg.svd(X[keep] - c, full_matrices=False)
        n = vt[2] * np.sign(vt[2][2])
        d = float(n @ c)
        res = X @ n - d
        keep = np.abs(res) < max(3 * 1.4826 * np.median(np.abs(res[keep])), 1e-4)
    return n, d, res


def test_plane_comes_back_flat_and_at_the_right_depth(rig256: RigCalibration, plane_scene) -> None:
    images, truth, plane = plane_scene
    dd = dense_depth(images, DepthRig(rig256, PARAMS))
    assert dd.status == "ok" and dd.pairs == ("left", "right")
    ok = np.isfinite(dd.range) & np.isfinite(truth)
    assert ok.sum() > 0.35 * np.isfinite(truth).sum()
    rel = (dd.range[ok] - truth[ok]) / truth[ok]
    assert np.median(np.abs(rel)) < 0.006
    assert abs(np.median(rel)) < 0.002            # no scale bias
    # Gross errors (> 5 %): none in the centre, a few at the rim of the views, where the
    # perspective planes stretch the fisheye several-fold.
    theta = _theta(rig256)[ok]
    assert np.mean(np.abs(rel[theta < 50]) > 0.05) < 0.002
    assert np.mean(np.abs(rel) > 0.05) < 0.05
    X, _ = _points(rig256, dd.range)
    n, d, res = _fit_plane(X)
    assert d == pytest.approx(plane.dist, rel=0.002)
    assert np.degrees(np.arccos(min(1.0, n @ plane.normal))) < 0.5
    assert 1.4826 * np.median(np.abs(res)) < 0.008 * plane.dist     # flat to the pixel noise


def test_noisy_plane_is_looser_but_right(rig256: RigCalibration) -> None:
    plane = Plane.facing(0.45, tilt_x_deg=20.0)
    images, truth = render_rig(rig256, plane, noise=3.0)
    dd = dense_depth(images, DepthRig(rig256, PARAMS))
    ok = np.isfinite(dd.range) & np.isfinite(truth)
    assert ok.sum() > 0.3 * np.isfinite(truth).sum()
    rel = (dd.range[ok] - truth[ok]) / truth[ok]
    assert np.median(np.abs(rel)) < 0.015
    assert abs(np.median(rel)) < 0.004
    X, _ = _points(rig256, dd.range)
    n, d, _ = _fit_plane(X)
    assert d == pytest.approx(plane.dist, rel=0.005)


def test_fused_map_is_pixel_aligned_with_mid(rig256: RigCalibration, tilted_scene) -> None:
    """Known 3D points on a steep plane, projected into MID with the KB model, read back."""
    images, truth, plane = tilted_scene
    dd = dense_depth(images, DepthRig(rig256, PARAMS))
    m = rig256.mid.model
    rng = np.random.default_rng(7)
    # Random 3D points of the plane that MID sees inside both pairs' views.
    uv0 = rng.uniform([40, 40], [m.width - 40, m.height - 40], (3000, 2))
    rays, ok = m.unproject(uv0)
    den = rays @ plane.normal
    front = ok & (den > 0.05)
    X = rays[front] * (plane.dist / den[front])[:, None]
    uv0 = uv0[front]
    uv, valid = m.project(X)  # subpixel projections of known 3D points
    np.testing.assert_allclose(uv[valid], uv0[valid], atol=1e-6)
    got, _ = sample_disparity(dd.range, dd.confidence, uv.astype(np.float32), edge_px=0.01)
    good = valid & np.isfinite(got)
    assert good.sum() > 800
    err = np.abs(got[good] - np.linalg.norm(X[good], axis=1)) / np.linalg.norm(X[good], axis=1)
    assert np.median(err) < 0.008
    # The fused map against the exact range of rays through shifted pixel positions: the
    # error is smallest with no shift (pixel-aligned to a fraction of a pixel).
    vv, uu = np.nonzero(np.isfinite(dd.range))
    sub = rng.choice(len(uu), min(4000, len(uu)), replace=False)
    uu, vv = uu[sub].astype(np.float64), vv[sub].astype(np.float64)
    fused = dd.range[vv.astype(int), uu.astype(int)]
    shifts = np.arange(-1.0, 1.01, 0.125)
    errs = np.zeros((len(shifts), len(shifts)))
    for i, dv in enumerate(shifts):
        for j, du in enumerate(shifts):
            r, _ = m.unproject(np.stack([uu + du, vv + dv], 1))
            exact = plane.dist / (r @ plane.normal)
            errs[i, j] = np.median(np.abs(fused - exact) / exact)
    i, j = np.unravel_index(np.argmin(errs), errs.shape)
    assert abs(shifts[i]) <= 0.25 and abs(shifts[j]) <= 0.25, (shifts[i], shifts[j])
    k0 = len(shifts) // 2
    assert errs[k0, 0] > 1.5 * errs[k0, k0] and errs[k0, -1] > 1.5 * errs[k0, k0]


def test_degenerate_frames_give_flagged_empty_maps(rig256: RigCalibration, plane_scene) -> None:
    images, _, _ = plane_scene
    rig = DepthRig(rig256, PARAMS)
    for level, status in ((0, "black"), (255, "saturated")):
        bad = {k: np.full_like(v, level) for k, v in images.items()}
        dd = dense_depth(bad, rig)
        assert dd.status == status
        assert np.isnan(dd.range).all() and (dd.confidence == 0).all()
        assert dd.range.shape == (rig256.mid.model.height, rig256.mid.model.width)
    # A black side camera: that pair is skipped, the other still measures.
    one_dark = dict(images, left=np.zeros_like(images["left"]))
    dd = dense_depth(one_dark, rig)
    assert dd.status == "ok" and dd.pairs == ("right",)


def test_two_camera_rig_uses_its_one_pair(rig256: RigCalibration, plane_scene) -> None:
    images, truth, _ = plane_scene
    two = RigCalibration({"mid": rig256.mid, "right": rig256["right"]}, None, 0)
    dd = dense_depth({"mid": images["mid"], "right": images["right"]}, DepthRig(two, PARAMS))
    assert dd.pairs == ("right",)
    ok = np.isfinite(dd.range) & np.isfinite(truth)
    assert np.median(np.abs(dd.range[ok] - truth[ok]) / truth[ok]) < 0.01
    u8 = dd.confidence_u8()
    assert u8.dtype == np.uint8 and u8.max() > 200
