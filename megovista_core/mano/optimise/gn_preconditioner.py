"""A Gauss–Newton preconditioner for L-BFGS on the sequence objective.

L-BFGS converges in few iterations only in variables where the Hessian is close to the
identity. The per-kind preconditioner of :mod:`~megovista_core.mano.optimise.preconditioner`
gets the temporal terms right but guesses the data terms' curvature from typical lever arms,
and it cannot see how a slot's variables interact (the root orientation, the finger pose and
the translation all move the same keypoints; the regressor anchor and the keypoints pull the
same joint): on real front-end inputs L-BFGS then needs hundreds of iterations. Here

    ``x = x0 + L⁻ᵀ z``,  ``L Lᵀ = P`` ≈ the Gauss–Newton Hessian ``2 JᵀJ`` at ``x0``,

with

* the **exact** 51×51 block of every slot from its per-slot terms (reprojection, depth, pose
  anchor, ROM and bend barriers): their rows depend on one slot only, so forward-mode
  differentiation along each of the 51 variables of *all* slots at once gives every block
  (:func:`slot_jacobians`, 51 Jacobian-vector products, independent of the number of frames);
* the temporal terms as stencils along each hand's track, per variable: exact for the finger
  velocity and the wrist's (whose joint is the translation plus a constant), with the Huber
  terms' IRLS weight at ``x0``, and first-order for the root's rotation steps;
* optionally ``betas``: their per-hand 10×10 block and their coupling with every slot (an
  *arrow*), folded in by a Schur complement so the whole change of variables stays one
  Cholesky factor.

``P`` is block-banded (bandwidth two slots); it is stored in LAPACK's banded form in slot-major
order and factored once (``pbtrf``); each L-BFGS evaluation applies two banded triangular solves
(``tbtrs``) through an autograd function.
"""

from __future__ import annotations

import numpy as np
import torch
from scipy.linalg import cholesky_banded
from scipy.linalg.lapack import dtbtrs
from torch import Tensor

from megovista_core.geometry.so3_torch import relative_rotvec
from megovista_core.mano.optimise.objective import NUM_VARS, SequenceObjective
from megovista_core.mano.optimise.torch_geometry import safe_norm

NUM_BETAS = 10
ORIENT, POSE, TRANSL = slice(0, 3), slice(3, 48), slice(48, 51)


def slot_jacobians(objective: SequenceObjective, x: Tensor, betas: Tensor, with_betas: bool = False,
                   group: int = 17) -> tuple[Tensor, Tensor | None]:
    """Jacobian blocks of the per-slot rows (:meth:`SequenceObjective.slot_residuals`).

    Args:
        objective: the chunk's objective.
        x: (N, 51) where to differentiate. betas: (2, 10).
        with_betas: also differentiate with respect to each slot's hand's ``betas``.
        group: tangents pushed forward together (memory against speed).

    Returns:
        (J_x (N, m, 51), J_b (N, m, 10) or None): ``J_x[n]`` is the derivative of slot n's
        rows with respect to its own variables, ``J_b[n]`` with respect to its hand's betas.
    """
    x, betas = x.detach(), betas.detach()

    def f(xx: Tensor, bb: Tensor) -> Tensor:
        return objective.slot_residuals(xx, bb)

    def push(tx: Tensor, tb: Tensor) -> Tensor:
        return torch.func.jvp(f, (x, betas), (tx, tb))[1]

    N = x.shape[0]
    with torch.no_grad():
        m = int(f(x, betas).shape[1]) if N else 0
    if N == 0 or m == 0:
        return x.new_zeros((N, m, NUM_VARS)), (x.new_zeros((N, m, NUM_BETAS)) if with_betas else None)
    eye = torch.eye(NUM_VARS, dtype=x.dtype)
    cols = []
    for k0 in range(0, NUM_VARS, group):
        k1 = min(k0 + group, NUM_VARS)
        tx = eye[k0:k1, None, :].expand(k1 - k0, N, NUM_VARS).contiguous()
        tb = betas.new_zeros((k1 - k0,) + tuple(betas.shape))
        cols.append(torch.func.vmap(push)(tx, tb))  # (G, N, m)
    Jx = torch.cat(cols, 0).permute(1, 2, 0).contiguous()
    Jb = None
    if with_betas:
        eb = torch.eye(NUM_BETAS, dtype=x.dtype)
        tb = eb[:, None, :].expand(NUM_BETAS, betas.shape[0], NUM_BETAS).contiguous()
        tx = x.new_zeros((NUM_BETAS, N, NUM_VARS))
        Jb = torch.func.vmap(push)(tx, tb).permute(1, 2, 0).contiguous()
    return Jx, Jb


