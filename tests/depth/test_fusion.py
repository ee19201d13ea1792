"""Reading disparities back, arbitrating two pairs, the robust wrist range, image defects."""

from __future__ import annotations

import numpy as np
import pytest

from megovista_core.depth.fusion import FusionParams, disparity_to_range, fuse_pairs, image_defect, sample_disparity
from megovista_core.depth.point import NONE, PointParams, point_range


def _reference_sample(d, c, xy, edge):
    """Per-point loop: bilinear if the 4 neighbours are valid and close, else nearest."""
    h, w = d.shape
    out = np.full(xy.shape[:-1], np.nan, np.float32)
    oc = np.zeros(xy.shape[:-1], np.float32)
    for idx in np.ndindex(xy.shape[:-1]):
        x, y = xy[idx]
        if not (0 <= x <= w - 1 and 0 <= y <= h - 1):
            continue
        x0, y0 = int(np.floor(x)), int(np.floor(y))
        x1, y1 = min(x0 + 1, w - 1), min(y0 + 1, h - 1)
        q = np.array([d[y0, x0], d[y0, x1], d[y1, x0], d[y1, x1]])
        qc = np.array([c[y0, x0], c[y0, x1], c[y1, x0], c[y1, x1]])
        fx, fy = x - x0, y - y0
        wts = np.array([(1 - fx) * (1 - fy), fx * (1 - fy), (1 - fx) * fy, fx * fy])
        if np.all(np.isfinite(q)) and q.max() - q.min() < edge:
            out[idx], oc[idx] = wts @ q, wts @ qc
        else:
            xn, yn = int(np.rint(x)), int(np.rint(y))
            if np.isfinite(d[yn, xn]):
                out[idx], oc[idx] = d[yn, xn], c[yn, xn]
    return out, oc


def test_sample_disparity_matches_reference_and_keeps_edges_sharp() -> None:
    rng = np.random.default_rng(0)
    d = np.zeros((30, 50), np.float32)
    d[:, :25] = 40 + 0.05 * np.arange(25)  # a gentle slope (foreground)
    d[:, 25:] = 10                          # background: a 30 px step
    d[4:7, 4:7] = np.nan
    c = rng.uniform(0, 1, d.shape).astype(np.float32)
    xy = rng.uniform(-2, 52, (40, 60, 2)).astype(np.float32)
    xy[..., 1] = rng.uniform(-2, 32, (40, 60))
    got_d, got_c = sample_disparity(d, c, xy, 1.0)
    ref_d, ref_c = _reference_sample(d, c, xy, 1.0)
    assert np.array_equal(np.isnan(got_d), np.isnan(ref_d))
    ok = np.isfinite(ref_d)
    # cv2.remap quantises positions to 1/32 px; the slope is 0.05 px/px.
    assert np.abs(got_d[ok] - ref_d[ok]).max() < 5e-3
    assert np.abs(got_c[ok] - ref_c[ok]).max() < 0.05
    # Never a value between the two sides of the step.
    assert not np.any((got_d > 10.5) & (got_d < 39.5))


def test_disparity_to_range() -> None:
    d = np.array([10.0, 0.0, np.nan, 20.0], np.float32)
    rz = np.array([1.0, 1.0, 1.0, 0.5], np.float32)
    r = disparity_to_range(d, 5.0, rz)
    np.testing.assert_allclose(r[[0, 3]], [0.5, 0.5])
    assert np.isnan(r[1]) and np.isnan(r[2])


def test_fusion_rules() -> None:
    p = FusionParams(agree_rel=0.04, win_ratio=2.0, disagree_penalty=0.5, min_confidence=0.2)
    nan = np.nan
    r1 = np.array([1.00, 1.00, 1.00, 1.00, nan, 1.0, 1.0], np.float32)
    c1 = np.array([0.50, 0.90, 0.50, 0.15, 0.0, 0.5, 0.6], np.float32)
    r2 = np.array([1.02, 1.50, 1.50, nan, 0.80, 1.3, nan], np.float32)
    c2 = np.array([0.50, 0.30, 0.50, 0.00, 0.70, 0.9, 0.0], np.float32)
    r, c = fuse_pairs([r1, r2], [c1, c2], p)
    # 0: agree -> confidence-weighted mean, raised confidence.
    assert r[0] == pytest.approx(1.01, abs=1e-6) and c[0] == pytest.approx(0.75)
    # 1: disagree, pair 1 clearly more confident -> its value, penalised.
    assert r[1] == pytest.approx(1.0) and c[1] == pytest.approx(0.45)
    # 2: disagree, equally confident -> hole.
    assert np.isnan(r[2]) and c[2] == 0
    # 3: one pair only, below the threshold -> hole.
    assert np.isnan(r[3])
    # 4: only the second pair.
    assert r[4] == pytest.approx(0.8) and c[4] == pytest.approx(0.7)
    # 5: disagree, second wins (0.9 >= 2 * 0.5 is false -> tie -> hole).
    assert np.isnan(r[5])
    # 6: one pair, confident.
    assert r[6] == pytest.approx(1.0) and c[6] == pytest.approx(0.6)
    one_r, one_c = fuse_pairs([r1], [c1], p)
    assert np.isnan(one_r[3]) and one_r[0] == pytest.approx(1.0)


