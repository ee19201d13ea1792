"""The torch Kannala–Brandt model: agreement with numpy (float64) and its gradients."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from megovista_core.camera import kannala_brandt_torch as kbt
from megovista_core.camera.kannala_brandt import KannalaBrandt

SETTINGS = settings(derandomize=True, database=None, deadline=None, max_examples=60,
                    suppress_health_check=[HealthCheck.too_slow])


def _points(rng: np.random.Generator, cam: KannalaBrandt, n: int, margin: float = 1e-3) -> np.ndarray:
    theta = np.concatenate([rng.uniform(0.0, cam.theta_max - margin, n), [0.0, 1e-9, math.pi / 2]])
    phi = rng.uniform(-math.pi, math.pi, theta.shape)
    d = np.stack([np.sin(theta) * np.cos(phi), np.sin(theta) * np.sin(phi), np.cos(theta)], -1)
    return d * rng.uniform(0.05, 20.0, (len(theta), 1))


def _t(x: np.ndarray, grad: bool = False) -> torch.Tensor:
    return torch.tensor(x, dtype=torch.float64, requires_grad=grad)


@SETTINGS
@given(data=st.data(), seed=st.integers(0, 2**31 - 1))
def test_project_agrees_with_numpy(fisheye_strategy, data, seed) -> None:
    cam = data.draw(fisheye_strategy)
    p = _points(np.random.default_rng(seed), cam, 500)
    uv_np, valid = cam.project(p)
    assert valid.all()
    uv_t = kbt.project(_t(cam.params), _t(p)).numpy()
    assert np.abs(uv_t - uv_np).max() < 1e-10


@SETTINGS
@given(data=st.data(), seed=st.integers(0, 2**31 - 1))
def test_unproject_agrees_with_numpy(fisheye_strategy, data, seed) -> None:
    cam = data.draw(fisheye_strategy)
    rng = np.random.default_rng(seed)
    # Pixels of the whole valid image: project rays up to θ_max, plus the image centre.
    uv, _ = cam.project(_points(rng, cam, 500))
    uv = np.concatenate([uv, [[cam.cx, cam.cy]]])
    rays_np, valid = cam.unproject(uv)
    assert valid.all()
    rays_t = kbt.unproject(_t(cam.params), _t(uv)).numpy()
    assert np.abs(rays_t - rays_np).max() < 1e-10


def test_batched_params_broadcast(fisheye) -> None:
    rng = np.random.default_rng(3)
    p = _points(rng, fisheye, 4)
    params = torch.stack([_t(fisheye.params), _t(fisheye.scaled(0.5).params)])  # (2, 8)
    uv = kbt.project(params[:, None, :], _t(p)[None])  # (2, N, 2)
    assert uv.shape == (2, len(p), 2)
    np.testing.assert_allclose(uv[1].numpy(), fisheye.scaled(0.5).project(p)[0], atol=1e-10)


GRAD_POINTS = {
    "generic": np.array([[0.3, -0.2, 1.0], [1.0, 0.5, 0.2], [0.7, -0.4, -0.3]]),  # incl. θ > 90°
    "near_axis": np.array([[1e-7, -2e-7, 1.0], [3e-5, 1e-5, 0.5], [0.0, 0.0, 2.0]]),
}


@pytest.mark.parametrize("case", sorted(GRAD_POINTS))
def test_project_gradcheck(fisheye, case) -> None:
    params = _t(fisheye.params, grad=True)
    pts = _t(GRAD_POINTS[case], grad=True)
    assert torch.autograd.gradcheck(kbt.project, (params, pts), eps=1e-7, atol=1e-5, rtol=1e-5)


@pytest.mark.parametrize("case", ["generic", "near_centre", "centre"])
def test_unproject_gradcheck(fisheye, case) -> None:
    if case == "generic":
        uv = np.array([[400.0, 300.0], [100.0, 50.0], [600.0, 420.0]])
    elif case == "near_centre":
        uv = np.array([[fisheye.cx + 1e-4, fisheye.cy - 2e-4], [fisheye.cx + 0.01, fisheye.cy]])
    else:
        uv = np.array([[fisheye.cx, fisheye.cy]])
    assert fisheye.unproject(uv)[1].all()
    params = _t(fisheye.params, grad=True)
    pix = _t(uv, grad=True)
    # Exactly at the centre the ray is smooth in the pixel but r = |m| is not: check pixels only.
    inputs = (params, pix) if case != "centre" else (params.detach(), pix)
    assert torch.autograd.gradcheck(kbt.unproject, inputs, eps=1e-6, atol=1e-6, rtol=1e-5)


def test_project_jacobian_matches_autograd(fisheye) -> None:
    rng = np.random.default_rng(4)
    p = np.concatenate([_points(rng, fisheye, 100, margin=0.05), GRAD_POINTS["near_axis"]])
    J_np = fisheye.project_jacobian(p)
    params = _t(fisheye.params)
    J_t = torch.func.vmap(torch.func.jacrev(lambda x: kbt.project(params, x)))(_t(p)).numpy()
    scale = np.abs(J_t).max(axis=(-1, -2), keepdims=True)
    assert (np.abs(J_np - J_t) / scale).max() < 1e-9


def test_unproject_gradient_is_inverse_of_project(fisheye) -> None:
    """d(ray)/d(uv) composed with d(uv)/d(ray) is the identity on the ray's tangent plane."""
    p = np.array([0.4, -0.3, 0.5])
    p = p / np.linalg.norm(p)
    params = _t(fisheye.params)
    J_proj = torch.autograd.functional.jacobian(lambda x: kbt.project(params, x), _t(p)).numpy()
    uv = fisheye.project(p)[0]
    J_un = torch.autograd.functional.jacobian(lambda u: kbt.unproject(params, u), _t(uv)).numpy()
    np.testing.assert_allclose(J_proj @ J_un, np.eye(2), atol=1e-9)


