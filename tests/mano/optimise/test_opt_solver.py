"""The solvers: the Gauss–Newton linearisation against autograd, the banded assembly against a
dense Jacobian, the preconditioner's algebra, agreement of L-BFGS and LM, bounded iterations."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from megovista_core.mano.optimise import OptimiseConfig, SolverConfig
from megovista_core.mano.optimise import solver as S
from megovista_core.mano.optimise.objective import NUM_VARS
from megovista_core.mano.optimise.preconditioner import BandedPreconditioner
from megovista_core.mano.optimise.sequence import build_problem

pytestmark = pytest.mark.slow  # solver convergence runs


@pytest.fixture(scope="module")
def tiny(small_problem, layers):
    """Frames 10–15 of the small problem: a few slots per hand, every term active."""
    p = small_problem
    return build_problem(p.observations, p.init, p.world_from_rig, p.calibration, layers,
                         OptimiseConfig(), frames=(10, 16))


def _free_pos(prob):
    idx = torch.nonzero(prob.free)[:, 0]
    pos = torch.full((prob.num_slots,), -1, dtype=torch.long)
    pos[idx] = torch.arange(len(idx))
    return idx, pos


def test_linearisation_matches_autograd_and_the_dense_jacobian(tiny) -> None:
    obj, prob = tiny
    x = prob.x0.clone()
    idx, pos = _free_pos(prob)
    res, blocks = S._linearise(obj, x, pos, torch.remainder(prob.frame, 3))
    H, g = S._normal_equations(res, blocks, pos, len(idx))
    # g = Jᵀr = ½ ∇ Σr² (the shape prior is a function of betas only).
    xx = x.clone().requires_grad_()
    sum((r.values ** 2).sum() for r in obj.residuals(xx, with_shape=False)).backward()
    assert np.allclose(g, 0.5 * xx.grad.numpy(), rtol=1e-8, atol=1e-8 * np.abs(g).max())
    # The banded JᵀJ equals the dense one.
    def rvec(v: torch.Tensor) -> torch.Tensor:
        return torch.cat([r.values.reshape(-1) for r in obj.residuals(v.reshape(-1, NUM_VARS), with_shape=False)])
    Jd = torch.autograd.functional.jacobian(rvec, x.reshape(-1), vectorize=True,
                                            strategy="forward-mode").numpy()
    dense = Jd.T @ Jd
    n = len(idx)
    banded = np.zeros_like(dense)
    V = NUM_VARS
    for d in range(3):
        for i in range(n - d):
            banded[V * i:V * i + V, V * (i + d):V * (i + d) + V] = H[d][i]
            banded[V * (i + d):V * (i + d) + V, V * i:V * i + V] = H[d][i].T
    scale = np.abs(dense).max()
    assert np.abs(banded - dense).max() < 1e-9 * scale
    # And its LAPACK banded storage holds the same matrix.
    ab = S._to_banded(H, np.zeros(n * V))
    full = np.zeros_like(dense)
    for k in range(ab.shape[0]):
        j = np.arange(n * V - k)
        full[j + k, j] = ab[k, j]
    full = full + np.tril(full, -1).T
    assert np.abs(full - dense).max() < 1e-9 * scale


def test_preconditioner_is_a_cholesky_pair(tiny) -> None:
    _, prob = tiny
    pre = BandedPreconditioner(prob, OptimiseConfig(), cost_scale=1e-3)
    rng = np.random.default_rng(3)
    n = pre.n
    z, g = rng.normal(size=(n, NUM_VARS)), rng.normal(size=(n, NUM_VARS))
    # <L⁻ᵀ z, g> = <z, L⁻¹ g>: the backward pass is the adjoint of the forward.
    assert np.isclose(np.sum(pre.apply_transpose_inverse(z) * g), np.sum(z * pre.apply_inverse(g)))
    # L⁻ᵀ L⁻¹ = P⁻¹ for each kind: check P (L⁻ᵀ L⁻¹ e) = e on the transl block.
    Lf = pre.factors["transl"]
    L = np.zeros((n, n))
    for k in range(Lf.shape[0]):
        j = np.arange(n - k)
        L[j + k, j] = Lf[k, j]
    e = np.zeros((n, NUM_VARS))
    e[:, 48] = rng.normal(size=n)
    y = pre.apply_transpose_inverse(pre.apply_inverse(e))
    assert np.allclose(L @ L.T @ y[:, 48], e[:, 48], atol=1e-9 * np.abs(e).max())


def test_lbfgs_and_lm_reach_the_same_minimum(tiny) -> None:
    obj, prob = tiny
    c0 = float(obj.cost(prob.x0))
    x_l, _, rec_l = S.solve_lbfgs(obj, SolverConfig(max_iterations=300))
    x_g, _, rec_g = S.solve_gn(obj, SolverConfig(method="gn", max_iterations=30))
    assert rec_l.final_cost < 0.5 * c0 and rec_g.final_cost < 0.5 * c0
    assert abs(rec_l.final_cost - rec_g.final_cost) < 2e-3 * rec_g.final_cost
    assert rec_g.iterations <= 30 and rec_g.converged
    # Same solution: joints within a fraction of a millimetre.
    Jl, Jg = obj.joints(x_l, prob.betas), obj.joints(x_g, prob.betas)
    assert float((Jl - Jg).norm(dim=-1).max()) < 5e-4
    # The recorded term costs add up to the final cost (the shape prior included).
    assert np.isclose(sum(rec_l.term_costs.values()), rec_l.final_cost, rtol=1e-9)


def test_iterations_are_bounded(tiny) -> None:
    obj, _ = tiny
    _, _, rec = S.solve_lbfgs(obj, SolverConfig(max_iterations=3))
    assert rec.iterations <= 3 and not rec.converged and rec.reason == "max_iterations"
    _, _, rec = S.solve_gn(obj, SolverConfig(method="gn", max_iterations=2))
    assert rec.iterations <= 2


def test_unpreconditioned_lbfgs_is_slower(tiny) -> None:
    """The preconditioner is what makes L-BFGS converge in tens, not hundreds, of iterations."""
    obj, _ = tiny
    cfg = SolverConfig(max_iterations=40)
    _, _, pre = S.solve_lbfgs(obj, cfg)
    _, _, raw = S.solve_lbfgs(obj, dataclasses.replace(cfg, precondition=False))
    assert pre.final_cost < raw.final_cost
