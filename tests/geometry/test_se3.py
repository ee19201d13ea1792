"""Rigid3 and the batched pose helpers: inverse, composition, matrices, dict I/O."""

from __future__ import annotations

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from megovista_core.geometry.se3 import Rigid3, compose_poses, invert_poses
from megovista_core.geometry.so3 import so3_exp

SETTINGS = settings(derandomize=True, database=None, deadline=None, max_examples=150)

vec3 = hnp.arrays(np.float64, 3, elements=st.floats(-3.0, 3.0))
poses = st.builds(lambda w, t: Rigid3(so3_exp(w), t * 10.0), vec3, vec3)


@SETTINGS
@given(T=poses, x=hnp.arrays(np.float64, (5, 3), elements=st.floats(-5, 5)))
def test_inverse(T: Rigid3, x: np.ndarray) -> None:
    np.testing.assert_allclose(T.inverse().apply(T.apply(x)), x, atol=1e-12)
    I = T @ T.inverse()
    np.testing.assert_allclose(I.R, np.eye(3), atol=1e-14)
    np.testing.assert_allclose(I.t, 0.0, atol=1e-13)
    np.testing.assert_allclose(T.inverse().matrix(), np.linalg.inv(T.matrix()), atol=1e-12)
    np.testing.assert_allclose(T.center, T.inverse().t, atol=1e-14)


@SETTINGS
@given(A=poses, B=poses, C=poses, x=hnp.arrays(np.float64, 3, elements=st.floats(-5, 5)))
def test_compose(A: Rigid3, B: Rigid3, C: Rigid3, x: np.ndarray) -> None:
    # c_from_a = c_from_b @ b_from_a: apply b_from_a first.
    np.testing.assert_allclose((A @ B).apply(x), A.apply(B.apply(x)), atol=1e-11)
    np.testing.assert_allclose((A @ B).matrix(), A.matrix() @ B.matrix(), atol=1e-11)
    np.testing.assert_allclose(((A @ B) @ C).matrix(), (A @ (B @ C)).matrix(), atol=1e-10)
    np.testing.assert_allclose((A @ B).inverse().matrix(), (B.inverse() @ A.inverse()).matrix(), atol=1e-11)


def test_matrix_and_dict_round_trip(rng) -> None:
    T = Rigid3(so3_exp(rng.normal(size=3)), rng.normal(size=3))
    back = Rigid3.from_matrix(T.matrix())
    np.testing.assert_allclose(back.matrix(), T.matrix(), atol=1e-15)
    d = T.to_dict()
    assert set(d) == {"qvec_wxyz", "tvec"} and len(d["qvec_wxyz"]) == 4
    np.testing.assert_allclose(Rigid3.from_dict(d).matrix(), T.matrix(), atol=1e-15)
    np.testing.assert_allclose(Rigid3.from_qvec_tvec(T.qvec_wxyz, T.t).R, T.R, atol=1e-15)
    ident = Rigid3.identity()
    np.testing.assert_array_equal(ident.matrix(), np.eye(4))
    # from_matrix projects a slightly non-orthonormal rotation onto SO(3).
    M = T.matrix()
    M[:3, :3] += 1e-7
    R = Rigid3.from_matrix(M).R
    np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-14)


def test_batched_invert_and_compose(rng) -> None:
    R = so3_exp(rng.normal(size=(7, 3)))
    t = rng.normal(size=(7, 3))
    Ri, ti = invert_poses(R, t)
    Rc, tc = compose_poses(R, t, Ri, ti)
    np.testing.assert_allclose(Rc, np.broadcast_to(np.eye(3), (7, 3, 3)), atol=1e-14)
    np.testing.assert_allclose(tc, 0.0, atol=1e-14)
    for i in range(7):
        A, B = Rigid3(R[i], t[i]), Rigid3(R[(i + 1) % 7], t[(i + 1) % 7])
        Rab, tab = compose_poses(R[i], t[i], B.R, B.t)
        np.testing.assert_allclose(Rab, (A @ B).R, atol=1e-15)
        np.testing.assert_allclose(tab, (A @ B).t, atol=1e-15)