def test_theta_max_agrees_with_numpy(foldback, fisheye) -> None:
    ks = torch.tensor(np.stack([foldback.k, fisheye.k, np.zeros(4), [0.0, -1.5625e-2, 0.0, 6.8e-75]]),
                      dtype=torch.float64)
    got = kbt.theta_max(ks).numpy()
    want = [KannalaBrandt(10, 10, 1, 1, 0, 0, k).theta_max for k in ks.numpy()]
    np.testing.assert_allclose(got, want, atol=1e-12)


def test_unproject_foldback_lens_and_beyond_theta_max(foldback) -> None:
    rmax = foldback.radius(foldback.theta_max)
    r = np.array([0.0, 0.3, 0.9 * rmax, rmax, 1.5 * rmax, 5.0])
    uv = np.stack([foldback.cx + foldback.fx * r, np.full_like(r, foldback.cy)], -1)
    rays_np, valid = foldback.unproject(uv)
    rays_t = kbt.unproject(_t(foldback.params), _t(uv)).numpy()
    assert np.isfinite(rays_t).all()
    assert np.abs(rays_t[valid] - rays_np[valid]).max() < 1e-10
    # Beyond r(θ_max): the ray at θ_max (clamped), not NaN.
    np.testing.assert_allclose(np.arccos(rays_t[~valid, 2]), foldback.theta_max, atol=1e-12)


def test_unproject_per_point_params(fisheye) -> None:
    cams = [fisheye, fisheye.scaled(0.5)]
    uv = np.array([[100.0, 120.0], [50.0, 40.0]])
    params = torch.stack([_t(c.params) for c in cams])  # (2, 8), one per pixel
    rays = kbt.unproject(params, _t(uv)).numpy()
    for i, c in enumerate(cams):
        np.testing.assert_allclose(rays[i], c.unproject(uv[i])[0], atol=1e-12)
