"""The Gauss–Newton preconditioner: its Jacobian blocks against autograd, its matrix against the
exact Gauss–Newton Hessian, its Cholesky algebra (with the ``betas`` border), and what it buys
L-BFGS (convergence on a tolerance in tens of iterations, the same minimum as LM)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from megovista_core.geometry.so3 import so3_exp
from megovista_core.mano.optimise import OptimiseConfig, SolverConfig
from megovista_core.mano.optimise import solver as S
from megovista_core.mano.optimise.gn_preconditioner import (
    GaussNewtonPreconditioner,
    right_jacobian,
    slot_jacobians,
)
from megovista_core.mano.optimise.objective import NUM_VARS
from megovista_core.mano.optimise.sequence import build_problem

pytestmark = pytest.mark.slow  # solver convergence runs

V = NUM_VARS


@pytest.fixture(scope="module")
def tiny(small_problem, layers):
    """Frames 10–15 of the small problem, every term active."""
    p = small_problem
    return build_problem(p.observations, p.init, p.world_from_rig, p.calibration, layers,
                         OptimiseConfig(), frames=(10, 16))


@pytest.fixture(scope="module")
def mini(small_problem, layers):
    """Frames 10–12: the smallest problem with pairs and triplets."""
    p = small_problem
    return build_problem(p.observations, p.init, p.world_from_rig, p.calibration, layers,
                         OptimiseConfig(), frames=(10, 13))


@pytest.fixture(scope="module")
def tiny_static(small_problem, layers):
    """The same frames with the per-frame terms only (the shape pass' objective)."""
    p = small_problem
    return build_problem(p.observations, p.init, p.world_from_rig, p.calibration, layers,
                         OptimiseConfig(), frames=(10, 16), temporal=False)


def _dense_lower(pre: GaussNewtonPreconditioner) -> np.ndarray:
    """The full lower-triangular factor, betas border included."""
    n, k = pre.n * V, pre.num_betas
    L = np.zeros((n + k, n + k))
    for d in range(pre.factor.shape[0]):
        j = np.arange(n - d)
        L[j + d, j] = pre.factor[d, j]
    L[n:, :n] = pre.W.T
    L[n:, n:] = pre.LS
    return L


def _dense_gn(objective, x: torch.Tensor, betas: torch.Tensor, with_betas: bool) -> np.ndarray:
    """``JᵀJ`` of every residual (shape prior included) over all slots (and betas)."""
    n = x.shape[0]

    def rvec(v: torch.Tensor) -> torch.Tensor:
        xx = v[:n * V].reshape(n, V)
        bb = v[n * V:].reshape(betas.shape) if with_betas else betas
        return torch.cat([r.values.reshape(-1) for r in objective.residuals(xx, bb)])

    v0 = torch.cat([x.reshape(-1), betas.reshape(-1)]) if with_betas else x.reshape(-1)
    J = torch.autograd.functional.jacobian(rvec, v0, vectorize=True, strategy="forward-mode").numpy()
    return J.T @ J


def test_right_jacobian_linearises_the_exponential(rng: np.random.Generator) -> None:
    omega = np.concatenate([rng.normal(0, 1.0, (20, 3)), [[1e-9, 0, 0], [0, 2.9, 0.5]]])
    Jr = right_jacobian(omega)
    for w, J in zip(omega, Jr):
        d = rng.normal(size=3)
        for eps in (1e-4, 1e-5):
            err = so3_exp(w + eps * d) - so3_exp(w) @ so3_exp(eps * J @ d)
            assert np.abs(err).max() < 50 * eps ** 2


def test_slot_jacobians_match_autograd(mini) -> None:
    obj, prob = mini
    x, b = prob.x0.clone(), prob.betas.clone()
    Jx, Jb = slot_jacobians(obj, x, b, with_betas=True)
    full = torch.autograd.functional.jacobian(lambda xx, bb: obj.slot_residuals(xx, bb), (x, b),
                                              vectorize=True, strategy="forward-mode")
    dx, db = full[0].numpy(), full[1].numpy()  # (N, m, N, 51), (N, m, 2, 10)
    side = prob.side.numpy()
    for n in range(prob.num_slots):
        assert np.allclose(Jx[n].numpy(), dx[n, :, n], atol=1e-10)
        others = np.delete(np.arange(prob.num_slots), n)
        assert np.abs(dx[n][:, others]).max() == 0.0  # a slot's rows see no other slot
        assert np.allclose(Jb[n].numpy(), db[n, :, side[n]], atol=1e-10)


def test_static_preconditioner_is_the_exact_gauss_newton_hessian(tiny_static) -> None:
    """Per-frame terms and betas: the arrow-bordered block matrix is exactly 2 JᵀJ."""
    obj, prob = tiny_static
    pre = GaussNewtonPreconditioner(obj, prob.x0, prob.betas, cost_scale=0.5, with_betas=True,
                                    damping=0.0)
    L = _dense_lower(pre)
    D = _dense_gn(obj, prob.x0, prob.betas, with_betas=True)
    assert np.abs(L @ L.T - D).max() < 1e-9 * np.abs(D).max()


def test_preconditioner_spectrum_is_tight_with_the_temporal_terms(tiny) -> None:
    """With the smoothness terms (stencils, first order in the root's rotation steps) the
    preconditioned Gauss–Newton Hessian stays within a factor of two of the identity."""
    obj, prob = tiny
    pre = GaussNewtonPreconditioner(obj, prob.x0, prob.betas, cost_scale=0.5, damping=0.0)
    L = _dense_lower(pre)
    D = _dense_gn(obj, prob.x0, prob.betas, with_betas=False)
    Linv = np.linalg.inv(L)
    ev = np.linalg.eigvalsh(Linv @ D @ Linv.T)
    assert ev.min() > 0.5 and ev.max() < 2.0, (ev.min(), ev.max())
    # The scaled per-kind preconditioner is far looser on the same problem.
    cfg = OptimiseConfig()
    from megovista_core.mano.optimise.preconditioner import BandedPreconditioner
    kinds = BandedPreconditioner(prob, cfg, cost_scale=0.5)
    E = np.stack([kinds.apply_transpose_inverse(e.reshape(-1, V)).reshape(-1)
                  for e in np.eye(prob.num_slots * V)], 1)
    ev_k = np.linalg.eigvalsh(E.T @ D @ E)
    assert ev_k.max() / ev_k.min() > 20 * ev.max() / ev.min()


def test_preconditioner_is_a_cholesky_pair_with_betas(tiny) -> None:
    obj, prob = tiny
    pre = GaussNewtonPreconditioner(obj, prob.x0, prob.betas, cost_scale=1e-3, with_betas=True)
    rng = np.random.default_rng(7)
    n, k = pre.n, pre.num_betas
    z, zb = rng.normal(size=(n, V)), rng.normal(size=k)
    g, gb = rng.normal(size=(n, V)), rng.normal(size=k)
    yx, yb = pre.apply_transpose_inverse(z, zb)
    ux, ub = pre.apply_inverse(g, gb)
    # <L⁻ᵀ z, g> = <z, L⁻¹ g>: the backward pass is the adjoint of the forward.
    assert np.isclose(np.sum(yx * g) + yb @ gb, np.sum(z * ux) + zb @ ub)
    # And it is the inverse of the dense factor.
    L = _dense_lower(pre)
    y = np.concatenate([yx.reshape(-1), yb])
    assert np.allclose(L.T @ y, np.concatenate([z.reshape(-1), zb]), atol=1e-9)
    # The autograd function agrees with the numpy pair.
    f = pre.as_function()
    zt = torch.as_tensor(z).requires_grad_()
    zbt = torch.as_tensor(zb).requires_grad_()
    ox, ob = f(zt, zbt)
    ((ox * torch.as_tensor(g)).sum() + (ob * torch.as_tensor(gb)).sum()).backward()
    assert np.allclose(ox.detach().numpy(), yx) and np.allclose(zt.grad.numpy(), ux)
    assert np.allclose(zbt.grad.numpy(), ub)


def test_gauss_newton_lbfgs_converges_on_a_tolerance(tiny) -> None:
    """Stops on a tolerance within tens of iterations, well before the per-kind
    preconditioner reaches the same minimum. (LM's minimum is the same:
    ``test_opt_solver.test_lbfgs_and_lm_reach_the_same_minimum``.)"""
    obj, prob = tiny
    _, _, rec = S.solve_lbfgs(obj, SolverConfig(max_iterations=200))
    assert rec.converged and rec.reason.startswith("tolerance") and rec.iterations <= 80
    assert rec.final_cost < 0.5 * rec.initial_cost
    _, _, kinds = S.solve_lbfgs(obj, SolverConfig(max_iterations=200, preconditioner="kinds"))
    assert kinds.converged and abs(kinds.final_cost - rec.final_cost) < 1e-5 * rec.final_cost
    assert kinds.iterations > 1.3 * rec.iterations


def test_shape_pass_converges_to_a_stationary_shape(tiny_static, layers) -> None:
    """The shape pass (rounds re-linearised with the betas border) stops on a tolerance, and
    going on from there no longer moves the hands' rest joints."""
    from megovista_core.mano.optimise.shape_pass import rest_joints, shape_pass

    obj, prob = tiny_static
    rec, x, b = shape_pass(obj, SolverConfig(), layers)
    assert rec.converged and rec.final_cost < rec.initial_cost
    assert rec.iterations <= SolverConfig().shape_pass_iterations
    assert np.isclose(float(obj.cost(x, b)), rec.final_cost)
    _, b2, more = S.solve_lbfgs(obj, SolverConfig(max_iterations=50), optimise_betas=True,
                                start=(x, b))
    assert more.final_cost <= rec.final_cost * (1 + 1e-6)
    for i, side in enumerate(("left", "right")):
        moved = np.abs(rest_joints(layers[side], b2[i].numpy()) - rest_joints(layers[side], b[i].numpy()))
        assert moved.max() < 5e-4


def test_unknown_preconditioner_is_an_input_error() -> None:
    from megovista_core.errors import InputError

    with pytest.raises(InputError):
        OptimiseConfig(solver=dataclasses.replace(SolverConfig(), preconditioner="jacobi")).validate()


def test_float32_jacobian_gives_nearly_the_same_preconditioner(tiny) -> None:
    """The solver's default: the Jacobian in float32, the products and factor in float64."""
    obj, prob = tiny
    p64 = GaussNewtonPreconditioner(obj, prob.x0, prob.betas, cost_scale=0.5, with_betas=True)
    p32 = GaussNewtonPreconditioner(obj, prob.x0, prob.betas, cost_scale=0.5, with_betas=True,
                                    jacobian_dtype=torch.float32)
    L64, L32 = _dense_lower(p64), _dense_lower(p32)
    P64, P32 = L64 @ L64.T, L32 @ L32.T
    assert np.abs(P32 - P64).max() < 1e-5 * np.abs(P64).max()
    assert obj.to_dtype(torch.float32) is obj.to_dtype(torch.float32)  # made once
    assert obj.to_dtype(torch.float64) is obj
