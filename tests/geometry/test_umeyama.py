"""Umeyama similarity alignment."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from megovista_core.geometry.so3 import angle_between, so3_exp
from megovista_core.geometry.umeyama import Sim3, umeyama

SETTINGS = settings(derandomize=True, database=None, deadline=None, max_examples=150)


@SETTINGS
@given(w=hnp.arrays(np.float64, 3, elements=st.floats(-3.0, 3.0)),
       t=hnp.arrays(np.float64, 3, elements=st.floats(-100.0, 100.0)),
       log_s=st.floats(-3.0, 3.0), n=st.integers(3, 50), seed=st.integers(0, 2**31 - 1))
def test_recovers_random_sim3_exactly(w, t, log_s, n, seed) -> None:
    rng = np.random.default_rng(seed)
    x = rng.normal(size=(n, 3)) * rng.uniform(0.1, 10.0)
    truth = Sim3(math.exp(log_s), so3_exp(w), t)
    y = truth.apply(x)
    est = umeyama(x, y)
    assert est.s == pytest.approx(truth.s, rel=1e-9)
    assert angle_between(est.R, truth.R) < 1e-9
    np.testing.assert_allclose(est.apply(x), y, atol=1e-8 * (1 + np.abs(y).max()))
    np.testing.assert_allclose(est.R.T @ est.R, np.eye(3), atol=1e-12)
    assert np.linalg.det(est.R) > 0


def test_without_scale(rng) -> None:
    x = rng.normal(size=(30, 3))
    R, t = so3_exp(np.array([0.3, -1.2, 2.0])), np.array([1.0, -2.0, 0.5])
    # Rigid data: exact; scaled data: s stays 1 and R is still the right rotation.
    est = umeyama(x, x @ R.T + t, with_scale=False)
    assert est.s == 1.0
    np.testing.assert_allclose(est.R, R, atol=1e-12)
    np.testing.assert_allclose(est.t, t, atol=1e-12)
    est2 = umeyama(x, 3.0 * x @ R.T + t, with_scale=False)
    assert est2.s == 1.0
    np.testing.assert_allclose(est2.R, R, atol=1e-12)


def test_noisy_and_planar(rng) -> None:
    x = rng.normal(size=(500, 3))
    truth = Sim3(2.5, so3_exp(np.array([0.1, 0.2, -0.3])), np.array([3.0, 0.0, -1.0]))
    y = truth.apply(x) + rng.normal(scale=0.01, size=x.shape)
    est = umeyama(x, y)
    assert est.s == pytest.approx(2.5, rel=2e-3)
    assert angle_between(est.R, truth.R) < 2e-3
    # Coplanar points (a trajectory on the floor) still give a proper rotation.
    xp = np.c_[rng.normal(size=(50, 2)), np.zeros(50)]
    est = umeyama(xp, truth.apply(xp))
    assert angle_between(est.R, truth.R) < 1e-9 and est.s == pytest.approx(2.5, rel=1e-12)


def test_reflection_is_not_returned(rng) -> None:
    x = rng.normal(size=(20, 3))
    y = x * np.array([1.0, 1.0, -1.0])  # a mirror image: best proper rotation, det +1
    assert np.linalg.det(umeyama(x, y).R) > 0


@pytest.mark.parametrize("x, y", [(np.zeros((2, 3)), np.zeros((2, 3))),
                                  (np.zeros((5, 3)), np.zeros((4, 3))),
                                  (np.zeros((5, 2)), np.zeros((5, 2)))])
def test_bad_shapes(x, y) -> None:
    with pytest.raises(ValueError):
        umeyama(x, y)
