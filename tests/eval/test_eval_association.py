"""Timestamp association: evo's nearest matching, and the protocol's interpolation."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from megovista_core.eval.association import (associate_nearest, interpolate_flags,
                                             interpolate_hand, interpolate_poses,
                                             matching_time_indices)
from megovista_core.geometry.so3 import angle_between, so3_exp
from megovista_core.labels.hands_table import HandTrack
from megovista_core.labels.trajectory import PoseTrajectory


@settings(max_examples=60, deadline=None)
@given(st.integers(0, 2**31 - 1), st.booleans(), st.floats(-0.05, 0.05))
def test_matching_equals_evo(seed: int, unsorted: bool, offset: float) -> None:
    from evo.core.sync import matching_time_indices as evo_match

    rng = np.random.default_rng(seed)
    a = np.sort(rng.uniform(0, 2, rng.integers(1, 60)))
    b = np.sort(rng.uniform(-0.1, 2.1, rng.integers(1, 60)))
    # Stamps that sit exactly max_diff apart exercise the boundary comparisons.
    b[: len(b) // 3] = np.round(b[: len(b) // 3], 2)
    a[: len(a) // 3] = np.round(a[: len(a) // 3], 2) + 0.01
    if unsorted:
        rng.shuffle(b)
    i1, i2 = matching_time_indices(a, b, 0.01, offset)
    e1, e2 = evo_match(a, b, 0.01, offset)
    assert i1.tolist() == list(e1) and i2.tolist() == list(e2)


def test_associate_starts_from_the_shorter_trajectory() -> None:
    ref = np.arange(0.0, 1.0, 0.01)  # 100 Hz
    est = np.arange(0.0, 1.0, 1 / 30) + 0.002  # 30 Hz
    i_ref, i_est = associate_nearest(ref, est)
    assert len(i_est) == len(est) and np.all(np.abs(ref[i_ref] - est[i_est]) <= 0.01)
    i_ref2, i_est2 = associate_nearest(est, ref)  # roles swapped: the estimate is longer
    assert sorted(i_ref2.tolist()) == sorted(i_est.tolist())


def _traj() -> PoseTrajectory:
    ts = np.array([0, 10, 20, 30], dtype=np.int64) * 1_000_000
    R = so3_exp(np.array([[0, 0, 0], [0, 0, 0.2], [0, 0.1, 0.4], [0.3, 0.1, 0.4]]))
    t = np.array([[0, 0, 0], [1, 0, 0], [1, 2, 0], [1, 2, 3]], dtype=float)
    return PoseTrajectory(ts, R, t)


def test_interpolation_is_linear_and_slerp_and_never_extrapolates() -> None:
    tr = _traj()
    q = np.array([-1, 0, 5, 10, 15, 30, 31], dtype=np.int64) * 1_000_000
    out, valid = interpolate_poses(tr, q)
    assert valid.tolist() == [False, True, True, True, True, True, False]
    np.testing.assert_allclose(out.t, [[0, 0, 0], [0.5, 0, 0], [1, 0, 0], [1, 1, 0], [1, 2, 3]],
                               atol=1e-12)
    # Slerp half way: equal angles to both ends, the sum of the two being the gap.
    a0 = angle_between(tr.R[1], out.R[3])
    a1 = angle_between(out.R[3], tr.R[2])
    assert a0 == pytest.approx(a1, abs=1e-12)
    assert a0 + a1 == pytest.approx(float(angle_between(tr.R[1], tr.R[2])), abs=1e-12)
    np.testing.assert_allclose(out.R[-1], tr.R[-1], atol=1e-12)


def test_interpolation_does_not_bridge_dropouts() -> None:
    tr = _traj().subset(np.array([0, 1, 3]))  # gap 10 ms -> 30 ms
    q = np.array([5, 10, 20, 30], dtype=np.int64) * 1_000_000
    _, valid = interpolate_poses(tr, q, max_gap_ns=15_000_000)
    assert valid.tolist() == [True, True, False, True]


def test_hand_present_only_between_present_samples() -> None:
    ts = np.arange(5, dtype=np.int64) * 100
    present = np.array([1, 1, 0, 1, 1], bool)
    joints = np.arange(5, dtype=float)[:, None, None] * np.ones((5, 21, 3))
    tr = HandTrack(ts, present, joints)
    q = np.array([-10, 0, 50, 100, 150, 200, 250, 300, 350, 400, 410], dtype=np.int64)
    p, j = interpolate_hand(tr, q)
    assert p.tolist() == [False, True, True, True, False, False, False, True, True, True, False]
    np.testing.assert_allclose(j[2, 0], [0.5] * 3)
    np.testing.assert_allclose(j[8, 5], [3.5] * 3)
    assert np.isnan(j[4]).all()
    flags = np.array([0, 0, 0, 1, 0], bool)
    f = interpolate_flags(ts, flags, q)
    assert f.tolist() == [False, False, False, False, False, False, True, True, True, False, False]
