"""The shape pass of the sequence optimiser: both hands' ``betas`` from a subsample of frames,
before the chunks are solved with them held fixed.

The default subsample is isolated frames with only the per-frame terms (reprojection, depth,
pose anchor, barriers), so the motion priors cannot pull on the shape and an exact observation
gives the exact shape. Without the motion priors each frame's problem is stiff (the barrier
walls, the finger-depth ambiguities of 2D keypoints) and the shape moves far from the start, so
the pass runs in rounds of L-BFGS, each re-linearised (its Gauss–Newton preconditioner, with
the ``betas`` border, rebuilt) where the previous one stopped; it has converged when the
solver's tolerances hold or a round moves the hands' rest joints less than
``shape_tolerance_m``.
"""

from __future__ import annotations

import numpy as np
import torch

from megovista_core.mano.layer import HandLayer
from megovista_core.mano.optimise.config import SolverConfig
from megovista_core.mano.optimise.objective import SIDES, SequenceObjective
from megovista_core.mano.optimise.solver import SolveRecord, solve_lbfgs


def shape_pass(objective: SequenceObjective, sc: SolverConfig,
               layers: dict[str, HandLayer]) -> tuple[SolveRecord, torch.Tensor, torch.Tensor]:
    """``betas`` (and the subsample's slots) in rounds of ``shape_pass_round`` L-BFGS
    iterations, each linearised where the last stopped, until the solver's tolerances hold or
    a round moves the rest joints less than ``shape_tolerance_m``, within
    ``shape_pass_iterations``.

    Args:
        objective: the subsample's objective (every slot free).
        sc: solver settings. layers: side -> hand layer (float64), for the rest joints.

    Returns:
        (the pass' record, summed over its rounds; x (N, 51); betas (2, 10)).
    """
    p = objective.p
    x, b = p.x0, p.betas
    done = 0
    rec: SolveRecord | None = None
    def rest(bb: torch.Tensor) -> np.ndarray:
        bb = bb.cpu().numpy().astype(np.float64)
        return np.stack([rest_joints(layers[s], bb[i]) for i, s in enumerate(SIDES)])

    rest_b = rest(b)
    while True:
        x, b, r = solve_lbfgs(objective, sc, optimise_betas=True, start=(x, b),
                              max_iterations=min(sc.shape_pass_round, sc.shape_pass_iterations - done))
        done += r.iterations
        rest_new = rest(b)
        moved = float(np.abs(rest_new - rest_b).max())
        rest_b = rest_new
        if rec is None:
            rec = r
        else:
            rec.iterations += r.iterations
            rec.evaluations += r.evaluations
            rec.final_cost, rec.term_costs = r.final_cost, r.term_costs
            rec.converged, rec.reason = r.converged, r.reason
            rec.wall_s += r.wall_s
        if r.converged:
            break
        if moved < sc.shape_tolerance_m and r.iterations:
            rec.converged, rec.reason = True, "tolerance_shape"
            break
        if done >= sc.shape_pass_iterations or r.reason == "max_evaluations" or not r.iterations:
            break
    return rec, x, b


def rest_joints(layer: HandLayer, betas: np.ndarray) -> np.ndarray:
    """(21, 3) the layer's joints for zero pose and translation."""
    return layer.joints_numpy(np.zeros(3), np.zeros(45), betas, np.zeros(3))[0]


def shape_frames(usable: np.ndarray, count: int, window: int) -> np.ndarray:
    """The shape pass' frames of one hand: ``count`` of its ``usable`` (T,) frames (observed,
    inside a track, with a start value), spread over the episode, as runs of ``window``
    consecutive ones (single frames for ``window`` <= 1)."""
    f = np.nonzero(usable)[0]
    count = max(1, count)
    if len(f) <= count:
        return f
    if window <= 1:
        return f[np.linspace(0, len(f) - 1, count).astype(int)]
    n = max(1, count // window)
    starts = np.linspace(0, len(f) - window, n).astype(int)
    return np.unique(np.concatenate([f[a:a + window] for a in starts]))
