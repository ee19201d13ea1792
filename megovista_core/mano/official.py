"""The official MANO model (``MANO_RIGHT.pkl`` / ``MANO_LEFT.pkl``), loaded from a user's folder.

MANO's files are pickles written with ``chumpy`` arrays and a ``scipy.sparse`` joint
regressor. They are read here *without* chumpy and without executing arbitrary code: a
restricted unpickler admits only numpy's array reconstruction, ``scipy.sparse`` matrices and
chumpy's array classes, whose state (the ``x`` array) is turned back into numpy. Keys used
(the official layout): ``v_template`` (778, 3), ``shapedirs`` (778, 3, 10), ``posedirs``
(778, 3, 135), ``J_regressor`` (16, 778), ``weights`` (778, 16), ``kintree_table`` (2, 16),
``f`` (1538, 3), ``hands_components`` (45, 45), ``hands_mean`` (45,).

:class:`ManoLayer` is a drop-in :class:`~megovista_core.mano.layer.HandLayer`: the same
``forward(global_orient, hand_pose, betas, transl)`` returning 21 joints in the order of
DESIGN 4.5, plus the mesh. Forward is MANO's linear blend skinning: shape blend shapes, joint
regression from the shaped mesh, pose-corrective blend shapes from ``(R_k − I)`` of the 15
finger joints, rigid transforms along the kinematic tree, skinning with ``weights``; the
five fingertips are the standard vertices 745, 317, 444, 556, 673 (thumb, index, middle,
ring, little). ``hand_pose`` is either 45 axis-angle values or ``num_pca_comps`` PCA
coefficients over ``hands_components``; with ``flat_hand_mean=False`` MANO's mean pose
``hands_mean`` is added (the official convention), with ``True`` (our default, like the
built-in skeleton) a zero ``hand_pose`` is the flat template hand.
"""

from __future__ import annotations

import io
import pickle
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor

from megovista_core.errors import InputError
from megovista_core.geometry.so3_torch import axis_angle_to_matrix
from megovista_core.mano.layer import HandLayer, HandOutput, _openpose_index
from megovista_core.mano.skeleton import MANO_PARENTS, OPENPOSE_FROM_MANO21, TIP_VERTEX_IDS

MANO_FILES = {"right": "MANO_RIGHT.pkl", "left": "MANO_LEFT.pkl"}
REQUIRED_KEYS = ("v_template", "shapedirs", "posedirs", "J_regressor", "weights", "kintree_table")
SOURCE_OFFICIAL = "official MANO model ({file})"


# --------------------------------------------------------------------------- safe unpickling
class _ChumpyArray:
    """Stand-in for chumpy's array classes: keeps the pickled state, exposes ``x``."""

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        self.state: dict[str, Any] = {}

    def __setstate__(self, state: Any) -> None:
        self.state = state if isinstance(state, dict) else {"x": state}

    def array(self) -> np.ndarray:
        for key in ("x", "a", "r"):
            if key in self.state:
                return np.asarray(self.state[key])
        raise pickle.UnpicklingError(f"chumpy object without an array (keys {sorted(self.state)})")


_ALLOWED = {
    ("numpy.core.multiarray", "_reconstruct"), ("numpy.core.multiarray", "scalar"),
    ("numpy._core.multiarray", "_reconstruct"), ("numpy._core.multiarray", "scalar"),
    ("numpy", "ndarray"), ("numpy", "dtype"), ("numpy.core.numeric", "_frombuffer"),
    ("numpy._core.numeric", "_frombuffer"), ("builtins", "slice"), ("copy_reg", "_reconstructor"),
    ("copyreg", "_reconstructor"), ("__builtin__", "object"), ("builtins", "object"),
    ("_codecs", "encode"), ("builtins", "set"), ("__builtin__", "set"),
}
_SPARSE = {"csc_matrix", "csr_matrix", "coo_matrix", "csc_array", "csr_array", "coo_array"}


class _RestrictedUnpickler(pickle.Unpickler):
    """Admits numpy arrays, scipy.sparse matrices and chumpy arrays; nothing else."""

    def find_class(self, module: str, name: str) -> Any:
        if module.startswith("chumpy"):
            return _ChumpyArray
        if (module, name) in _ALLOWED:
            mod = {"copy_reg": "copyreg", "__builtin__": "builtins"}.get(module, module)
            return super().find_class(mod, name)
        if module.startswith("scipy.sparse") and name in _SPARSE:
            import scipy.sparse as sp

            return getattr(sp, name)
        raise pickle.UnpicklingError(f"{module}.{name} is not allowed in a MANO file")


