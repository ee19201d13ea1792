"""A small MANO-format pickle written by the tests, in the official file's layout.

``MANO_RIGHT.pkl`` holds chumpy arrays (``chumpy.ch.Ch`` objects whose state carries the
array as ``x``) and a ``scipy.sparse.csc_matrix`` joint regressor. This module reproduces
that layout without chumpy: a stand-in ``chumpy.ch.Ch`` class is registered under chumpy's
module name only while pickling, so the bytes name ``chumpy.ch.Ch`` exactly as the official
file does and the loader must read them without chumpy installed.

The model: 778 vertices around the built-in skeleton's rest joints (so its regressed joints
are known exactly), the fingertip vertices 745, 317, 444, 556, 673 at the rest fingertips and
skinned to their last bone only, random skinning weights elsewhere, random small shape and
pose-corrective blend shapes, and a random orthonormal PCA basis.
"""

from __future__ import annotations

import pickle
import sys
import types
from pathlib import Path

import numpy as np
import scipy.sparse as sp

from megovista_core.mano.skeleton import MANO21_FROM_OPENPOSE, MANO_PARENTS, TIP_PARENTS, TIP_VERTEX_IDS, rest_hand

V = 778


class _Ch:
    """Pickles like chumpy's ``Ch``: class ``chumpy.ch.Ch``, state dict with the array as ``x``."""

    def __init__(self, x: np.ndarray) -> None:
        self.x = np.asarray(x)

    def __getstate__(self) -> dict:
        return {"x": self.x, "_dirty_vars": set(), "_itr": None}


_Ch.__module__ = "chumpy.ch"
_Ch.__qualname__ = "Ch"
_Ch.__name__ = "Ch"


def make_model(side: str, seed: int, pose_correctives: bool = True) -> dict[str, np.ndarray]:
    """The arrays of a synthetic MANO model (plain numpy)."""
    rng = np.random.default_rng(seed)
    rest21 = rest_hand(side)[MANO21_FROM_OPENPOSE]            # 16 joints + 5 tips, MANO21 order
    J16 = rest21[:16]
    v = np.zeros((V, 3))
    weights = np.zeros((V, 16))
    reg = np.zeros((16, V))
    used = set(int(i) for i in TIP_VERTEX_IDS)
    free = [i for i in range(V) if i not in used]
    pos = 0
    # Four vertices per joint in symmetric pairs: their mean is the joint.
    for j in range(16):
        offs = rng.normal(0, 0.006, (2, 3))
        for o in (offs[0], -offs[0], offs[1], -offs[1]):
            i = free[pos]
            pos += 1
            v[i] = J16[j] + o
            reg[j, i] = 0.25
            weights[i, j] = 1.0
    # Fingertips: at the rest tips, rigid on the last bone.
    for k, (vid, parent) in enumerate(zip(TIP_VERTEX_IDS, TIP_PARENTS)):
        v[vid] = rest21[16 + k]
        weights[vid, parent] = 1.0
    # The rest: near random joints, blended weights.
    for i in free[pos:]:
        a = rng.integers(16)
        b = int(MANO_PARENTS[a]) if a > 0 else 0
        v[i] = J16[a] + rng.normal(0, 0.01, 3)
        wa = rng.uniform(0.5, 1.0)
        weights[i, a] += wa
        weights[i, b] += 1.0 - wa
    shapedirs = rng.normal(0, 1e-3, (V, 3, 10))
    posedirs = rng.normal(0, 2e-4, (V, 3, 135)) if pose_correctives else np.zeros((V, 3, 135))
    comps = np.linalg.qr(rng.normal(size=(45, 45)))[0].T
    kintree = np.stack([np.where(MANO_PARENTS < 0, 2**32 - 1, MANO_PARENTS), np.arange(16)]).astype(np.int64)
    return {"v_template": v, "shapedirs": shapedirs, "posedirs": posedirs, "J_regressor": reg,
            "weights": weights, "kintree_table": kintree, "f": rng.integers(0, V, (1538, 3)).astype(np.int64),
            "hands_components": comps, "hands_mean": rng.normal(0, 0.1, 45), "J": J16.copy(),
            "bs_style": "lbs", "bs_type": "lrotmin"}


def write_mano_pickle(path: Path, model: dict[str, np.ndarray], chumpy: bool = True) -> Path:
    """Write ``model`` as an official-layout pickle (chumpy arrays, sparse regressor)."""
    d: dict = {}
    for k, val in model.items():
        if k == "J_regressor":
            d[k] = sp.csc_matrix(val)
        elif chumpy and k in ("shapedirs", "v_template", "J", "weights"):
            d[k] = _Ch(val)
        else:
            d[k] = val
    fake = types.ModuleType("chumpy")
    fake_ch = types.ModuleType("chumpy.ch")
    fake_ch.Ch = _Ch  # type: ignore[attr-defined]
    saved = {n: sys.modules.get(n) for n in ("chumpy", "chumpy.ch")}
    sys.modules["chumpy"], sys.modules["chumpy.ch"] = fake, fake_ch
    try:
        with open(path, "wb") as f:
            pickle.dump(d, f, protocol=2)
    finally:
        for n, mod in saved.items():
            if mod is None:
                sys.modules.pop(n, None)
            else:
                sys.modules[n] = mod
    return path


def write_mano_dir(folder: Path, seed: int = 0, pose_correctives: bool = True,
                   left_bug: bool = False) -> Path:
    """``MANO_RIGHT.pkl`` and ``MANO_LEFT.pkl`` in ``folder``.

    Args:
        left_bug: give the left file the right file's ``shapedirs`` (the official files' defect).
    """
    folder.mkdir(parents=True, exist_ok=True)
    right = make_model("right", seed, pose_correctives)
    left = make_model("left", seed + 1, pose_correctives)
    if left_bug:
        left["shapedirs"] = right["shapedirs"].copy()
    write_mano_pickle(folder / "MANO_RIGHT.pkl", right)
    write_mano_pickle(folder / "MANO_LEFT.pkl", left)
    return folder
