"""Multi-view triangulation from bearing rays (DLT + LM), incl. rays beyond 90°."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from megovista_core.camera.kannala_brandt import KannalaBrandt
from megovista_core.geometry.se3 import invert_poses
from megovista_core.geometry.so3 import so3_exp
from megovista_core.geometry.triangulation import (
    _residuals,
    _tangent_basis,
    depths,
    parallax_angle,
    refine_point_lm,
    triangulate,
    triangulate_dlt,
)

SETTINGS = settings(derandomize=True, database=None, deadline=None, max_examples=60)
LENS = KannalaBrandt(640, 480, 250.0, 251.0, 320.3, 239.7, [0.02, -0.005, 0.001, -0.0002])


def _observe(X: np.ndarray, R: np.ndarray, t: np.ndarray, lens: KannalaBrandt | None = LENS,
             ) -> tuple[np.ndarray, np.ndarray]:
    """Rays of world points in every camera (through the fisheye model when given).

    Returns:
        (rays (N, V, 3), mask (N, V)): mask is False where the lens does not see the point.
    """
    pc = np.einsum("vij,nj->nvi", R, X) + t
    if lens is None:
        return pc / np.linalg.norm(pc, axis=-1, keepdims=True), np.ones(pc.shape[:2], bool)
    uv, vis = lens.project(pc)
    rays, ok = lens.unproject(uv)
    return rays, vis & ok


def _points(rng: np.random.Generator, n: int, radius: float = 0.4) -> np.ndarray:
    return rng.uniform(-radius, radius, (n, 3))


def test_noise_free_exact_including_beyond_90(rng, ring_cameras) -> None:
    R, t = ring_cameras
    X = _points(rng, 400)
    rays, mask = _observe(X, R, t)
    # Some observations really are behind the image plane (z < 0) of their camera.
    assert (mask & (rays[..., 2] < 0)).sum() > 100
    X0, valid = triangulate_dlt(rays, R, t, mask)
    assert valid.all()
    np.testing.assert_allclose(X0, X, atol=1e-9)
    X1, rms, valid1 = refine_point_lm(X0, rays, R, t, mask)
    assert valid1.all()
    np.testing.assert_allclose(X1, X, atol=1e-9)
    assert rms.max() < 1e-9
    # Only rays behind the image plane: still exact.
    behind = mask & (rays[..., 2] < 0)
    use = behind.sum(1) >= 2
    Xb, vb = triangulate_dlt(rays[use], R, t, behind[use])
    assert use.sum() > 20 and vb.all()
    np.testing.assert_allclose(Xb, X[use], atol=1e-9)


@SETTINGS
@given(seed=st.integers(0, 2**31 - 1), n_views=st.integers(2, 6), far=st.floats(0.5, 20.0))
def test_noise_free_random_configurations(seed: int, n_views: int, far: float) -> None:
    rng = np.random.default_rng(seed)
    # Random cameras around a cloud at distance `far`, random orientations (rays in all directions).
    R = so3_exp(rng.normal(size=(n_views, 3)) * 2.0)
    C = rng.normal(size=(n_views, 3))
    C = C / np.linalg.norm(C, axis=-1, keepdims=True) * far
    t = -np.einsum("vij,vj->vi", R, C)
    X = _points(rng, 50, radius=0.3 * far)
    rays, mask = _observe(X, R, t, lens=None)
    Xh, rms, valid = triangulate(rays, R, t, mask)
    par = parallax_angle(X, C)
    good = par > math.radians(1.0)
    assert valid[good].all()
    err = np.linalg.norm(Xh - X, axis=-1) / far
    assert err[good].max() < 1e-9


def test_noisy_reasonable_and_lm_improves(rng, ring_cameras) -> None:
    R, t = ring_cameras
    X = _points(rng, 2000)
    rays, mask = _observe(X, R, t)
    sigma = 1e-3  # rad, ≈ 0.25 px at f = 250 px
    noisy = rays + rng.normal(scale=sigma, size=rays.shape)
    noisy /= np.linalg.norm(noisy, axis=-1, keepdims=True)
    X0, v0 = triangulate_dlt(noisy, R, t, mask)
    X1, rms, v1 = refine_point_lm(X0, noisy, R, t, mask)
    assert v0.mean() > 0.99 and v1.mean() > 0.99
    e0 = np.linalg.norm(X0 - X, axis=-1)
    e1 = np.linalg.norm(X1 - X, axis=-1)
    # ~1 m baselines, 1 mrad noise: millimetres.
    assert np.median(e1) < 2e-3 and np.percentile(e1, 99) < 1e-2
    assert np.median(e1) <= np.median(e0) * 1.001
    # The residual is the noise left in the tangent plane: sigma·sqrt((2V - 3) / V) per ray.
    V = mask.sum(1)
    expected = sigma * np.sqrt(np.maximum(2 * V - 3, 1) / V)
    assert np.median(rms / expected) == pytest.approx(1.0, abs=0.15)
    # And the angular cost of the LM point is no larger than the DLT's.
    _, rms0, _ = refine_point_lm(X0, noisy, R, t, mask, iters=0)
    assert (rms <= rms0 + 1e-15).all()


def test_lm_converges_from_perturbed_start(rng, ring_cameras) -> None:
    R, t = ring_cameras
    X = _points(rng, 100)
    rays, mask = _observe(X, R, t)
    start = X + rng.normal(scale=0.05, size=X.shape)
    X1, rms, valid = refine_point_lm(start, rays, R, t, mask, iters=30)
    assert valid.all()
    np.testing.assert_allclose(X1, X, atol=1e-9)


def test_residual_jacobian_matches_finite_differences(rng, ring_cameras) -> None:
    R, t = ring_cameras
    X = _points(rng, 5)
    rays, _ = _observe(X + 0.01, R, t, lens=None)
    N, V = rays.shape[:2]
    Rb, tb = np.broadcast_to(R, (N, V, 3, 3)), np.broadcast_to(t, (N, V, 3))
    B = _tangent_basis(rays)
    np.testing.assert_allclose(np.einsum("nvki,nvi->nvk", B, rays), 0.0, atol=1e-15)
    np.testing.assert_allclose(B @ np.swapaxes(B, -1, -2), np.broadcast_to(np.eye(2), (N, V, 2, 2)), atol=1e-15)
    w = np.ones((N, V))
    _, J = _residuals(X, rays, B, Rb, tb, w, jac=True)
    h = 1e-6
    for j in range(3):
        e = np.zeros(3)
        e[j] = h
        rp, _ = _residuals(X + e, rays, B, Rb, tb, w, jac=False)
        rm, _ = _residuals(X - e, rays, B, Rb, tb, w, jac=False)
        np.testing.assert_allclose(J[..., j], (rp - rm) / (2 * h), atol=1e-8)


def test_masks_views_and_degenerate_cases(rng, ring_cameras) -> None:
    R, t = ring_cameras
    X = _points(rng, 6)
    rays, _ = _observe(X, R, t, lens=None)
    mask = np.ones((6, 6), bool)
    mask[0, 1:] = False  # one view only
    mask[1, 2:] = False  # two views: fine
    X0, valid = triangulate_dlt(rays, R, t, mask)
    assert not valid[0] and valid[1:].all()
    np.testing.assert_allclose(X0[1:], X[1:], atol=1e-9)
    # Garbage in masked-out entries does not matter.
    rays2 = rays.copy()
    rays2[~mask] = np.nan
    X2, v2 = triangulate_dlt(rays2, R, t, mask)
    np.testing.assert_allclose(X2[1:], X[1:], atol=1e-9)
    # A point behind every camera (all rays reversed) is rejected by the cheirality check.
    Xr, vr = triangulate_dlt(-rays, R, t)
    assert not vr.any()
    np.testing.assert_allclose(Xr, X, atol=1e-9)  # same lines, wrong side
    # Parallel rays (a point at infinity) are not valid.
    d = np.array([0.3, 0.2, 1.0]) / np.linalg.norm([0.3, 0.2, 1.0])
    par = np.einsum("vij,j->vi", R, d)[None]  # the same world direction in every camera
    _, vp = triangulate_dlt(par, R, t)
    assert not vp.any()
    # Depths: positive along the observed rays.
    assert (depths(X, rays, R, t) > 0).all()
    # No points at all.
    Xe, ve = triangulate_dlt(np.zeros((0, 6, 3)), R, t)
    assert Xe.shape == (0, 3) and ve.shape == (0,)


def test_normalised_points_and_per_point_poses(rng) -> None:
    # Two pinhole-like cameras; inputs as normalised image points (x/z, y/z).
    R = np.stack([np.eye(3), so3_exp(np.array([0.0, -0.2, 0.0]))])
    t = np.array([[0.0, 0.0, 0.0], [-0.5, 0.0, 0.0]])
    X = rng.uniform(-1, 1, (20, 3)) + np.array([0.0, 0.0, 5.0])
    pc = np.einsum("vij,nj->nvi", R, X) + t
    xy = pc[..., :2] / pc[..., 2:]
    X0, valid = triangulate_dlt(xy, R, t)
    assert valid.all()
    np.testing.assert_allclose(X0, X, atol=1e-9)
    # Per-point poses (N, V, ...) give the same answer.
    Rn, tn = np.broadcast_to(R, (20, 2, 3, 3)), np.broadcast_to(t, (20, 2, 3))
    X1, rms, v1 = triangulate(xy, Rn, tn)
    assert v1.all()
    np.testing.assert_allclose(X1, X, atol=1e-9)


def test_weights_and_parallax(rng, ring_cameras) -> None:
    R, t = ring_cameras
    X = _points(rng, 50)
    rays, mask = _observe(X, R, t, lens=None)
    # A badly wrong first view, down-weighted to nothing, leaves the answer exact.
    bad = rays.copy()
    bad[:, 0] = (so3_exp(np.array([0.0, 0.05, 0.0])) @ rays[:, 0].T).T
    w = np.ones(6)
    w[0] = 0.0
    X1, _, _ = refine_point_lm(X + 0.01, bad, R, t, mask, weights=w, iters=30)
    np.testing.assert_allclose(X1, X, atol=1e-9)
    Rc, tc = invert_poses(R, t)
    ang = parallax_angle(X, tc)
    assert ((ang > math.radians(60)) & (ang <= math.pi)).all()
    one = np.zeros((50, 6), bool)
    one[:, 0] = True
    assert (parallax_angle(X, tc, one) == 0).all()