def _huber_weight(norm: np.ndarray, delta: float) -> np.ndarray:
    """IRLS weight of a Huber residual of size ``norm`` (1 inside the threshold)."""
    return np.minimum(1.0, delta / np.maximum(norm, 1e-300))


def _temporal_weights(objective: SequenceObjective, x: Tensor
                      ) -> tuple[np.ndarray, np.ndarray, np.ndarray, float]:
    """Curvatures of the temporal terms (``JᵀJ`` per unit stencil), at ``x`` (float64).

    Returns:
        (pair (P, 51) per variable — finger velocity, and the wrist's velocity with its Huber
        weight; pair_orient (P,) the root's angular velocity with its Huber weight;
        triplet (51,) the wrist's acceleration; triplet_orient, the root's angular
        acceleration). The angular-velocity barrier is 0 inside its bounds and left out.
    """
    p, w, sc = objective.p, objective.cfg.weights, objective.cfg.scales
    dt = p.dt
    P = p.pairs.shape[0]
    pair = np.zeros((P, NUM_VARS))
    pair_orient = np.zeros(P)
    if P:
        a, b = p.pairs[:, 0].cpu(), p.pairs[:, 1].cpu()
        v = (safe_norm(x[b, TRANSL] - x[a, TRANSL]) / (dt * sc.wrootvel_m_s)).numpy()
        om = (safe_norm(relative_rotvec(x[a, ORIENT], x[b, ORIENT])) / (dt * sc.wrootang_rad_s)).numpy()
        pair_orient = w.wrootang / (dt * sc.wrootang_rad_s) ** 2 * _huber_weight(om, sc.wrootang_huber)
        pair[:, POSE] = w.fingervel / (dt * sc.fingervel_rad_s) ** 2
        pair[:, TRANSL] = (w.wrootvel / (dt * sc.wrootvel_m_s) ** 2
                           * _huber_weight(v, sc.wrootvel_huber))[:, None]
    triplet = np.zeros(NUM_VARS)
    triplet[TRANSL] = w.smooth / (dt * dt * sc.smooth_acc_m_s2) ** 2
    return pair, pair_orient, triplet, w.smooth / (dt * dt * sc.smooth_angacc_rad_s2) ** 2