def _to_numpy(v: Any) -> np.ndarray:
    if isinstance(v, _ChumpyArray):
        return v.array()
    if hasattr(v, "toarray"):  # scipy.sparse
        return np.asarray(v.toarray())
    return np.asarray(v)


def read_mano_pickle(path: str | Path) -> dict[str, np.ndarray]:
    """Read an official MANO pickle into plain numpy arrays.

    Args:
        path: ``MANO_RIGHT.pkl`` or ``MANO_LEFT.pkl`` (chumpy-based or already converted).

    Returns:
        key -> float64/int64 array for every array-like entry.

    Raises:
        InputError: unreadable file, disallowed content, or a missing or misshapen key.
    """
    p = Path(path)
    try:
        data = p.read_bytes()
    except OSError as e:
        raise InputError(f"cannot read the MANO file {p}: {e}", topic=str(p)) from None
    try:
        raw = _RestrictedUnpickler(io.BytesIO(data), encoding="latin1").load()
    except (pickle.UnpicklingError, EOFError, AttributeError, ValueError, TypeError,
            ImportError, IndexError, KeyError) as e:
        raise InputError(f"{p} is not a readable MANO pickle: {e}", topic=str(p),
                         rule="official MANO pickle (numpy / chumpy arrays, scipy.sparse regressor)") from None
    if not isinstance(raw, dict):
        raise InputError(f"{p}: a MANO pickle holds a dict", topic=str(p), rule="MANO layout")
    out: dict[str, np.ndarray] = {}
    for k, v in raw.items():
        if isinstance(v, (str, bytes)):
            continue
        try:
            out[str(k)] = _to_numpy(v)
        except (pickle.UnpicklingError, ValueError, TypeError):
            continue
    for key in REQUIRED_KEYS:
        if key not in out:
            raise InputError(f"{p}: MANO key {key!r} missing", topic=str(p), field=key,
                             rule="MANO layout")
    V = out["v_template"].shape[0]
    shapes = {"v_template": (V, 3), "weights": (V, 16), "J_regressor": (16, V),
              "kintree_table": (2, 16)}
    for key, shape in shapes.items():
        if out[key].shape != shape:
            raise InputError(f"{p}: {key} has shape {out[key].shape}, expected {shape}",
                             topic=str(p), field=key, rule="MANO layout")
    if out["shapedirs"].shape[:2] != (V, 3) or out["posedirs"].shape != (V, 3, 135):
        raise InputError(f"{p}: shapedirs (V, 3, B) and posedirs (V, 3, 135) expected, got "
                         f"{out['shapedirs'].shape} and {out['posedirs'].shape}", topic=str(p),
                         field="shapedirs/posedirs", rule="MANO layout")
    if V <= int(TIP_VERTEX_IDS.max()):
        raise InputError(f"{p}: {V} vertices, the fingertip vertices need at least "
                         f"{int(TIP_VERTEX_IDS.max()) + 1}", topic=str(p), field="v_template",
                         rule="MANO layout (778 vertices)")
    parents = out["kintree_table"][0].astype(np.int64)
    parents[0] = -1
    if not np.array_equal(parents, MANO_PARENTS):
        raise InputError(f"{p}: kintree_table is not MANO's kinematic tree", topic=str(p),
                         field="kintree_table", rule="MANO layout")
    return out


