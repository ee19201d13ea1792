"""The MANO layer: the official-file loader (on a test-made pickle), LBS, PCA, the factory."""

from __future__ import annotations

import pickle
from pathlib import Path

import numpy as np
import pytest
import torch

from megovista_core.errors import InputError
from megovista_core.geometry.so3 import so3_exp
from megovista_core.mano.layer import HandLayer, builtin_hand_layer, hand_layer
from megovista_core.mano.official import ManoLayer, load_mano_layer, read_mano_pickle
from megovista_core.mano.skeleton import (MANO_PARENTS, OPENPOSE_FROM_MANO21,
                                           TIP_VERTEX_IDS, rest_hand)
from tests.mano.mano_fixture import make_model, write_mano_dir, write_mano_pickle


def _lbs_reference(m: dict, go: np.ndarray, hp: np.ndarray, betas: np.ndarray, transl: np.ndarray) -> tuple:
    """MANO's linear blend skinning written out per vertex, one hand (independent of the layer)."""
    v = m["v_template"] + m["shapedirs"] @ betas
    J = m["J_regressor"] @ v
    aa = np.concatenate([go[None], hp.reshape(15, 3)])
    R = so3_exp(aa)
    v = v + (m["posedirs"].reshape(-1, 135) @ (R[1:] - np.eye(3)).reshape(135)).reshape(-1, 3)
    G = [np.eye(4) for _ in range(16)]
    for k in range(16):
        L = np.eye(4)
        L[:3, :3] = R[k]
        L[:3, 3] = J[k] - (J[MANO_PARENTS[k]] if k else 0)
        G[k] = L if k == 0 else G[MANO_PARENTS[k]] @ L
    A = []
    for k in range(16):
        T = G[k].copy()
        T[:3, 3] -= G[k][:3, :3] @ J[k]
        A.append(T)
    verts = np.zeros_like(v)
    for i in range(len(v)):
        T = sum(m["weights"][i, k] * A[k] for k in range(16))
        verts[i] = T[:3, :3] @ v[i] + T[:3, 3]
    joints21 = np.concatenate([np.stack([G[k][:3, 3] for k in range(16)]), verts[TIP_VERTEX_IDS]])
    return joints21[OPENPOSE_FROM_MANO21] + transl, verts + transl


def test_loader_reads_the_chumpy_layout_without_chumpy(mano_dir: Path) -> None:
    import importlib.util

    assert importlib.util.find_spec("chumpy") is None  # the official files' library is not installed
    raw = (mano_dir / "MANO_RIGHT.pkl").read_bytes()
    assert b"chumpy.ch" in raw and b"csc_matrix" in raw
    m = read_mano_pickle(mano_dir / "MANO_RIGHT.pkl")
    ref = make_model("right", 3)
    for k in ("v_template", "shapedirs", "posedirs", "J_regressor", "weights", "hands_components"):
        np.testing.assert_array_equal(m[k], ref[k])
    assert m["kintree_table"].shape == (2, 16)


def test_rest_pose_and_joints_only_view(mano_dir: Path) -> None:
    layer = load_mano_layer(mano_dir, "right")
    assert layer.is_official and "official MANO" in layer.source and isinstance(layer, HandLayer)
    z3, z45 = torch.zeros(1, 3, dtype=torch.float64), torch.zeros(1, 45, dtype=torch.float64)
    out = layer(z3, z45)
    # The fixture's regressor reproduces the built-in skeleton's rest joints exactly.
    np.testing.assert_allclose(out.joints[0].numpy(), rest_hand("right"), atol=1e-12)
    np.testing.assert_allclose(out.vertices[0].numpy(), make_model("right", 3)["v_template"], atol=1e-12)
    # rest_joints(betas) (the joints-only view) agrees with the mesh at zero pose for any shape.
    b = torch.tensor(np.random.default_rng(1).normal(0, 1, (2, 10)))
    out = layer(z3.expand(2, 3), z45.expand(2, 45), b)
    np.testing.assert_allclose(layer.rest_joints(b)[:, OPENPOSE_FROM_MANO21].numpy(), out.joints.numpy(), atol=1e-12)


def test_lbs_matches_a_per_vertex_reference(mano_dir: Path) -> None:
    rng = np.random.default_rng(7)
    m = read_mano_pickle(mano_dir / "MANO_LEFT.pkl")
    layer = load_mano_layer(mano_dir, "left", fix_left_shapedirs=False)
    go, hp, b, t = rng.normal(0, 0.8, 3), rng.normal(0, 0.4, 45), rng.normal(0, 1, 10), rng.normal(0, 0.2, 3)
    out = layer(*(torch.tensor(x[None]) for x in (go, hp, b, t)))
    j_ref, v_ref = _lbs_reference(m, go, hp, b, t)
    np.testing.assert_allclose(out.joints[0].numpy(), j_ref, atol=1e-10)
    np.testing.assert_allclose(out.vertices[0].numpy(), v_ref, atol=1e-10)