class GaussNewtonPreconditioner:
    """``L⁻ᵀ`` of a block-banded (optionally arrow-bordered) Gauss–Newton approximation.

    Args:
        objective: the chunk's objective (its problem's ``free`` slots are the variables).
        x: (N, 51) linearisation point (normally the problem's ``x0``).
        betas: (2, 10) shape at the linearisation point.
        cost_scale: the solver minimises ``cost_scale · cost``.
        with_betas: ``betas`` are variables too (20 more, after the slots').
        damping: relative diagonal damping (keeps ``P`` positive definite where a direction
            is unobserved).
        jacobian_dtype: dtype of the forward-mode Jacobian (float32 halves its cost; a
            preconditioner needs no more than its 7 digits); the products are float64.
    """

    def __init__(self, objective: SequenceObjective, x: Tensor, betas: Tensor,
                 cost_scale: float = 1.0, with_betas: bool = False, damping: float = 1e-6,
                 jacobian_dtype: torch.dtype | None = None) -> None:
        p = objective.p
        V = NUM_VARS
        free = p.free.cpu().numpy().astype(bool)
        n = int(free.sum())
        self.n = n
        self.with_betas = with_betas
        self.num_betas = int(betas.numel()) if with_betas else 0
        pos = np.full(len(free), -1)
        pos[free] = np.arange(n)
        jd = jacobian_dtype or x.dtype
        Jx, Jb = slot_jacobians(objective.to_dtype(jd), x.to(jd), betas.to(jd), with_betas)
        Jx = Jx.to(torch.float64)
        Jb = Jb.to(torch.float64) if Jb is not None else None
        Jf = Jx[torch.as_tensor(free)]
        H = torch.einsum("nmi,nmj->nij", Jf, Jf).cpu().numpy().astype(np.float64)  # (n, V, V)

        # Temporal stencils over the free positions (slot-major, -1 = a fixed slot).
        pairs = pos[p.pairs.cpu().numpy()] if p.pairs.shape[0] else np.zeros((0, 2), int)
        trips = pos[p.triplets.cpu().numpy()] if p.triplets.shape[0] else np.zeros((0, 3), int)
        xd = x.detach().cpu().to(torch.float64)
        pair_w, pair_orient, trip_w, trip_orient = _temporal_weights(objective, xd)
        band = 2 if len(trips) else (1 if len(pairs) else 0)
        ab = np.zeros((max(V, V * band + 3), n * V))  # lower banded: ab[i - j, j] = P[i, j]
        # The slots' own blocks: element (a, b), a >= b, of block i at ab[a - b, V i + b].
        ia, ib = np.tril_indices(V)
        if n:
            ab[(ia - ib)[None, :], V * np.arange(n)[:, None] + ib[None, :]] = H[:, ia, ib]
        # Finger pose and translation: scalar stencils per variable.
        _add_stencils(ab, pairs, np.array([-1.0, 1.0]), pair_w)
        _add_stencils(ab, trips, np.array([1.0, -2.0, 1.0]), np.broadcast_to(trip_w, (len(trips), V)))
        # Root orientation: the stencils act on body-frame steps, ξ = J_r(ω) dω.
        Jr = right_jacobian(xd[torch.as_tensor(free), ORIENT].numpy()) if n else np.zeros((0, 3, 3))
        _add_rotation_stencils(ab, pairs, np.array([-1.0, 1.0]), pair_orient, Jr)
        _add_rotation_stencils(ab, trips, np.array([1.0, -2.0, 1.0]),
                               np.full(len(trips), trip_orient), Jr)
        diag = ab[0].copy()
        ab[0] += damping * diag + 1e-12 * max(float(diag.max()) if n else 1.0, 1e-12)
        ab *= 2.0 * cost_scale  # the Hessian of Σ r² is 2 JᵀJ
        self.factor = cholesky_banded(ab, lower=True) if n else ab
        self.W = np.zeros((n * V, self.num_betas))
        self.LS = np.zeros((self.num_betas, self.num_betas))
        if with_betas:
            self._border(objective, Jf, Jb, free, betas, cost_scale, damping)

    def _border(self, objective: SequenceObjective, Jf: Tensor, Jb: Tensor, free: np.ndarray,
                betas: Tensor, cost_scale: float, damping: float) -> None:
        """Fold the ``betas`` rows and columns in: ``W = L_A⁻¹ B``, ``L_S = chol(C − WᵀW)``."""
        p, w, sc = objective.p, objective.cfg.weights, objective.cfg.scales
        V, K = NUM_VARS, NUM_BETAS
        H_s = betas.shape[0]
        side = p.side.cpu().numpy()
        Jbf = Jb[torch.as_tensor(free)]
        cross = torch.einsum("nmi,nmk->nik", Jf, Jbf).cpu().numpy()  # (n, V, K)
        B = np.zeros((self.n, V, H_s * K))
        C = np.zeros((H_s * K, H_s * K))
        Jb_np = Jb.cpu().numpy()
        for s in range(H_s):
            on = side[free] == s
            B[on, :, s * K:(s + 1) * K] = cross[on]
            Js = Jb_np[side == s]
            C[s * K:(s + 1) * K, s * K:(s + 1) * K] = (np.einsum("nmi,nmj->ij", Js, Js)
                                                        + w.shape / sc.shape ** 2 * np.eye(K))
        C[np.diag_indices_from(C)] *= 1.0 + damping
        B *= 2.0 * cost_scale
        C *= 2.0 * cost_scale
        Bf = B.reshape(self.n * V, H_s * K)
        self.W = self._tri(Bf, b"N") if self.n else Bf
        S = C - self.W.T @ self.W
        S = 0.5 * (S + S.T)
        self.LS = np.linalg.cholesky(S)

    def _tri(self, b: np.ndarray, trans: bytes) -> np.ndarray:
        """``L_A⁻¹ b`` (``N``) or ``L_A⁻ᵀ b`` (``T``) for b (nV,) or (nV, k)."""
        out, info = dtbtrs(self.factor, np.ascontiguousarray(b), uplo=b"L", trans=trans)
        if info != 0:
            raise np.linalg.LinAlgError(f"banded triangular solve failed ({info})")
        return out

    def apply_transpose_inverse(self, z: np.ndarray, zb: np.ndarray | None = None
                                ) -> tuple[np.ndarray, np.ndarray]:
        """``L⁻ᵀ (z, zb)`` for z (n, 51) and zb (num_betas,): the step in ``x`` and ``betas``."""
        yb = np.zeros(self.num_betas)
        rhs = z.reshape(-1).astype(np.float64)
        if self.num_betas:
            yb = np.linalg.solve(self.LS.T, np.asarray(zb, dtype=np.float64).reshape(-1))
            rhs = rhs - self.W @ yb
        yx = self._tri(rhs, b"T") if self.n else rhs
        return yx.reshape(self.n, NUM_VARS), yb

    def apply_inverse(self, g: np.ndarray, gb: np.ndarray | None = None
                      ) -> tuple[np.ndarray, np.ndarray]:
        """``L⁻¹ (g, gb)``: the adjoint of :meth:`apply_transpose_inverse`."""
        ux = self._tri(g.reshape(-1).astype(np.float64), b"N") if self.n else g.reshape(-1)
        ub = np.zeros(self.num_betas)
        if self.num_betas:
            ub = np.linalg.solve(self.LS, np.asarray(gb, dtype=np.float64).reshape(-1) - self.W.T @ ux)
        return ux.reshape(self.n, NUM_VARS), ub

    def as_function(self):
        """A differentiable ``(z (n, 51), zb (num_betas,)) -> (dx (n, 51), dbetas (num_betas,))``."""
        pre = self

        class _Apply(torch.autograd.Function):
            @staticmethod
            def forward(ctx, z: Tensor, zb: Tensor) -> tuple[Tensor, Tensor]:
                yx, yb = pre.apply_transpose_inverse(z.detach().cpu().numpy(), zb.detach().cpu().numpy())
                return torch.as_tensor(yx, dtype=z.dtype), torch.as_tensor(yb, dtype=z.dtype)

            @staticmethod
            def backward(ctx, gx: Tensor, gb: Tensor) -> tuple[Tensor, Tensor]:
                ux, ub = pre.apply_inverse(gx.detach().cpu().numpy(), gb.detach().cpu().numpy())
                return torch.as_tensor(ux, dtype=gx.dtype), torch.as_tensor(ub, dtype=gx.dtype)

        return _Apply.apply


