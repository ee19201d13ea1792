"""A banded preconditioner for L-BFGS on the sequence objective.

The temporal terms make the objective badly conditioned: their curvature (≈ 1/(dt²σ)² per
second difference) is orders of magnitude above the data terms', and the slow modes — a
hand's depth drifting smoothly, say — are exactly the ones the data constrain weakly. L-BFGS
then needs hundreds of iterations. Here the variables are changed to ``x = x0 + L⁻ᵀ z`` with
``L Lᵀ = P`` ≈ the Gauss–Newton Hessian: per variable kind (root orientation, finger pose,
translation) a banded matrix over the free slots with the *exact* curvature of the quadratic
temporal terms and a per-slot estimate of the data terms' curvature (from the keypoint
weights, box size, range and the camera's focal length). ``P`` is factored once per chunk
(LAPACK ``pbtrf``) and applied by banded triangular solves (``tbtrs``) in an autograd
function, so each L-BFGS iteration costs two solves of (N, 51) numbers on top of the objective.
"""

from __future__ import annotations

import numpy as np
import torch
from scipy.linalg import cholesky_banded
from scipy.linalg.lapack import dtbtrs
from torch import Tensor

from megovista_core.mano.optimise.config import OptimiseConfig
from megovista_core.mano.optimise.objective import ChunkProblem

# Variable kinds: (columns, name).
KINDS = ((slice(0, 3), "orient"), (slice(3, 48), "pose"), (slice(48, 51), "transl"))
TYPICAL_JOINT_DISTANCE_M = 0.08   # lever arm of the root rotation on the keypoints
TYPICAL_BONE_M = 0.03             # lever arm of a finger joint on its keypoints


class BandedPreconditioner:
    """``L⁻ᵀ`` for the three variable kinds over the free slots.

    Args:
        problem: the chunk (its ``x0`` gives the ranges).
        config: weights and scales.
        cost_scale: the objective is multiplied by this (the solver normalises it).
    """

    def __init__(self, problem: ChunkProblem, config: OptimiseConfig, cost_scale: float = 1.0) -> None:
        w, sc = config.weights, config.scales
        p = problem
        free = p.free.cpu().numpy()
        n = int(free.sum())
        self.n = n
        pos = np.full(len(free), -1)
        pos[free] = np.arange(n)
        dt = p.dt
        x0 = p.x0.detach().cpu().numpy().astype(np.float64)
        R = p.cam_R.cpu().numpy().astype(np.float64)
        t = p.cam_t.cpu().numpy().astype(np.float64)
        wrist = x0[:, 48:51]  # J0 is within millimetres of the origin for MANO-like layers
        rng = np.linalg.norm(np.einsum("nij,nj->ni", R, wrist) + t, axis=1)
        rng = np.clip(rng, 0.1, 5.0)
        fx = float(p.cam_params[0])
        kw = p.kp_weight.cpu().numpy().astype(np.float64).sum(1)
        box = p.box_scale.cpu().numpy().astype(np.float64)
        pix = fx / (rng * box * sc.reproj)  # normalised residual per metre at the hand
        reproj = w.reproj * kw * pix ** 2
        depth = w.sdepth * p.range_weight.cpu().numpy().astype(np.float64) / sc.sdepth_m ** 2
        pose = w.pose * p.pose_weight.cpu().numpy().astype(np.float64) / sc.pose_rad ** 2
        data = {"orient": reproj * TYPICAL_JOINT_DISTANCE_M ** 2,
                "pose": pose + reproj * TYPICAL_BONE_M ** 2 / 3.0,
                "transl": reproj + depth}
        pair_w = {"orient": w.wrootang / (dt * sc.wrootang_rad_s) ** 2,
                  "pose": w.fingervel / (dt * sc.fingervel_rad_s) ** 2,
                  "transl": w.wrootvel / (dt * sc.wrootvel_m_s) ** 2}
        trip_w = {"orient": w.smooth / (dt * dt * sc.smooth_angacc_rad_s2) ** 2,
                  "pose": 0.0,
                  "transl": w.smooth / (dt * dt * sc.smooth_acc_m_s2) ** 2}
        pairs = pos[p.pairs.cpu().numpy()] if p.pairs.shape[0] else np.zeros((0, 2), int)
        trips = pos[p.triplets.cpu().numpy()] if p.triplets.shape[0] else np.zeros((0, 3), int)
        self.factors: dict[str, np.ndarray] = {}
        for _, kind in KINDS:
            ab = np.zeros((3, n))  # lower banded: ab[i - j, j]
            d = data[kind][free]
            ab[0] += d + 1e-9 * max(float(d.max()) if n else 1.0, 1.0)
            _add_stencil(ab, pairs, np.array([-1.0, 1.0]), pair_w[kind])
            _add_stencil(ab, trips, np.array([1.0, -2.0, 1.0]), trip_w[kind])
            ab *= 2.0 * cost_scale  # the Hessian of Σ r² is 2 JᵀJ
            floor = 1e-12 * max(float(ab[0].max()) if n else 1.0, 1e-300)
            ab[0] = np.maximum(ab[0], floor)
            self.factors[kind] = cholesky_banded(ab, lower=True) if n else ab

    def apply_transpose_inverse(self, z: np.ndarray) -> np.ndarray:
        """``L⁻ᵀ z`` for z (n, 51)."""
        return self._solve(z, b"T")

    def apply_inverse(self, g: np.ndarray) -> np.ndarray:
        """``L⁻¹ g`` for g (n, 51) (the adjoint of :meth:`apply_transpose_inverse`)."""
        return self._solve(g, b"N")

    def _solve(self, b: np.ndarray, trans: bytes) -> np.ndarray:
        out = np.empty_like(b)
        if self.n == 0:
            return out
        for cols, kind in KINDS:
            x, info = dtbtrs(self.factors[kind], np.ascontiguousarray(b[:, cols]), uplo=b"L",
                             trans=trans)
            if info != 0:
                raise np.linalg.LinAlgError(f"banded triangular solve failed ({info})")
            out[:, cols] = x
        return out

    def as_function(self):
        """A differentiable ``z -> L⁻ᵀ z`` on (n, 51) tensors."""
        pre = self

        class _Apply(torch.autograd.Function):
            @staticmethod
            def forward(ctx, z: Tensor) -> Tensor:
                y = pre.apply_transpose_inverse(z.detach().cpu().numpy().astype(np.float64))
                return torch.as_tensor(y, dtype=z.dtype)

            @staticmethod
            def backward(ctx, g: Tensor) -> Tensor:
                gz = pre.apply_inverse(g.detach().cpu().numpy().astype(np.float64))
                return torch.as_tensor(gz, dtype=g.dtype)

        return _Apply.apply


def _add_stencil(ab: np.ndarray, windows: np.ndarray, coef: np.ndarray, weight: float) -> None:
    """Add ``weight · c cᵀ`` of every window (rows of free positions, −1 = fixed) to the
    lower banded matrix ``ab``."""
    if weight <= 0 or len(windows) == 0:
        return
    k = len(coef)
    for a in range(k):
        ia = windows[:, a]
        for b in range(a + 1):
            ib = windows[:, b]
            ok = (ia >= 0) & (ib >= 0)
            # Window slots are in frame order: ia >= ib, band offset ia - ib (0..2).
            np.add.at(ab, (ia[ok] - ib[ok], ib[ok]), weight * coef[a] * coef[b])
