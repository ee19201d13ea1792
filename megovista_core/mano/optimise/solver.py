"""Solvers of one chunk's objective: torch L-BFGS, and Levenberg–Marquardt on the sparse
(block-banded) structure.

Both start from the problem's ``x0`` (the warm start), move only the free slots, stop within
``max_iterations`` and return a :class:`SolveRecord` with the final cost of every term.

* **L-BFGS** (``torch.optim.LBFGS``, strong-Wolfe line search) on the sum of squares, in
  variables preconditioned by the Gauss–Newton Hessian at the start — exact per-slot blocks,
  temporal stencils, the ``betas`` border when they are free
  (:mod:`~megovista_core.mano.optimise.gn_preconditioner`) — or by the per-kind banded
  approximation (:mod:`~megovista_core.mano.optimise.preconditioner`), or merely scaled to
  comparable units.
* **Gauss–Newton / LM**: every residual row depends on at most three consecutive slots of one
  hand, so the Jacobian is computed by forward-mode differentiation with three *colours*
  (frame mod 3) × 51 variables — 153 Jacobian-vector products, independent of the number of
  frames — and ``JᵀJ`` is block-banded (block bandwidth 2, 51×51 blocks); it is solved by a
  banded Cholesky (LAPACK ``pbtrf`` via :func:`scipy.linalg.solveh_banded`). ``betas`` stay
  fixed (estimate them in a shape pass first).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np
import torch
from scipy.linalg import LinAlgError, solveh_banded
from torch import Tensor

from megovista_core.mano.optimise.config import SolverConfig
from megovista_core.mano.optimise.gn_preconditioner import GaussNewtonPreconditioner
from megovista_core.mano.optimise.objective import (
    NUM_VARS,
    Residual,
    SequenceObjective,
)
from megovista_core.mano.optimise.preconditioner import BandedPreconditioner

# Variable scales of the L-BFGS parameterisation: orient, pose (rad), transl (m).
_SCALE = np.concatenate([np.full(3, 0.1), np.full(45, 0.1), np.full(3, 0.05)])


@dataclass
class SolveRecord:
    """How one solve went.

    Attributes:
        method: ``lbfgs`` or ``gn``.
        iterations: solver iterations (L-BFGS iterations, or accepted + rejected LM steps).
        evaluations: objective evaluations (L-BFGS) or linearisations (LM).
        initial_cost, final_cost: the objective before and after.
        term_costs: each term's final cost.
        converged: stopped on a tolerance, not on the iteration bound.
        reason: why it stopped.
        wall_s: seconds.
        num_slots, num_free: slots in the chunk, and those the solver moved.
    """

    method: str
    iterations: int
    evaluations: int
    initial_cost: float
    final_cost: float
    term_costs: dict[str, float] = field(default_factory=dict)
    converged: bool = False
    reason: str = ""
    wall_s: float = 0.0
    num_slots: int = 0
    num_free: int = 0


def solve(objective: SequenceObjective, config: SolverConfig,
          optimise_betas: bool = False) -> tuple[Tensor, Tensor, SolveRecord]:
    """Solve one chunk with the configured method.

    Args:
        objective: the chunk's objective.
        config: solver settings.
        optimise_betas: also move ``betas`` (L-BFGS only; LM keeps them fixed).

    Returns:
        (x (N, 51), betas (2, 10), record).
    """
    if config.method == "gn" and not optimise_betas:
        return solve_gn(objective, config)
    return solve_lbfgs(objective, config, optimise_betas)


def solve_lbfgs(objective: SequenceObjective, config: SolverConfig, optimise_betas: bool = False,
                max_iterations: int | None = None,
                start: tuple[Tensor, Tensor] | None = None) -> tuple[Tensor, Tensor, SolveRecord]:
    """L-BFGS with a strong-Wolfe line search (see the module docstring).

    The cost is divided by its value at the start, so ``tolerance_change`` is relative to it;
    in the preconditioned variables a unit step is about one posterior standard deviation, so
    ``tolerance_grad`` bounds the (normalised) decrease any single direction still offers,
    ``½ g²``. The Gauss–Newton preconditioner is linearised at the start.

    Args:
        objective: the chunk's objective.
        config: solver settings.
        optimise_betas: also move ``betas``.
        max_iterations: overrides ``config.max_iterations``.
        start: (x (N, 51), betas (2, 10)) to start from instead of the problem's ``x0`` and
            ``betas`` (fixed slots keep their ``x0``).
    """
    t0 = time.perf_counter()
    p = objective.p
    free_idx = torch.nonzero(p.free)[:, 0]
    n_free = len(free_idx)
    max_iter = config.max_iterations if max_iterations is None else max_iterations
    max_eval = max(config.max_evaluations, max_iter + 1)
    x_lin, b_lin = p.x0.detach().clone(), p.betas.detach().clone()
    if start is not None:
        x_lin[free_idx] = start[0].detach()[free_idx].to(x_lin.dtype)
        b_lin = start[1].detach().clone().to(b_lin.dtype)
    with torch.no_grad():
        c0 = float(objective.cost(x_lin, b_lin))
    if not (n_free or optimise_betas):
        return x_lin, b_lin, SolveRecord("lbfgs", 0, 0, c0, c0, objective.term_costs(x_lin, b_lin),
                                         True, "nothing_free", time.perf_counter() - t0,
                                         p.num_slots, 0)
    norm = 1.0 / max(c0, 1e-300)
    assemble, params = _parameterisation(objective, config, x_lin, b_lin, free_idx, norm,
                                         optimise_betas)
    opt = torch.optim.LBFGS(params, lr=1.0, max_iter=max_iter, max_eval=max_eval,
                            history_size=config.history_size,
                            tolerance_grad=config.tolerance_grad,
                            tolerance_change=config.tolerance_change,
                            line_search_fn="strong_wolfe")

    def closure() -> Tensor:
        opt.zero_grad()
        c = objective.cost(*assemble()) * norm
        c.backward()
        return c

    opt.step(closure)
    state = opt.state[opt.param_groups[0]["params"][0]]
    n_iter, n_eval = int(state.get("n_iter", 0)), int(state.get("func_evals", 0))
    with torch.no_grad():
        x, betas = (v.detach() for v in assemble())
        c1 = float(objective.cost(x, betas))
    if n_iter >= max_iter:
        reason = "max_iterations"
    elif n_eval >= max_eval:
        reason = "max_evaluations"
    else:
        g = state.get("prev_flat_grad")
        reason = ("tolerance_grad" if g is None or float(g.abs().max()) <= config.tolerance_grad
                  else "tolerance_change")
    rec = SolveRecord("lbfgs", n_iter, n_eval, c0, c1, objective.term_costs(x, betas),
                      reason.startswith("tolerance"), reason, time.perf_counter() - t0,
                      p.num_slots, n_free)
    return x, betas, rec


def _parameterisation(objective: SequenceObjective, config: SolverConfig, x_lin: Tensor,
                      b_lin: Tensor, free_idx: Tensor, norm: float, optimise_betas: bool):
    """The L-BFGS variables and ``assemble() -> (x, betas)`` around ``(x_lin, b_lin)``."""
    dtype = x_lin.dtype
    n_free = len(free_idx)
    z = torch.zeros((n_free, NUM_VARS), dtype=dtype, requires_grad=True)
    if config.precondition and config.preconditioner == "gauss_newton" and n_free:
        pre = GaussNewtonPreconditioner(objective, x_lin, b_lin, norm, with_betas=optimise_betas,
                                        jacobian_dtype=getattr(torch, config.jacobian_dtype))
        step = pre.as_function()
        zb = torch.zeros(pre.num_betas, dtype=dtype, requires_grad=optimise_betas)

        def assemble() -> tuple[Tensor, Tensor]:
            dx, db = step(z, zb)
            x = x_lin.index_put((free_idx,), x_lin[free_idx] + dx)
            return x, (b_lin + db.reshape(b_lin.shape)) if optimise_betas else b_lin

        return assemble, [z, zb] if optimise_betas else [z]
    b = torch.zeros_like(b_lin, requires_grad=True)
    params = [z, b] if optimise_betas else [z]
    if config.precondition and n_free:
        move = BandedPreconditioner(objective.p, objective.cfg, norm).as_function()
    else:
        D = torch.as_tensor(_SCALE, dtype=dtype)
        move = lambda v: v * D  # noqa: E731

    def assemble() -> tuple[Tensor, Tensor]:
        x = x_lin.index_put((free_idx,), x_lin[free_idx] + move(z))
        return x, b_lin + b

    return assemble, params


# ---------------------------------------------------------------------------- Gauss–Newton
def _linearise(objective: SequenceObjective, x: Tensor, free_pos: Tensor, colour: Tensor,
               group: int = 17) -> tuple[list[Residual], list[Tensor]]:
    """Residuals at ``x`` and, per term, the Jacobian blocks of its rows.

    Returns:
        (residuals, blocks): ``blocks[g]`` is (R_g, w_g, m_g, 51): the derivative of every row
        of term g with respect to the variables of each slot of its window (zero for fixed
        slots).
    """
    betas = objective.p.betas

    def f(xx: Tensor) -> list[Tensor]:
        return [r.values for r in objective.residuals(xx, betas, with_shape=False)]

    with torch.no_grad():
        res = objective.residuals(x, betas, with_shape=False)
    free = free_pos >= 0
    blocks = [torch.zeros((r.values.shape[0], r.window.shape[1], r.values.shape[1], NUM_VARS),
                          dtype=x.dtype) for r in res]
    eye = torch.eye(NUM_VARS, dtype=x.dtype)
    for c in range(3):
        sel = (free & (colour == c)).to(x.dtype)  # (N,)
        if not bool(sel.any()):
            continue
        for k0 in range(0, NUM_VARS, group):
            ks = list(range(k0, min(k0 + group, NUM_VARS)))
            tangents = sel[None, :, None] * eye[ks][:, None, :]  # (G, N, 51)

            def jvp_one(t: Tensor) -> list[Tensor]:
                return torch.func.jvp(f, (x,), (t,))[1]

            jv = torch.func.vmap(jvp_one)(tangents)  # list of (G, R_g, m_g)
            for g, r in enumerate(res):
                if r.window.shape[1] == 0:
                    continue
                wc = colour[r.window] == c  # (R, w): the window slot of this colour
                for pos in range(r.window.shape[1]):
                    rows = torch.nonzero(wc[:, pos])[:, 0]
                    if len(rows):
                        blocks[g][rows, pos, :, k0:k0 + len(ks)] = jv[g][:, rows, :].permute(1, 2, 0)
    return res, blocks


def _normal_equations(res: list[Residual], blocks: list[Tensor], free_pos: Tensor,
                      n_free: int) -> tuple[list[np.ndarray], np.ndarray]:
    """Block-banded ``JᵀJ`` and ``Jᵀr``.

    Window slots are in frame order and a hand's free slots are consecutive, so for window
    positions a <= b the free indices differ by d = 0, 1 or 2.

    Returns:
        (H, g): ``H[d]`` (n_free − d, 51, 51) holds the blocks ``(i, i + d)`` of ``JᵀJ``;
        ``g`` (n_free, 51) is ``Jᵀr``.
    """
    dtype = blocks[0].dtype if blocks else torch.float64
    H = [torch.zeros((max(n_free - d, 0), NUM_VARS, NUM_VARS), dtype=dtype) for d in range(3)]
    g = torch.zeros((n_free, NUM_VARS), dtype=dtype)
    for r, B in zip(res, blocks):
        w = r.window.shape[1]
        if w == 0:
            continue
        fp = free_pos[r.window]  # (R, w)
        for a in range(w):
            ok_a = fp[:, a] >= 0
            if not bool(ok_a.any()):
                continue
            Ja = B[:, a]  # (R, m, 51)
            g.index_add_(0, fp[ok_a, a], torch.einsum("rm,rmk->rk", r.values[ok_a], Ja[ok_a]))
            for b in range(a, w):
                ok = torch.nonzero(ok_a & (fp[:, b] >= 0))[:, 0]
                if len(ok) == 0:
                    continue
                ia = fp[ok, a]
                d = fp[ok, b] - ia
                if bool((d < 0).any()) or bool((d > 2).any()):
                    raise AssertionError("a residual window is not three consecutive free slots")
                blk = torch.einsum("rmi,rmj->rij", Ja[ok], B[ok, b])  # J_aᵀ J_b
                for dd in range(3):
                    m = d == dd
                    if bool(m.any()):
                        H[dd].index_add_(0, ia[m], blk[m])
    # The diagonal blocks received J_aᵀJ_a once per row: symmetric already.
    return [h.numpy() for h in H], g.numpy()


def _to_banded(H: list[np.ndarray], damping: np.ndarray) -> np.ndarray:
    """LAPACK lower banded storage ``ab[i − j, j] = A[i, j]`` of the block-banded matrix
    (blocks ``H[d][i]`` = rows of slot i + d, columns of slot i), plus ``damping`` on the
    diagonal."""
    n = H[0].shape[0]
    V = NUM_VARS
    bw = 3 * V  # lower bandwidth 3V − 1: rows 0 .. 3V − 1
    ab = np.zeros((bw, n * V))
    ii, jj = np.meshgrid(np.arange(V), np.arange(V), indexing="ij")  # row, col within block
    for d in range(3):
        if H[d].shape[0] == 0:
            continue
        # Block (i + d, i): element (row a, col b) at global (V (i + d) + a, V i + b),
        # stored as ab[V d + a − b, V i + b] where V d + a − b >= 0.
        blk = H[d] if d == 0 else np.swapaxes(H[d], 1, 2)  # H[d][i] holds J_iᵀ J_{i+d}
        band = V * d + ii - jj
        keep = band >= 0
        rows = band[keep]
        cols = jj[keep]
        vals = blk[:, keep]  # (n - d, K)
        ab[rows[None, :], V * np.arange(H[d].shape[0])[:, None] + cols[None, :]] = vals
    ab[0] += damping
    return ab


def solve_gn(objective: SequenceObjective, config: SolverConfig) -> tuple[Tensor, Tensor, SolveRecord]:
    """Levenberg–Marquardt on the block-banded normal equations (see the module docstring)."""
    t0 = time.perf_counter()
    p = objective.p
    x = p.x0.detach().clone()
    free_idx = torch.nonzero(p.free)[:, 0]
    n_free = len(free_idx)
    free_pos = torch.full((p.num_slots,), -1, dtype=torch.long)
    free_pos[free_idx] = torch.arange(n_free)
    colour = torch.remainder(p.frame, 3)
    with torch.no_grad():
        cost = float(objective.cost(x))
    c0 = cost
    lam = config.lm_lambda
    it = lin = 0
    converged, reason = False, "max_iterations"
    if n_free == 0:
        converged, reason = True, "nothing_free"
    while it < config.max_iterations and n_free:
        res, blocks = _linearise(objective, x, free_pos, colour)
        lin += 1
        H, g = _normal_equations(res, blocks, free_pos, n_free)
        diag = np.einsum("nii->ni", H[0]).reshape(-1)
        gnorm = float(np.abs(g).max())
        if gnorm < config.tolerance_grad:
            converged, reason = True, "tolerance_grad"
            break
        accepted = False
        while it < config.max_iterations:
            it += 1
            ab = _to_banded(H, lam * (diag + 1e-9 * max(float(diag.max()), 1.0)) + 1e-12)
            try:
                step = solveh_banded(ab, -g.reshape(-1), lower=True, check_finite=False)
            except LinAlgError:
                lam *= 10.0
                continue
            dx = torch.zeros_like(x)
            dx[free_idx] = torch.as_tensor(step.reshape(n_free, NUM_VARS), dtype=x.dtype)
            with torch.no_grad():
                new_cost = float(objective.cost(x + dx))
            if np.isfinite(new_cost) and new_cost < cost:
                x = x + dx
                rel = (cost - new_cost) / max(cost, 1e-300)
                cost = new_cost
                lam = max(lam / 3.0, 1e-9)
                accepted = True
                if rel < config.tolerance_change:
                    converged, reason = True, "tolerance_change"
                break
            lam *= 4.0
            if lam > 1e8:
                converged, reason = True, "no_decrease"
                break
        if converged or not accepted:
            break
    rec = SolveRecord("gn", it, lin, c0, cost, objective.term_costs(x), converged, reason,
                      time.perf_counter() - t0, p.num_slots, n_free)
    return x, p.betas.detach(), rec