def right_jacobian(omega: np.ndarray) -> np.ndarray:
    """(n, 3, 3) right Jacobians of the exponential map: ``exp(ω + δ) ≈ exp(ω) exp(J_r(ω) δ)``.

    Args:
        omega: (n, 3) axis-angle, radians.
    """
    th2 = np.sum(omega * omega, axis=1)
    th = np.sqrt(th2)
    small = th < 1e-6
    ths = np.where(small, 1.0, th)
    a = np.where(small, 0.5 - th2 / 24.0, (1.0 - np.cos(ths)) / ths ** 2)
    b = np.where(small, 1.0 / 6.0 - th2 / 120.0, (ths - np.sin(ths)) / ths ** 3)
    K = np.zeros((len(omega), 3, 3))
    K[:, 0, 1], K[:, 0, 2], K[:, 1, 2] = -omega[:, 2], omega[:, 1], -omega[:, 0]
    K[:, 1, 0], K[:, 2, 0], K[:, 2, 1] = omega[:, 2], -omega[:, 1], omega[:, 0]
    return np.eye(3)[None] - a[:, None, None] * K + b[:, None, None] * (K @ K)


def _add_rotation_stencils(ab: np.ndarray, windows: np.ndarray, coef: np.ndarray,
                           weight: np.ndarray, Jr: np.ndarray) -> None:
    """Add ``weight[r] c_a c_b J_r(ω_a)ᵀ J_r(ω_b)`` of every window r to the root-orientation
    3×3 blocks (variables 0..2 of each slot) of the slot-major lower banded matrix ``ab``."""
    if len(windows) == 0:
        return
    V = NUM_VARS
    p_, q_ = np.meshgrid(np.arange(3), np.arange(3), indexing="ij")
    for a in range(len(coef)):
        for b in range(a + 1):
            ia, ib = windows[:, a], windows[:, b]
            ok = (ia >= 0) & (ib >= 0) & (weight > 0)
            if not ok.any():
                continue
            ia, ib = ia[ok], ib[ok]
            blk = (weight[ok] * coef[a] * coef[b])[:, None, None] * np.einsum(
                "rki,rkj->rij", Jr[ia], Jr[ib])  # rows: variable of slot ia, cols: of slot ib
            off = V * (ia - ib)
            keep = (off[:, None, None] + p_[None] - q_[None]) >= 0  # lower triangle only
            rows = np.broadcast_to(off[:, None, None] + p_[None] - q_[None], blk.shape)
            cols = np.broadcast_to(V * ib[:, None, None] + q_[None], blk.shape)
            np.add.at(ab, (rows[keep], cols[keep]), blk[keep])


def _add_stencils(ab: np.ndarray, windows: np.ndarray, coef: np.ndarray, weight: np.ndarray) -> None:
    """Add ``weight[r, k] · c cᵀ`` of every window r to variable k's entries of the slot-major
    lower banded matrix ``ab`` (window rows: free positions in frame order, −1 = fixed)."""
    if len(windows) == 0:
        return
    V = NUM_VARS
    k = np.arange(V)
    for a in range(len(coef)):
        for b in range(a + 1):
            ia, ib = windows[:, a], windows[:, b]
            ok = (ia >= 0) & (ib >= 0)
            if not ok.any():
                continue
            rows = np.broadcast_to((V * (ia[ok] - ib[ok]))[:, None], (int(ok.sum()), V))
            cols = V * ib[ok][:, None] + k[None, :]
            np.add.at(ab, (rows, cols), weight[ok] * coef[a] * coef[b])
