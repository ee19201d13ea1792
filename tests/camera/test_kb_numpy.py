"""Property tests of the numpy Kannala–Brandt model: round trips, validity, the image centre."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from megovista_core.camera.kannala_brandt import KannalaBrandt, max_valid_angle

SETTINGS = settings(derandomize=True, database=None, deadline=None, max_examples=200,
                    suppress_health_check=[HealthCheck.too_slow])


def _pixels(cam: KannalaBrandt, rng: np.random.Generator, stride: int = 9) -> np.ndarray:
    """A jittered grid over the whole image plus its border and corners, (N, 2) pixels."""
    u, v = np.meshgrid(np.arange(0, cam.width, stride, dtype=np.float64),
                       np.arange(0, cam.height, stride, dtype=np.float64))
    grid = np.stack([u, v], -1).reshape(-1, 2)
    grid = grid + rng.uniform(-0.5, 0.5, grid.shape)
    W, H = cam.width - 0.5, cam.height - 0.5
    t = np.linspace(0.0, 1.0, 64)
    border = np.concatenate([
        np.stack([t * 0 - 0.5, -0.5 + t * (H + 0.5)], -1), np.stack([t * 0 + W, -0.5 + t * (H + 0.5)], -1),
        np.stack([-0.5 + t * (W + 0.5), t * 0 - 0.5], -1), np.stack([-0.5 + t * (W + 0.5), t * 0 + H], -1),
    ])
    centre = np.array([[cam.cx, cam.cy], [cam.cx + 1e-9, cam.cy], [cam.cx, cam.cy - 1e-7]])
    return np.concatenate([grid, border, centre])


def _directions(rng: np.random.Generator, theta: np.ndarray) -> np.ndarray:
    phi = rng.uniform(-math.pi, math.pi, theta.shape)
    return np.stack([np.sin(theta) * np.cos(phi), np.sin(theta) * np.sin(phi), np.cos(theta)], -1)


@SETTINGS
@given(data=st.data(), seed=st.integers(0, 2**31 - 1))
def test_project_unproject_round_trip_over_image(fisheye_strategy, data, seed) -> None:
    cam = data.draw(fisheye_strategy)
    uv = _pixels(cam, np.random.default_rng(seed))
    rays, valid = cam.unproject(uv)
    assert valid.sum() > 100  # the image circle may be smaller than the sensor, never empty
    np.testing.assert_allclose(np.linalg.norm(rays[valid], axis=-1), 1.0, atol=1e-14)
    uv2, valid2 = cam.project(rays[valid])
    assert valid2.all()
    err = np.abs(uv2 - uv[valid]).max()
    assert err < 1e-9, f"round trip error {err} px"


@SETTINGS
@given(data=st.data(), seed=st.integers(0, 2**31 - 1), scale=st.floats(0.01, 100.0))
def test_unproject_project_round_trip_up_to_theta_max(fisheye_strategy, data, seed, scale) -> None:
    cam = data.draw(fisheye_strategy)
    rng = np.random.default_rng(seed)
    tmax = cam.theta_max
    # Angles over the whole valid range, beyond 90° included, and just below θ_max.
    theta = np.concatenate([rng.uniform(0.0, tmax, 2000), [0.0, 1e-9, math.pi / 2],
                            tmax - np.array([1e-3, 1e-4])])
    theta = theta[theta <= tmax]
    d = _directions(rng, theta)
    assert (d[:, 2] < 0).any() or tmax <= math.pi / 2
    uv, valid = cam.project(d * scale)
    assert valid.all()
    rays, valid_r = cam.unproject(uv)
    assert valid_r.all()
    ang = np.arccos(np.clip(np.einsum("ni,ni->n", rays, d), -1.0, 1.0))
    # arccos loses precision near 0; use the cross product norm there.
    ang = np.where(ang < 1e-6, np.linalg.norm(np.cross(rays, d), axis=-1), ang)
    assert ang.max() < 1e-9, f"max angle error {ang.max()} rad at θ={theta[ang.argmax()]}"


def test_round_trips_uniform_random_cameras() -> None:
    """A seeded uniform sweep of the same ranges (hypothesis favours their boundaries)."""
    rng = np.random.default_rng(7)
    done = 0
    while done < 300:
        w, h = rng.integers(300, 1001, 2)
        fx = rng.uniform(150, 400)
        k = rng.uniform([-0.05, -0.02, -0.005, -0.001], [0.1, 0.02, 0.005, 0.001])
        cam = KannalaBrandt(w, h, fx, fx * rng.uniform(0.99, 1.01), w / 2 + rng.uniform(-20, 20),
                            h / 2 + rng.uniform(-20, 20), k)
        if cam.theta_max < math.radians(rng.uniform(180, 200)) / 2:
            continue
        done += 1
        uv = _pixels(cam, rng, stride=23)
        rays, valid = cam.unproject(uv)
        assert np.abs(cam.project(rays[valid])[0] - uv[valid]).max() < 1e-9
        theta = rng.uniform(0.0, cam.theta_max - 1e-4, 300)
        d = _directions(rng, theta)
        back, ok = cam.unproject(cam.project(d)[0])
        assert ok.all() and np.abs(back - d).max() < 1e-9


def test_round_trip_at_theta_max_exactly(fisheye) -> None:
    tmax = fisheye.theta_max
    d = _directions(np.random.default_rng(0), np.full(16, tmax))
    uv, valid = fisheye.project(d)
    assert valid.all()
    rays, valid_r = fisheye.unproject(uv)
    assert valid_r.all()
    # r'(θ_max) = 0: the inverse is only sqrt(ε)-conditioned there.
    assert np.abs(rays - d).max() < 1e-6


def test_fixture_lens_sees_beyond_90_degrees(fisheye) -> None:
    assert fisheye.theta_max > math.radians(95)
    uv, valid = fisheye.project(np.array([1.0, 0.0, -0.1]))
    assert valid
    assert uv[0] > fisheye.cx + fisheye.fx * math.pi / 2  # further out than the 90° ring


def test_foldback_theta_max_and_masks(foldback) -> None:
    tmax = foldback.theta_max
    assert tmax == pytest.approx(1.0 / math.sqrt(0.9), abs=1e-12)
    rng = np.random.default_rng(1)
    theta = np.concatenate([np.linspace(0, tmax, 50), np.linspace(tmax + 1e-6, math.pi - 1e-3, 50)])
    d = _directions(rng, theta)
    _, valid = foldback.project(d)
    np.testing.assert_array_equal(valid, theta <= tmax)
    # Pixels beyond r(θ_max) are not the image of any valid ray.
    rmax = foldback.radius(tmax)
    r = np.array([0.0, 0.5 * rmax, rmax * (1 - 1e-9), rmax * (1 + 1e-6), 2 * rmax, 10.0])
    uv = np.stack([foldback.cx + foldback.fx * r, np.full_like(r, foldback.cy)], -1)
    rays, valid_u = foldback.unproject(uv)
    np.testing.assert_array_equal(valid_u, r <= rmax)
    # The valid ones are the branch on [0, θ_max] and round-trip.
    uv2, _ = foldback.project(rays[valid_u])
    np.testing.assert_allclose(uv2, uv[valid_u], atol=1e-9)


@pytest.mark.parametrize("k, expected", [
    ([0.0, 0.0, 0.0, 0.0], math.pi),
    ([-0.3, 0.0, 0.0, 0.0], 1.0 / math.sqrt(0.9)),
    ([0.0, -0.1, 0.0, 0.0], (1.0 / 0.5) ** 0.25),
    ([0.05, 0.01, 0.0, 0.0], math.pi),
    # np.roots broke down on a tiny leading coefficient (found by hypothesis).
    ([0.0, -1.5625e-2, 0.0, 6.8e-75], (1.0 / (5 * 1.5625e-2)) ** 0.25),
])
def test_max_valid_angle(k, expected) -> None:
    assert max_valid_angle(np.array(k)) == pytest.approx(expected, abs=1e-12)


@pytest.mark.parametrize("k", [
    [0.0, 0.0, 0.00390625, -0.00067602],   # plain Newton ping-pongs across the concave r
    [0.09375, 0.0, -0.00390625, 0.0],      # the θ = r start lands where r' = 0
    [0.1, 0.02, 0.005, 0.001],             # steep r: θ = r starts far from the root
])
def test_theta_from_radius_regressions(k) -> None:
    cam = KannalaBrandt(300, 300, 150.0, 150.0, 149.5, 149.5, k)
    theta = np.linspace(0.0, cam.theta_max, 20001)
    t2, valid = cam.theta_from_radius(cam.radius(theta))
    assert valid.all()
    assert np.abs(cam.radius(t2) - cam.radius(theta)).max() < 1e-13
    assert np.abs(t2 - theta)[:-200].max() < 1e-12


@pytest.mark.parametrize("seed", [5, 13])
def test_theta_from_radius_is_batch_independent(seed: int) -> None:
    """Converged elements stay put while others in the batch still iterate.

    These batches made the unfrozen loop bisect converged elements away (residual 1e-11).
    """
    cam = KannalaBrandt(500, 500, 256.0, 256.0, 250.0, 250.0,
                        [-0.00462139, 0.01979917, 0.00202932, -0.00047683])
    theta = np.random.default_rng(seed).uniform(0.0, cam.theta_max, 5000)
    r = cam.radius(theta)
    batch, _ = cam.theta_from_radius(r)
    assert np.abs(cam.radius(batch) - r).max() < 1e-13
    single = np.array([cam.theta_from_radius(np.array([x]))[0][0] for x in r[::100]])
    np.testing.assert_allclose(batch[::100], single, atol=1e-14)


def test_image_centre(fisheye) -> None:
    uv, valid = fisheye.project(np.array([[0.0, 0.0, 1.0], [0.0, 0.0, 3.5], [1e-13, -1e-13, 2.0]]))
    assert valid.all()
    np.testing.assert_allclose(uv, [[fisheye.cx, fisheye.cy]] * 3, atol=1e-9)
    rays, valid = fisheye.unproject(np.array([[fisheye.cx, fisheye.cy]]))
    assert valid.all()
    np.testing.assert_array_equal(rays, [[0.0, 0.0, 1.0]])
    # Straight behind and the centre itself have no projection.
    _, valid = fisheye.project(np.array([[0.0, 0.0, -1.0], [0.0, 0.0, 0.0]]))
    assert not valid.any()


def test_pixel_grid_rays_shape_and_units(fisheye) -> None:
    small = fisheye.scaled(0.125)
    rays, valid = small.pixel_grid_rays()
    assert rays.shape == (small.height, small.width, 3) and valid.shape == rays.shape[:2]
    np.testing.assert_allclose(np.linalg.norm(rays, axis=-1), 1.0, atol=1e-14)


def test_project_jacobian_matches_finite_differences(fisheye) -> None:
    rng = np.random.default_rng(2)
    theta = np.concatenate([rng.uniform(0, fisheye.theta_max - 0.05, 200), [1e-10, 1e-6]])
    p = _directions(rng, theta) * rng.uniform(0.3, 5.0, (len(theta), 1))
    J = fisheye.project_jacobian(p)
    h = 1e-6
    Jfd = np.empty_like(J)
    for j in range(3):
        e = np.zeros(3)
        e[j] = h
        Jfd[..., j] = (fisheye.project(p + e)[0] - fisheye.project(p - e)[0]) / (2 * h)
    scale = np.abs(Jfd).max(axis=(-1, -2), keepdims=True)
    assert (np.abs(J - Jfd) / scale).max() < 1e-6


def test_scaled_keeps_rays(fisheye) -> None:
    half = fisheye.scaled(0.5)
    # Pixel centre (0, 0) of the half image covers pixels (0, 0), (1, 1) of the full one:
    # its centre is at (0.5, 0.5) there.
    r_half, _ = half.unproject(np.array([10.0, 20.0]))
    r_full, _ = fisheye.unproject(np.array([20.5, 40.5]))
    np.testing.assert_allclose(r_half, r_full, atol=1e-12)


def test_dict_round_trip(fisheye) -> None:
    back = KannalaBrandt.from_dict(fisheye.to_dict())
    np.testing.assert_array_equal(back.params, fisheye.params)
    assert (back.width, back.height) == (fisheye.width, fisheye.height)