# --------------------------------------------------------------------------- the layer
class ManoLayer(HandLayer):
    """MANO with its mesh (linear blend skinning), a drop-in :class:`HandLayer`.

    Args:
        side: ``left`` or ``right``.
        model: the arrays of :func:`read_mano_pickle`.
        source: where it comes from (printed wherever the model is used).
        num_pca_comps: None for 45 axis-angle ``hand_pose``, else that many PCA coefficients.
        flat_hand_mean: a zero ``hand_pose`` is the flat hand (True) or MANO's mean pose.
        num_betas: shape coefficients used (≤ the file's, 10 for MANO).
    """

    def __init__(self, side: str, model: dict[str, np.ndarray], source: str,
                 num_pca_comps: int | None = None, flat_hand_mean: bool = True,
                 num_betas: int = 10) -> None:
        v_template = np.asarray(model["v_template"], dtype=np.float64)
        shapedirs = np.asarray(model["shapedirs"], dtype=np.float64)[:, :, :num_betas]
        if shapedirs.shape[2] < num_betas:
            shapedirs = np.concatenate(
                [shapedirs, np.zeros(shapedirs.shape[:2] + (num_betas - shapedirs.shape[2],))], 2)
        J_reg = np.asarray(model["J_regressor"], dtype=np.float64)
        # The joints-only view of MANO (used by rest_joints and anything that asks for the
        # skeleton): regressed rest joints + the fingertip vertices, and their shape directions.
        rest16 = J_reg @ v_template
        rest21 = np.concatenate([rest16, v_template[TIP_VERTEX_IDS]])
        dirs16 = np.einsum("jv,vck->kjc", J_reg, shapedirs)
        dirs21 = np.concatenate([dirs16, np.transpose(shapedirs[TIP_VERTEX_IDS], (2, 0, 1))], 1)
        super().__init__(side, rest21[OPENPOSE_FROM_MANO21], dirs21[:, OPENPOSE_FROM_MANO21], source)
        self.num_pca_comps = num_pca_comps
        self.flat_hand_mean = flat_hand_mean
        self.register_buffer("v_template", torch.tensor(v_template))
        self.register_buffer("shapedirs", torch.tensor(shapedirs))                 # (V, 3, B)
        posedirs = np.asarray(model["posedirs"], dtype=np.float64)
        self.register_buffer("posedirs", torch.tensor(posedirs.reshape(-1, 135).T.copy()))  # (135, 3V)
        self.register_buffer("J_regressor", torch.tensor(J_reg))                   # (16, V)
        self.register_buffer("lbs_weights", torch.tensor(np.asarray(model["weights"], np.float64)))
        comps = model.get("hands_components")
        mean = model.get("hands_mean")
        comps = np.eye(45) if comps is None else np.asarray(comps, np.float64).reshape(-1, 45)
        mean = np.zeros(45) if mean is None else np.asarray(mean, np.float64).reshape(45)
        if num_pca_comps is not None and not 1 <= num_pca_comps <= comps.shape[0]:
            raise InputError(f"num_pca_comps must be in 1..{comps.shape[0]}", field="num_pca_comps")
        self.register_buffer("hands_components", torch.tensor(comps))
        self.register_buffer("hands_mean", torch.tensor(mean))
        faces = model.get("f")
        self.faces = None if faces is None else np.asarray(faces, dtype=np.int64)

    @property
    def is_official(self) -> bool:
        return True

    def full_hand_pose(self, hand_pose: Tensor) -> Tensor:
        """(B, 45) axis-angle finger pose from the layer's ``hand_pose`` input (PCA or not)."""
        hp = hand_pose.to(self.hands_components.dtype)
        if self.num_pca_comps is not None:
            hp = hp[:, : self.num_pca_comps] @ self.hands_components[: self.num_pca_comps]
        if not self.flat_hand_mean:
            hp = hp + self.hands_mean
        return hp

    def forward(self, global_orient: Tensor, hand_pose: Tensor, betas: Tensor | None = None,
                transl: Tensor | None = None) -> HandOutput:
        """Pose the mesh.

        Args:
            global_orient: (B, 3) axis-angle about the wrist joint, radians.
            hand_pose: (B, 45) axis-angle, or (B, num_pca_comps) PCA coefficients.
            betas: (B, 10) or (10,) shape, or None.
            transl: (B, 3) metres, or None.

        Returns:
            HandOutput with joints (B, 21, 3) (DESIGN 4.5 order) and vertices (B, 778, 3).
        """
        B = global_orient.shape[0]
        dtype = global_orient.dtype
        vt = self.v_template.to(dtype)
        if betas is None:
            v_shaped = vt[None].expand(B, -1, -1)
        else:
            b = betas.to(dtype)
            if b.dim() == 1:
                b = b[None]
            b = b.expand(B, -1)
            v_shaped = vt[None] + torch.einsum("bk,vck->bvc", b, self.shapedirs.to(dtype))
        J = torch.einsum("jv,bvc->bjc", self.J_regressor.to(dtype), v_shaped)  # (B, 16, 3)
        pose = torch.cat([global_orient.reshape(B, 1, 3),
                          self.full_hand_pose(hand_pose).to(dtype).reshape(B, 15, 3)], 1)
        R = axis_angle_to_matrix(pose)                                        # (B, 16, 3, 3)
        eye = torch.eye(3, dtype=dtype, device=R.device)
        pose_feature = (R[:, 1:] - eye).reshape(B, 135)
        v_posed = v_shaped + (pose_feature @ self.posedirs.to(dtype)).reshape(B, -1, 3)
        # Rigid transforms along the tree: G_k = G_parent · [R_k | J_k − J_parent].
        G_R: list[Tensor] = [R[:, 0]]
        G_t: list[Tensor] = [J[:, 0]]
        for k in range(1, 16):
            p = int(MANO_PARENTS[k])
            G_t.append(G_t[p] + (G_R[p] @ (J[:, k] - J[:, p])[..., None])[..., 0])
            G_R.append(G_R[p] @ R[:, k])
        GR = torch.stack(G_R, 1)                                              # (B, 16, 3, 3)
        Gt = torch.stack(G_t, 1)                                              # (B, 16, 3)
        # Skinning transforms remove the rest joint: A_k x = G_R (x − J_k) + G_t.
        At = Gt - (GR @ J[..., None])[..., 0]
        W = self.lbs_weights.to(dtype)
        TR = torch.einsum("vk,bkij->bvij", W, GR)
        Tt = torch.einsum("vk,bki->bvi", W, At)
        verts = (TR @ v_posed[..., None])[..., 0] + Tt
        joints21 = torch.cat([Gt, verts[:, torch.as_tensor(TIP_VERTEX_IDS, device=verts.device)]], 1)
        if transl is not None:
            tr = transl.reshape(B, 1, 3).to(dtype)
            joints21 = joints21 + tr
            verts = verts + tr
        return HandOutput(joints21[:, _openpose_index(joints21.device)], verts)


