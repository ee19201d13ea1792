"""Hand-eye calibration ``AX = XB`` from a calibration capture (the paper's spatial calibration).

The rig (MID camera, pose ``world_from_rig`` from the pipeline's labels) and the headset's
marker cluster (``mocap_from_cluster`` from motion capture) are rigidly joined:
``mocap_from_rig(t) = mocap_from_cluster(t) · cluster_from_rig``. For two times i, j the
relative motions ``A = T_rig,i⁻¹ T_rig,j`` and ``B = T_cl,i⁻¹ T_cl,j`` satisfy
``A Y = Y B`` with ``Y = rig_from_cluster`` (the world/mocap gauge cancels). Scale is fixed
at 1 (the labels are metric).

Solver: Park–Martin — the rotation by Kabsch on the log-rotation vectors (``α = R_Y β``), the
translation by linear least squares on ``(R_A − I) t_Y = R_Y t_B − t_A`` — then a
Gauss–Newton refinement of all six parameters (``scipy.optimize.least_squares``) on the
residual ``(A Y)⁻¹ (Y B)``. The output is ``cluster_from_rig = Y⁻¹``.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numpy.typing import NDArray
from scipy.optimize import least_squares

from megovista_core.errors import InputError, QualityError
from megovista_core.eval.association import interpolate_poses
from megovista_core.geometry.se3 import Rigid3, compose_poses, invert_poses
from megovista_core.geometry.so3 import so3_exp, so3_log
from megovista_core.labels.trajectory import PoseTrajectory, read_tum

Array = NDArray[np.float64]


@dataclass(frozen=True)
class HandEyeParams:
    """Pair selection and solver settings.

    Attributes:
        min_dt_s, max_dt_s: time separation of a pair, seconds.
        min_rotation_deg: the smaller of the two relative rotations of a pair must exceed this.
        max_pairs: pairs used at most (spread evenly over the capture).
        pair_offsets: number of separations tried per start frame between min and max.
        max_reference_gap_s: do not interpolate the cluster across gaps longer than this.
        min_pairs: fewest usable pairs.
        min_axis_spread_deg: the pair rotation axes must spread at least this much (two
            non-parallel axes are needed for a unique solution).
    """

    min_dt_s: float = 0.3
    max_dt_s: float = 1.0
    min_rotation_deg: float = 5.0
    max_pairs: int = 3000
    pair_offsets: int = 4
    max_reference_gap_s: float = 0.1
    min_pairs: int = 10
    min_axis_spread_deg: float = 10.0


@dataclass(frozen=True)
class HandEyeResult:
    """The solved transform and how well it explains the pairs.

    Attributes:
        cluster_from_rig: X of DESIGN 5.
        num_pairs: relative-motion pairs used.
        rotation_residual_deg: RMS angle of ``(A Y)⁻¹ (Y B)`` over the pairs, degrees.
        translation_residual_mm: RMS translation of the same, mm.
    """

    cluster_from_rig: Rigid3
    num_pairs: int
    rotation_residual_deg: float
    translation_residual_mm: float

    def text(self) -> str:
        """A short human-readable summary."""
        q = self.cluster_from_rig.qvec_wxyz
        t = self.cluster_from_rig.t
        return "\n".join([
            "hand-eye calibration (AX = XB, scale fixed at 1)",
            f"  pairs                  {self.num_pairs}",
            f"  rotation residual      {self.rotation_residual_deg:.4f} deg (RMS)",
            f"  translation residual   {self.translation_residual_mm:.3f} mm (RMS)",
            "  cluster_from_rig qvec_wxyz " + " ".join(f"{v:+.9f}" for v in q),
            "  cluster_from_rig tvec (m)  " + " ".join(f"{v:+.6f}" for v in t),
        ])


def select_pairs(rig: PoseTrajectory, cluster: PoseTrajectory,
                 params: HandEyeParams = HandEyeParams()) -> NDArray[np.int64]:
    """Pairs (i, j) between ``min_dt`` and ``max_dt`` apart whose relative rotations (both
    the rig's and the cluster's) exceed ``min_rotation_deg``.

    Args:
        rig: ``world_from_rig`` at N timestamps.
        cluster: ``mocap_from_cluster`` at the same timestamps.
        params: selection settings.

    Returns:
        (K, 2) index pairs, at most ``max_pairs``.
    """
    t = rig.timestamps_ns
    cand = []
    for dt in np.linspace(params.min_dt_s, params.max_dt_s, max(1, params.pair_offsets)):
        j = np.searchsorted(t, t + int(round(dt * 1e9)))
        ok = j < len(t)
        i = np.nonzero(ok)[0]
        cand.append(np.stack([i, j[ok]], axis=1))
    pairs = np.concatenate(cand) if cand else np.zeros((0, 2), np.int64)
    if len(pairs) == 0:
        return pairs.astype(np.int64)
    gap = (t[pairs[:, 1]] - t[pairs[:, 0]]) * 1e-9
    pairs = pairs[gap <= params.max_dt_s + 1e-9]

    def angle(R: Array) -> Array:
        return np.linalg.norm(so3_log(np.swapaxes(R[pairs[:, 0]], -1, -2) @ R[pairs[:, 1]]), axis=-1)

    thr = np.radians(params.min_rotation_deg)
    keep = (angle(rig.R) > thr) & (angle(cluster.R) > thr)
    pairs = pairs[keep]
    if len(pairs) > params.max_pairs:
        pairs = pairs[np.linspace(0, len(pairs) - 1, params.max_pairs).astype(int)]
    return pairs.astype(np.int64)


def _relative(tr: PoseTrajectory, pairs: NDArray[np.int64]) -> tuple[Array, Array]:
    Ri, ti = invert_poses(tr.R[pairs[:, 0]], tr.t[pairs[:, 0]])
    return compose_poses(Ri, ti, tr.R[pairs[:, 1]], tr.t[pairs[:, 1]])


def _kabsch(alpha: Array, beta: Array) -> Array:
    """Rotation R minimising ``Σ‖α − R β‖²``."""
    H = alpha.T @ beta
    U, _, Vt = np.linalg.svd(H)
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))])
    return U @ D @ Vt


def _residuals(RA: Array, tA: Array, RB: Array, tB: Array, Y: Rigid3) -> tuple[Array, Array]:
    """(rotation vectors (K, 3) rad, translations (K, 3) m) of ``(A Y)⁻¹ (Y B)``."""
    R1, t1 = compose_poses(RA, tA, Y.R, Y.t)
    R2, t2 = compose_poses(Y.R, Y.t, RB, tB)
    Ri, ti = invert_poses(R1, t1)
    RE, tE = compose_poses(Ri, ti, R2, t2)
    return so3_log(RE), tE


def solve_ax_xb(RA: Array, tA: Array, RB: Array, tB: Array,
                refine: bool = True) -> Rigid3:
    """Solve ``A_k Y = Y B_k`` for Y.

    Args:
        RA, tA: (K, 3, 3), (K, 3) relative motions of the first body (the rig), metres.
        RB, tB: (K, 3, 3), (K, 3) relative motions of the second body (the cluster).
        refine: run the Gauss–Newton refinement after the closed form.

    Returns:
        ``Y`` (here ``rig_from_cluster``).
    """
    alpha, beta = so3_log(RA), so3_log(RB)
    R = _kabsch(alpha, beta)
    M = (RA - np.eye(3)).reshape(-1, 3)
    rhs = (np.einsum("ij,kj->ki", R, tB) - tA).reshape(-1)
    t = np.linalg.lstsq(M, rhs, rcond=None)[0]
    Y = Rigid3(R, t)
    if not refine:
        return Y
    rv, tv = _residuals(RA, tA, RB, tB, Y)
    s_rot = max(float(np.sqrt(np.mean(rv**2))), 1e-6)
    s_tr = max(float(np.sqrt(np.mean(tv**2))), 1e-5)

    def fun(x: Array) -> Array:
        Yx = Rigid3(so3_exp(x[:3]) @ R, t + x[3:])
        a, b = _residuals(RA, tA, RB, tB, Yx)
        return np.concatenate([(a / s_rot).reshape(-1), (b / s_tr).reshape(-1)])

    sol = least_squares(fun, np.zeros(6), method="lm", xtol=1e-14, ftol=1e-14, gtol=1e-14)
    return Rigid3(so3_exp(sol.x[:3]) @ R, t + sol.x[3:])


def handeye(rig: PoseTrajectory, cluster: PoseTrajectory,
            params: HandEyeParams = HandEyeParams()) -> HandEyeResult:
    """Solve ``cluster_from_rig`` from a calibration capture.

    Args:
        rig: ``world_from_rig`` (the labels' head trajectory).
        cluster: ``mocap_from_cluster`` (the reference, any rate; interpolated to the rig's
            timestamps, never extrapolated).
        params: pair selection and solver settings.

    Returns:
        The transform and its residuals.

    Raises:
        QualityError: too few pairs with enough rotation, or rotation axes too alike.
    """
    cl, valid = interpolate_poses(cluster, rig.timestamps_ns,
                                  int(round(params.max_reference_gap_s * 1e9)))
    rig = rig.subset(valid)
    if len(rig) < 2:
        raise QualityError("hand-eye: the trajectories overlap in fewer than two frames")
    pairs = select_pairs(rig, cl, params)
    if len(pairs) < params.min_pairs:
        raise QualityError(f"hand-eye: {len(pairs)} motion pairs with more than "
                           f"{params.min_rotation_deg}° rotation {params.min_dt_s}-"
                           f"{params.max_dt_s} s apart; need {params.min_pairs} — the capture "
                           "must rotate the head about several axes")
    RA, tA = _relative(rig, pairs)
    RB, tB = _relative(cl, pairs)
    axes = so3_log(RB)
    axes /= np.linalg.norm(axes, axis=1, keepdims=True)
    sv = np.linalg.svd(axes, compute_uv=False)
    spread = np.degrees(np.arcsin(min(1.0, sv[1] / np.sqrt(len(axes)))))
    if spread < params.min_axis_spread_deg:
        raise QualityError(f"hand-eye: rotation axes spread {spread:.1f}° (need "
                           f"{params.min_axis_spread_deg}°); rotate about more than one axis")
    Y = solve_ax_xb(RA, tA, RB, tB)
    rv, tv = _residuals(RA, tA, RB, tB, Y)
    rot = float(np.degrees(np.sqrt(np.mean(np.sum(rv**2, axis=1)))))
    tr = float(np.sqrt(np.mean(np.sum(tv**2, axis=1))) * 1e3)
    return HandEyeResult(Y.inverse(), int(len(pairs)), rot, tr)


def handeye_from_folders(labels_dir: Path, reference_dir: Path) -> HandEyeResult:
    """``megovista handeye``: ``LABELS/head_trajectory.tum`` and ``REFERENCE/head_cluster.tum``.

    Raises:
        InputError: a file missing or malformed.
        QualityError: the capture does not determine the transform.
    """
    est_path = Path(labels_dir) / "head_trajectory.tum"
    ref_path = Path(reference_dir) / "head_cluster.tum"
    for p in (est_path, ref_path):
        if not p.is_file():
            raise InputError(f"hand-eye needs {p}", topic=str(p), rule="file exists")
    return handeye(read_tum(est_path), read_tum(ref_path))
