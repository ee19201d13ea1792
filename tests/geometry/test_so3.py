"""SO(3): exp/log (near 0 and near π), quaternions, chordal mean, slerp, angles."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from megovista_core.geometry.so3 import (
    angle_between,
    chordal_mean,
    hat,
    matrix_to_quat_wxyz,
    project_to_so3,
    quat_wxyz_to_matrix,
    slerp,
    so3_exp,
    so3_log,
)

SETTINGS = settings(derandomize=True, database=None, deadline=None, max_examples=200)

unit_axes = hnp.arrays(np.float64, 3, elements=st.floats(-1, 1)).filter(
    lambda v: np.linalg.norm(v) > 1e-3).map(lambda v: v / np.linalg.norm(v))
# Angles across the range, with the delicate ends: tiny and within 1e-9 of π.
angles = st.one_of(st.floats(0.0, math.pi - 1e-6), st.floats(0.0, 1e-7),
                   st.floats(math.pi - 1e-6, math.pi - 1e-12))


def _is_rotation(R: np.ndarray, tol: float = 1e-12) -> bool:
    return (np.abs(np.swapaxes(R, -1, -2) @ R - np.eye(3)).max() < tol
            and bool(np.all(np.linalg.det(R) > 0)))


@SETTINGS
@given(axis=unit_axes, angle=angles)
def test_exp_log_round_trip(axis: np.ndarray, angle: float) -> None:
    w = axis * angle
    R = so3_exp(w)
    assert _is_rotation(R)
    w2 = so3_log(R)
    np.testing.assert_allclose(so3_exp(w2), R, atol=1e-12)
    # Away from π, log(exp(w)) == w; near π the axis is ill-conditioned in R (error ~ ε/(π-θ))
    # and only the rotation and the angle are compared.
    if angle < math.pi - 1e-3:
        assert np.abs(w2 - w).max() < 1e-12
    np.testing.assert_allclose(np.linalg.norm(w2), angle, atol=1e-12)


def test_log_at_exactly_pi() -> None:
    for axis in np.eye(3).tolist() + [[1 / math.sqrt(2), 1 / math.sqrt(2), 0.0]]:
        R = so3_exp(np.array(axis) * math.pi)
        w = so3_log(R)
        assert np.linalg.norm(w) == pytest.approx(math.pi, abs=1e-12)
        np.testing.assert_allclose(so3_exp(w), R, atol=1e-12)  # ±axis are both right


def test_exp_small_angle_series() -> None:
    for a in [0.0, 1e-12, 1e-9, 5e-9, 2e-8, 1e-6]:
        w = np.array([0.3, -0.5, 0.8]) / math.sqrt(0.98) * a
        R = so3_exp(w)
        # Second-order expansion I + [w]x + [w]x²/2 is exact to O(a³).
        K = hat(w)
        np.testing.assert_allclose(R, np.eye(3) + K + K @ K / 2, atol=1e-17 + a**3)
        np.testing.assert_allclose(so3_log(R), w, atol=1e-20 + 1e-12 * a)


def test_batched_shapes(rng) -> None:
    w = rng.normal(size=(4, 5, 3))
    R = so3_exp(w)
    assert R.shape == (4, 5, 3, 3)
    assert so3_log(R).shape == (4, 5, 3)
    assert matrix_to_quat_wxyz(R).shape == (4, 5, 4)
    np.testing.assert_allclose(hat(w) @ np.ones(3), np.cross(w, np.ones(3)), atol=1e-15)


@SETTINGS
@given(q=hnp.arrays(np.float64, 4, elements=st.floats(-1, 1)).filter(lambda q: np.linalg.norm(q) > 1e-2))
def test_quaternion_matrix_round_trip(q: np.ndarray) -> None:
    q = q / np.linalg.norm(q)
    R = quat_wxyz_to_matrix(q)
    assert _is_rotation(R)
    q2 = matrix_to_quat_wxyz(R)
    assert q2[0] >= 0
    # q and -q are the same rotation; w >= 0 picks one (both qualify when w == 0).
    assert min(np.abs(q2 - q).max(), np.abs(q2 + q).max()) < 1e-12
    np.testing.assert_allclose(quat_wxyz_to_matrix(q2), R, atol=1e-14)


def test_quaternion_convention() -> None:
    """(w, x, y, z) and active rotation: 90° about z maps x to y."""
    q = np.array([math.cos(math.pi / 4), 0.0, 0.0, math.sin(math.pi / 4)])
    np.testing.assert_allclose(quat_wxyz_to_matrix(q) @ [1.0, 0, 0], [0.0, 1, 0], atol=1e-15)
    np.testing.assert_allclose(so3_exp(np.array([0, 0, math.pi / 2])), quat_wxyz_to_matrix(q), atol=1e-15)
    # All four Shepperd branches (trace largest, then each diagonal entry).
    for w in [np.zeros(3), [math.pi, 0, 0], [0, math.pi, 0], [0, 0, math.pi], [2.0, 0.5, 0.1]]:
        R = so3_exp(np.asarray(w, dtype=np.float64))
        np.testing.assert_allclose(quat_wxyz_to_matrix(matrix_to_quat_wxyz(R)), R, atol=1e-14)


def test_chordal_mean_of_perturbed_copies(rng, rand_rot) -> None:
    R0 = rand_rot(rng, 1)[0]
    # Symmetric perturbations: the mean is exactly R0.
    d = rng.normal(scale=0.1, size=(20, 3))
    Rs = np.concatenate([R0 @ so3_exp(d), R0 @ so3_exp(-d)])
    np.testing.assert_allclose(chordal_mean(Rs), R0, atol=1e-12)
    # Random perturbations: close to R0 (1° noise, 200 copies -> ~0.07° error).
    noisy = R0 @ so3_exp(rng.normal(scale=math.radians(1.0), size=(200, 3)))
    M = chordal_mean(noisy)
    assert _is_rotation(M)
    assert math.degrees(angle_between(M, R0)) < 0.3
    # Weights: a zero weight ignores an outlier.
    outlier = R0 @ so3_exp(np.array([2.0, 0.0, 0.0]))
    w = np.r_[np.ones(len(Rs)), 0.0]
    np.testing.assert_allclose(chordal_mean(np.concatenate([Rs, outlier[None]]), w), R0, atol=1e-12)


def test_project_to_so3(rng, rand_rot) -> None:
    R = rand_rot(rng, 10)
    np.testing.assert_allclose(project_to_so3(R), R, atol=1e-14)
    M = R + rng.normal(scale=1e-3, size=R.shape)
    assert _is_rotation(project_to_so3(M))
    # A reflection is mapped to a proper rotation.
    assert np.linalg.det(project_to_so3(-np.eye(3) + 1e-3 * np.eye(3))) > 0


def test_slerp(rng, rand_rot) -> None:
    R0, R1 = rand_rot(rng, 2)
    np.testing.assert_allclose(slerp(R0, R1, 0.0), R0, atol=1e-14)
    np.testing.assert_allclose(slerp(R0, R1, 1.0), R1, atol=1e-12)
    mid = slerp(R0, R1, 0.5)
    total = angle_between(R0, R1)
    assert angle_between(R0, mid) == pytest.approx(total / 2, abs=1e-12)
    assert angle_between(mid, R1) == pytest.approx(total / 2, abs=1e-12)
    # Batched alphas: angle grows linearly.
    a = np.linspace(0, 1, 11)
    Rs = slerp(np.broadcast_to(R0, (11, 3, 3)), np.broadcast_to(R1, (11, 3, 3)), a)
    np.testing.assert_allclose(angle_between(np.broadcast_to(R0, (11, 3, 3)), Rs), a * total, atol=1e-12)


def test_angle_between_small_and_large() -> None:
    R = so3_exp(np.array([0.0, 0.0, 1e-9]))
    assert angle_between(np.eye(3), R) == pytest.approx(1e-9, rel=1e-6)  # no arccos(trace) loss
    R = so3_exp(np.array([0.0, math.pi - 1e-9, 0.0]))
    assert angle_between(np.eye(3), R) == pytest.approx(math.pi - 1e-9, abs=1e-12)