def _cylinder_window(center_range: float, radius_m: float, px_m: float, size: int = 41):
    """Range of a cylinder (axis along v) facing the camera, seen orthographically-ish:
    range(du) = R0 + radius − sqrt(radius² − (du·px)²)."""
    du = (np.arange(size) - size // 2)[None, :].repeat(size, 0) * px_m
    rng = center_range + radius_m - np.sqrt(np.maximum(radius_m ** 2 - du ** 2, 0))
    return rng.astype(np.float32)


def test_point_range_is_unbiased_on_curved_skin_and_robust() -> None:
    rng_map = _cylinder_window(0.35, 0.025, 0.0015)
    conf = np.full(rng_map.shape, 0.8, np.float32)
    noise = np.random.default_rng(0).normal(0, 0.0007, rng_map.shape).astype(np.float32)
    noisy = rng_map + noise
    # Background beyond the hand's edge on one side, and a few wild values.
    noisy[:, 30:] = 0.62
    noisy[5, 18] = 0.1
    noisy[25, 22] = np.nan
    p = PointParams()
    est = point_range(noisy, conf, (100, 200), (120.0, 220.0), 9.0, p)
    assert est.confidence > 0.3 and est.support > 50
    # A plain median over the same disc is biased far by the curvature; the fit is not.
    disc = _disc(rng_map.shape, 20, 20, 9.0) & (np.arange(41)[None, :] < 30)
    median_bias = float(np.median(rng_map[disc]) - 0.35)
    assert median_bias > 0.0005
    assert abs(est.range_m - 0.35) < 0.5 * median_bias, est


def _disc(shape, cu, cv, r):
    yy, xx = np.mgrid[:shape[0], :shape[1]]
    return (xx - cu) ** 2 + (yy - cv) ** 2 <= r * r


def test_point_range_returns_none_without_support() -> None:
    rng_map = np.full((20, 20), np.nan, np.float32)
    conf = np.zeros((20, 20), np.float32)
    assert point_range(rng_map, conf, (0, 0), (10.0, 10.0), 5.0, PointParams()) == NONE
    # A point outside the window.
    assert point_range(rng_map, conf, (0, 0), (60.0, 10.0), 5.0, PointParams()) == NONE


def test_image_defects() -> None:
    assert image_defect(np.zeros((40, 40, 3), np.uint8)) == "black"
    assert image_defect(np.full((40, 40, 3), 255, np.uint8)) == "saturated"
    rng = np.random.default_rng(0)
    assert image_defect(rng.integers(0, 256, (40, 40, 3), dtype=np.uint8)) is None
    half = np.zeros((40, 40), np.uint8)
    half[:, 20:] = 120
    assert image_defect(half) is None


def test_the_point_fit_solves_weighted_least_squares_and_survives_a_singular_design() -> None:
    """The normal-equation fit of the point estimate equals SVD least squares; a design of one
    repeated column (singular normal equations) still gives the least-squares answer."""
    from megovista_core.depth.point import _weighted_fit

    rng = np.random.default_rng(3)
    du, dv = rng.uniform(-8, 8, 40), rng.uniform(-8, 8, 40)
    A = np.stack([np.ones(40), du, dv, du * du, du * dv, dv * dv], 1)
    z = 0.5 + 0.01 * du - 0.002 * dv + 1e-4 * du * dv + 1e-3 * rng.standard_normal(40)
    w = rng.uniform(0.0, 1.0, 40)
    sw = np.sqrt(w)
    ref = np.linalg.lstsq(A * sw[:, None], z * sw, rcond=None)[0]
    np.testing.assert_allclose(_weighted_fit(A, z, w), ref, rtol=1e-9, atol=1e-12)
    flat = np.ones((10, 3))                      # every row alike: rank 1
    got = _weighted_fit(flat, np.full(10, 0.7), np.ones(10))
    assert np.all(np.isfinite(got)) and abs(got.sum() - 0.7) < 1e-9