def test_without_pose_correctives_joints_equal_the_kinematic_skeleton(tmp_path: Path) -> None:
    folder = write_mano_dir(tmp_path, seed=5, pose_correctives=False)
    mano = load_mano_layer(folder, "right")
    builtin = builtin_hand_layer("right")
    rng = np.random.default_rng(2)
    go, hp, t = rng.normal(0, 1, (4, 3)), rng.normal(0, 0.5, (4, 45)), rng.normal(0, 0.3, (4, 3))
    a = mano.joints_numpy(go, hp, None, t)
    b = builtin.joints_numpy(go, hp, None, t)
    np.testing.assert_allclose(a, b, atol=1e-12)


def test_pca_and_mean_pose(mano_dir: Path) -> None:
    m = read_mano_pickle(mano_dir / "MANO_RIGHT.pkl")
    full = load_mano_layer(mano_dir, "right")
    pca = load_mano_layer(mano_dir, "right", num_pca_comps=12, flat_hand_mean=False)
    rng = np.random.default_rng(4)
    c = rng.normal(0, 1, (3, 12))
    go = rng.normal(0, 0.5, (3, 3))
    aa = c @ m["hands_components"][:12] + m["hands_mean"]
    np.testing.assert_allclose(pca.joints_numpy(go, c), full.joints_numpy(go, aa), atol=1e-12)
    with pytest.raises(InputError):
        load_mano_layer(mano_dir, "right", num_pca_comps=46)


def test_left_shapedirs_defect_is_detected_and_mirrored(tmp_path: Path) -> None:
    folder = write_mano_dir(tmp_path / "bug", seed=1, left_bug=True)
    fixed = load_mano_layer(folder, "left")
    assert "mirrored" in fixed.source
    right = read_mano_pickle(folder / "MANO_RIGHT.pkl")
    np.testing.assert_allclose(fixed.shapedirs[:, 0].numpy(), -right["shapedirs"][:, 0, :10])
    np.testing.assert_allclose(fixed.shapedirs[:, 1:].numpy(), right["shapedirs"][:, 1:, :10])
    clean = load_mano_layer(write_mano_dir(tmp_path / "ok", seed=1), "left")
    assert "mirrored" not in clean.source


def test_gradients_flow(mano_dir: Path) -> None:
    layer = load_mano_layer(mano_dir, "right")
    rng = np.random.default_rng(0)
    x = [torch.tensor(rng.normal(0, s, (2, n)), requires_grad=True)
         for s, n in ((0.5, 3), (0.3, 45), (1.0, 10), (0.1, 3))]
    assert torch.autograd.gradcheck(lambda a, b, c, d: layer(a, b, c, d).joints, x, eps=1e-6, atol=1e-6)


def test_factory_and_errors(mano_dir: Path, tmp_path: Path) -> None:
    assert not hand_layer("left").is_official
    assert "not the official" in hand_layer("left").source
    assert isinstance(hand_layer("left", mano_dir), ManoLayer)
    with pytest.raises(InputError, match="MANO_LEFT.pkl"):
        hand_layer("left", tmp_path)
    (tmp_path / "MANO_RIGHT.pkl").write_bytes(b"not a pickle")
    with pytest.raises(InputError, match="not a readable MANO pickle"):
        load_mano_layer(tmp_path, "right")


def test_loader_refuses_code_in_the_pickle(tmp_path: Path) -> None:
    class Evil:
        def __reduce__(self):
            import os

            return (os.system, ("echo pwned",))

    folder = tmp_path / "evil"
    folder.mkdir()
    (folder / "MANO_RIGHT.pkl").write_bytes(pickle.dumps({"v_template": Evil()}))
    with pytest.raises(InputError, match="not allowed"):
        load_mano_layer(folder, "right")


def test_malformed_layout_names_the_key(tmp_path: Path) -> None:
    m = make_model("right", 0)
    m["weights"] = m["weights"][:, :15]
    folder = tmp_path / "bad"
    folder.mkdir()
    write_mano_pickle(folder / "MANO_RIGHT.pkl", m)
    with pytest.raises(InputError) as e:
        load_mano_layer(folder, "right")
    assert e.value.field == "weights"
