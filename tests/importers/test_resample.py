"""Foreign camera models, equidistant targets, resampling accuracy and KB4 refits."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from megovista_core.camera.kannala_brandt import KannalaBrandt
from megovista_core.geometry.se3 import Rigid3
from megovista_core.importers.resample import (Resampler, equidistant_target, in_circle,
                                               kb_error, refit_kb4)
from megovista_core.importers.rig_conversion import ConversionPolicy, SourceCamera, convert_camera
from megovista_core.importers.source_cameras import Fisheye624, PinholeRadtan

EUROC_CAM0 = PinholeRadtan(752, 480, 458.654, 457.296, 367.215, 248.375,
                           [-0.28340811, 0.07395907, 0.00019359, 1.76187114e-05])
# A FISHEYE624 like Aria Gen2's slam-front-left (projectaria_tools parameters).
ARIA_LIKE = Fisheye624.from_aria_params(
    [245.060294, 254.0866, 259.134642, 3.32479948e-02, -3.28243984e-02, 4.15650042e-02,
     -5.08852806e-02, 1.55797339e-02, -8.01282442e-04, 1.64949219e-04, 6.26992717e-04,
     7.13020767e-04, -1.36662105e-06, -9.09411789e-04, -5.11750520e-05], 512, 512)


def _random_rays(rng: np.random.Generator, n: int, max_deg: float) -> np.ndarray:
    th = np.radians(rng.uniform(0, max_deg, n))
    ph = rng.uniform(-np.pi, np.pi, n)
    return np.stack([np.sin(th) * np.cos(ph), np.sin(th) * np.sin(ph), np.cos(th)], 1)


# ----------------------------------------------------------------------------- models
def test_radtan_matches_opencv_and_round_trips() -> None:
    rng = np.random.default_rng(0)
    rays = _random_rays(rng, 2000, 45.0)
    uv, ok = EUROC_CAM0.project(rays)
    assert ok.all()
    K = np.array([[EUROC_CAM0.fx, 0, EUROC_CAM0.cx], [0, EUROC_CAM0.fy, EUROC_CAM0.cy], [0, 0, 1]])
    cv_uv, _ = cv2.projectPoints(rays.reshape(-1, 1, 3), np.zeros(3), np.zeros(3), K,
                                 EUROC_CAM0.dist)
    assert np.abs(cv_uv.reshape(-1, 2) - uv).max() < 1e-9
    back, ok2 = EUROC_CAM0.unproject(uv)
    assert ok2.all() and np.abs(back - rays).max() < 1e-12
    grid_rays, gok = EUROC_CAM0.pixel_grid_rays()
    assert gok.all()
    g = np.stack(np.meshgrid(np.arange(752.0), np.arange(480.0)), -1)
    assert np.abs(EUROC_CAM0.project(grid_rays)[0] - g).max() < 1e-9
    # Behind the camera is invalid.
    assert not EUROC_CAM0.project(np.array([0.1, 0.0, -1.0]))[1]


def test_fisheye624_round_trips_and_reduces_to_kb4() -> None:
    rng = np.random.default_rng(1)
    rays = _random_rays(rng, 3000, 74.0)
    uv, ok = ARIA_LIKE.project(rays)
    assert ok.all()
    back, ok2 = ARIA_LIKE.unproject(uv)
    assert ok2.all() and np.abs(back - rays).max() < 1e-11
    # Without k4, k5, tangential and thin prism FISHEYE624 is KB4 with fx = fy = f.
    k = np.array([0.03, -0.01, 0.004, -0.0007])
    f624 = Fisheye624(400, 300, 150.0, 150.0, 201.3, 148.2, [*k, 0, 0])
    kb = KannalaBrandt(400, 300, 150.0, 150.0, 201.3, 148.2, k)
    assert np.abs(f624.project(rays)[0] - kb.project(rays)[0]).max() < 1e-10


# ----------------------------------------------------------------------------- targets
def test_equidistant_target_keeps_the_field_of_view() -> None:
    t = equidistant_target(EUROC_CAM0)
    assert (t.width, t.height) == (752, 480) and np.all(t.k == 0)
    assert (t.cx, t.cy) == (EUROC_CAM0.cx, EUROC_CAM0.cy)
    assert t.fx / t.fy == pytest.approx(EUROC_CAM0.fx / EUROC_CAM0.fy, rel=1e-12)
    # Every ray of the source's outer edge lands inside the target; the limiting one on its edge.
    us = np.linspace(-0.5, 751.5, 400)
    vs = np.linspace(-0.5, 479.5, 300)
    edge = np.concatenate([np.stack([us, np.full_like(us, -0.5)], 1),
                           np.stack([us, np.full_like(us, 479.5)], 1),
                           np.stack([np.full_like(vs, -0.5), vs], 1),
                           np.stack([np.full_like(vs, 751.5), vs], 1)])
    rays, ok = EUROC_CAM0.unproject(edge)
    uv, _ = t.project(rays[ok])
    lo = np.minimum(uv[:, 0] + 0.5, uv[:, 1] + 0.5)
    hi = np.minimum(751.5 - uv[:, 0], 479.5 - uv[:, 1])
    margin = np.minimum(lo, hi)
    assert margin.min() > -1e-6 and margin.min() < 0.05
    # A larger target keeps the same angular field in more pixels.
    big = equidistant_target(EUROC_CAM0, 1000, 640)
    assert big.fx > t.fx and big.cx == pytest.approx(EUROC_CAM0.cx + 124)


def _pattern(rays: np.ndarray, f: float) -> np.ndarray:
    """A smooth intensity on the sphere of directions, wavelengths ≈ 25–40 px near the axis
    of a camera with focal length ``f`` (float64: no quantisation)."""
    d = rays / np.linalg.norm(rays, axis=-1, keepdims=True)
    w = 2 * np.pi * f / 25.0
    return (127.5 + 60 * np.sin(w * d[..., 0] + 2 * d[..., 2]) * np.cos(0.8 * w * d[..., 1])
            + 30 * np.sin(0.6 * w * d[..., 1] - 0.3 * w * d[..., 0]))


def _affine_flow(err: np.ndarray, want: np.ndarray, inner: np.ndarray, cx: float,
                 cy: float) -> float:
    """Largest displacement (px, over the inner region) of the affine flow that explains a
    residual image: ``err ≈ ∇want · (A (x − c) + δ)`` by least squares."""
    gy, gx = np.gradient(want)
    v, u = np.nonzero(inner)
    x, y = u - cx, v - cy
    gx, gy = gx[inner], gy[inner]
    G = np.stack([gx, gy, gx * x, gx * y, gy * x, gy * y], 1)
    p, *_ = np.linalg.lstsq(G, err[inner], rcond=None)
    du = p[0] + p[2] * x + p[3] * y
    dv = p[1] + p[4] * x + p[5] * y
    return float(np.hypot(du, dv).max())


@pytest.mark.parametrize("source", [EUROC_CAM0, ARIA_LIKE], ids=["radtan", "fisheye624"])
def test_resampling_is_geometrically_exact(source) -> None:
    """Resample an analytic image; the result must be the pattern as the target sees it."""
    target = (equidistant_target(source) if isinstance(source, PinholeRadtan)
              else refit_kb4(source, in_circle(512, 512, source.cx, source.cy, 300))[0])
    src_rays, ok = source.pixel_grid_rays()
    f = source.fx
    src_img = np.where(ok, _pattern(src_rays, f), 0).astype(np.float32)
    rs = Resampler.build(source, target)
    t_rays, _ = target.pixel_grid_rays()
    want = _pattern(t_rays, f)
    inner = cv2.erode(rs.valid.astype(np.uint8), np.ones((9, 9), np.uint8)) > 0
    err = rs.apply(src_img) - want
    assert np.sqrt(np.mean(err[inner] ** 2)) < 0.2  # grey levels, pattern amplitude ±90
    assert _affine_flow(err, want, inner, target.cx, target.cy) < 0.01  # px
    # The check can fail: a target whose focal length is 0.2 % off reads as a flow.
    wrong = KannalaBrandt(target.width, target.height, target.fx * 1.002, target.fy * 1.002,
                          target.cx, target.cy, target.k)
    bad = Resampler.build(source, wrong).apply(src_img) - want
    assert _affine_flow(bad, want, inner, target.cx, target.cy) > 0.3


def test_resampler_masks_what_the_source_cannot_see() -> None:
    src = PinholeRadtan(200, 100, 100.0, 100.0, 99.5, 49.5)
    rs = Resampler.build(src, equidistant_target(src, 300, 300))
    img = np.full((100, 200), 200, np.uint8)
    out = rs.apply(img)
    assert out.shape == (300, 300) and 0.3 < rs.coverage < 0.7
    assert np.all(out[~rs.valid] == 0) and np.all(out[rs.valid] == 200)
    with pytest.raises(ValueError):
        rs.apply(np.zeros((10, 10), np.uint8))


# ----------------------------------------------------------------------------- refits
def test_refit_of_a_kb_like_fisheye_is_exact() -> None:
    k = np.array([0.03, -0.01, 0.004, -0.0007])
    src = Fisheye624(400, 300, 150.0, 150.0, 201.3, 148.2, [*k, 0, 0])
    kb, rep = refit_kb4(src, k0=np.zeros(4))
    assert rep.max_px < 1e-6 and rep.n_pixels > 100_000 and rep.n_unmapped == 0
    assert np.allclose(kb.params, [150.0, 150.0, 201.3, 148.2, *k], rtol=0, atol=1e-6)


def test_refit_of_aria_like_fisheye_reports_and_resamples() -> None:
    region = in_circle(512, 512, ARIA_LIKE.cx, ARIA_LIKE.cy, 300.0)
    kb, rep = refit_kb4(ARIA_LIKE, region)
    assert 0.05 < rep.rms_px < 0.5 and 0.1 < rep.max_px < 1.5
    assert rep.rms_px <= rep.p99_px <= rep.max_px
    assert rep.theta_max_deg > 70 and kb.theta_max > np.radians(rep.theta_max_deg)
    # Independent re-evaluation over every pixel agrees.
    assert kb_error(ARIA_LIKE, kb, region).max_px == pytest.approx(rep.max_px)
    cam = SourceCamera("mid", "slam-front-left", ARIA_LIKE, Rigid3.identity(), region)
    conv = convert_camera(cam, ConversionPolicy())
    assert conv.method == "refit+resampled" and conv.resampled
    kept = convert_camera(cam, ConversionPolicy(refit_tolerance_px=5.0))
    assert kept.method == "refit" and not kept.resampled
    assert kept.summary()["refit_error"]["max_px"] == pytest.approx(rep.max_px)


def test_kb_sources_are_kept_and_pinholes_become_equidistant() -> None:
    kb = KannalaBrandt(160, 160, 48.0, 48.0, 79.5, 79.5, [0.003, 0.0007, -0.002, 0.0002])
    conv = convert_camera(SourceCamera("mid", "cam0", kb, Rigid3.identity()), ConversionPolicy())
    assert conv.method == "kept" and conv.target is kb and not conv.resampled
    img = np.arange(160 * 160, dtype=np.uint32).reshape(160, 160).astype(np.uint8)
    assert conv.convert(img) is img
    pin = convert_camera(SourceCamera("mid", "cam0", EUROC_CAM0, Rigid3.identity()),
                         ConversionPolicy())
    assert pin.method == "equidistant" and np.all(pin.target.k == 0)


def test_a_requested_size_scales_kb_or_keeps_the_field_of_view() -> None:
    kb = KannalaBrandt(160, 160, 48.0, 48.0, 79.5, 79.5, [0.003, 0.0007, -0.002, 0.0002])
    cam = SourceCamera("mid", "cam0", kb, Rigid3.identity())
    same_aspect = convert_camera(cam, ConversionPolicy(sizes={"mid": (320, 320)}))
    assert same_aspect.method == "resized"
    assert np.array_equal(same_aspect.target.params, kb.scaled(2.0).params)
    other = convert_camera(cam, ConversionPolicy(sizes={"mid": (200, 120)})).target
    assert (other.width, other.height) == (200, 120) and np.all(other.k == 0)
    unchanged = convert_camera(cam, ConversionPolicy(sizes={"mid": (160, 160)}))
    assert unchanged.method == "kept"