def _fix_left_shapedirs(left: dict[str, np.ndarray], right_path: Path, mode: bool | None) -> bool:
    """MANO's left file ships the right hand's ``shapedirs`` (x not mirrored; smplx issue #48).

    Args:
        left: the left model's arrays (modified in place when fixed).
        right_path: where the right file would be.
        mode: True always flips x, False never, None flips when the right file is there and
            the two x-columns agree (the known defect).

    Returns:
        Whether x was flipped.
    """
    if mode is False:
        return False
    if mode is None:
        if not right_path.is_file():
            return False
        right = read_mano_pickle(right_path)
        if right["shapedirs"].shape != left["shapedirs"].shape:
            return False
        if np.abs(left["shapedirs"][:, 0] - right["shapedirs"][:, 0]).sum() >= 1.0:
            return False
    left["shapedirs"] = left["shapedirs"].copy()
    left["shapedirs"][:, 0] *= -1.0
    return True


def load_mano_layer(mano_dir: str | Path, side: str, num_pca_comps: int | None = None,
                    flat_hand_mean: bool = True, fix_left_shapedirs: bool | None = None) -> ManoLayer:
    """Load the official MANO model of one side from a user's folder.

    Args:
        mano_dir: folder holding ``MANO_RIGHT.pkl`` / ``MANO_LEFT.pkl``.
        side: ``left`` or ``right``.
        num_pca_comps: None (45 axis-angle values) or the number of PCA coefficients.
        flat_hand_mean: see :class:`ManoLayer`.
        fix_left_shapedirs: the left file's shape-direction defect (see
            :func:`_fix_left_shapedirs`); None detects it.

    Returns:
        The layer; its ``source`` names the file (and the fix, if applied).

    Raises:
        InputError: no such file, or a malformed one.
    """
    if side not in MANO_FILES:
        raise InputError(f"side must be 'left' or 'right', got {side!r}", field="side")
    folder = Path(mano_dir)
    path = folder / MANO_FILES[side]
    if not path.is_file():
        raise InputError(f"the MANO folder {folder} has no {MANO_FILES[side]}", topic=str(folder),
                         field=MANO_FILES[side], rule="--mano-dir holds MANO_RIGHT.pkl and MANO_LEFT.pkl")
    model = read_mano_pickle(path)
    source = SOURCE_OFFICIAL.format(file=path)
    if side == "left" and _fix_left_shapedirs(model, folder / MANO_FILES["right"], fix_left_shapedirs):
        source += ", left shapedirs x mirrored"
    return ManoLayer(side, model, source, num_pca_comps, flat_hand_mean)


__all__ = ["MANO_FILES", "ManoLayer", "load_mano_layer", "read_mano_pickle"]
