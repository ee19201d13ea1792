"""Benchmark of the sequence optimiser: solvers compared on a synthetic two-hand episode.

``python -m benchmarks.optimiser [--seconds 40] [--fps 60] [--methods lbfgs gn]``
prints, per solver (:data:`VARIANTS`: ``lbfgs`` — L-BFGS with the Gauss–Newton
preconditioner —, ``lbfgs-kinds`` — with the per-kind one —, ``lbfgs-raw`` — merely scaled —,
``gn`` — Levenberg–Marquardt), wall time, iterations, peak resident memory, the hand metrics
(PA-MPJPE, CT, EPE, jitter over the predicted frames; DESIGN 5 definitions, without the
coverage placeholders) against the simulator's truth, next to the initialisation's, and the
frames the spike and frozen-finger QC gates flag on the result (false alarms: the synthetic
hands are neither). Inputs
come from :mod:`benchmarks.synthetic_hands` (no rendering). Long: keep it out of
unit tests.
"""

from __future__ import annotations

import argparse
import dataclasses
import time

import numpy as np
import torch

from benchmarks.synthetic_hands import (
    SyntheticProblem,
    init_world_joints,
    make_problem,
)
from megovista_core.eval.hands import jitter_values, procrustes_errors
from megovista_core.mano.layer import builtin_hand_layer
from megovista_core.mano.optimise.config import OptimiseConfig, SolverConfig
from megovista_core.mano.optimise.sequence import optimise_sequence
from megovista_core.pipeline import PeakMemory
from megovista_core.qc.gates import frozen_fingers_gate, solver_spikes_gate
from megovista_core.sim.episode import SimConfig

SIDES = ("left", "right")
VARIANTS: dict[str, dict[str, object]] = {
    "lbfgs": {"method": "lbfgs", "precondition": True, "preconditioner": "gauss_newton"},
    "lbfgs-kinds": {"method": "lbfgs", "precondition": True, "preconditioner": "kinds"},
    "lbfgs-raw": {"method": "lbfgs", "precondition": False},
    "gn": {"method": "gn"},
}


def solver_variant(base: SolverConfig, name: str) -> SolverConfig:
    """``base`` with the settings of the named variant (:data:`VARIANTS`)."""
    if name not in VARIANTS:
        raise ValueError(f"unknown solver variant {name!r}; one of {sorted(VARIANTS)}")
    return dataclasses.replace(base, **VARIANTS[name])


def hand_metrics(problem: SyntheticProblem, joints_world: dict[str, np.ndarray],
                 present: dict[str, np.ndarray]) -> dict[str, float]:
    """PA-MPJPE (mm), CT (mm), EPE (px), jitter (mm/frame²) over predicted frames, both hands."""
    cam = problem.calibration.mid.model
    R, t = problem.world_from_rig.R, problem.world_from_rig.t
    pa, ct, epe, jit, n = 0.0, 0.0, 0.0, [], 0
    for side in SIDES:
        m = present[side]
        jw = joints_world[side]
        tr = problem.truth[side]
        jm = np.einsum("tji,tkj->tki", R[m], jw[m] - t[m][:, None])
        pa += procrustes_errors(jw[m], tr.joints_world[m]).sum()
        ct += np.linalg.norm(jm[:, 0] - tr.joints_mid[m, 0], axis=1).sum()
        uv, _ = cam.project(jm)
        uv_t, _ = cam.project(tr.joints_mid[m])
        epe += np.linalg.norm(uv - uv_t, axis=-1).mean(1).sum()
        jit.append(jitter_values(np.nan_to_num(jw), m))
        n += int(m.sum())
    j = np.concatenate(jit)
    return {"pa_mpjpe_mm": pa / n * 1e3, "ct_mm": ct / n * 1e3, "epe_px": epe / n,
            "jitter_mm_per_frame2": float(j.mean() * 1e3) if len(j) else float("nan"), "slots": n}


def benchmark(seconds: float = 40.0, fps: float = 60.0, methods: tuple[str, ...] = ("lbfgs", "gn"),
              seed: int = 3, threads: int = 1, solver: SolverConfig | None = None) -> list[dict]:
    """Run the optimiser with each solver on one synthetic episode.

    Args:
        seconds, fps: the episode. methods: solvers to compare. seed: episode seed.
        threads: torch threads. solver: base solver settings (each variant overrides its own).

    Returns:
        One row per method (and one for the initialisation): timings, iterations, memory, metrics.
    """
    torch.set_num_threads(threads)
    problem = make_problem(SimConfig(seed=seed, seconds=seconds, fps=fps, width=800, height=800))
    layers = {s: builtin_hand_layer(s) for s in SIDES}
    rows = []
    init_j, init_p = {}, {}
    for s in SIDES:
        init_j[s], init_p[s] = init_world_joints(problem, s)
    rows.append({"method": "init (per-frame)", **hand_metrics(problem, init_j, init_p)})
    base = solver or SolverConfig()
    for method in methods:
        cfg = OptimiseConfig(solver=solver_variant(base, method))
        t0 = time.perf_counter()
        with PeakMemory() as mem:
            res = optimise_sequence(problem.observations, problem.init, problem.world_from_rig,
                                    problem.calibration, layers, cfg)
        wall = time.perf_counter() - t0
        rec = res.convergence
        table = res.hands_table("world")
        spikes = solver_spikes_gate(table, {s: res.hands[s].residual for s in SIDES})
        frozen = frozen_fingers_gate(table)
        rows.append({
            "qc_spike_frames": int(spikes.value), "qc_frozen_frames": int(frozen.value),
            "method": method, "wall_s": wall, "peak_rss_mib": mem.peak_bytes / 2 ** 20,
            "chunks": len(rec.chunks), "iterations": rec.iterations,
            "evaluations": sum(c.solve.evaluations for c in rec.chunks),
            "converged": rec.converged,
            "final_cost": sum(c.solve.final_cost for c in rec.chunks),
            "shape_pass_s": rec.shape_pass.wall_s if rec.shape_pass else 0.0,
            **hand_metrics(problem, {s: res.hands[s].joints_world for s in SIDES},
                           {s: res.hands[s].present for s in SIDES})})
    return rows


def format_table(rows: list[dict]) -> str:
    """The rows as a plain-text table."""
    cols = ["method", "wall_s", "iterations", "evaluations", "chunks", "converged", "peak_rss_mib",
            "final_cost", "pa_mpjpe_mm", "ct_mm", "epe_px", "jitter_mm_per_frame2",
            "qc_spike_frames", "qc_frozen_frames"]
    def fmt(v: object) -> str:
        if isinstance(v, float):
            return f"{v:.3f}" if abs(v) < 1e4 else f"{v:.4g}"
        return "" if v is None else str(v)
    lines = [" | ".join(cols)]
    for r in rows:
        lines.append(" | ".join(fmt(r.get(c)) for c in cols))
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=40.0)
    ap.add_argument("--fps", type=float, default=60.0)
    ap.add_argument("--methods", nargs="+", default=["lbfgs", "gn"], choices=sorted(VARIANTS))
    ap.add_argument("--seed", type=int, default=3)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--max-iterations", type=int, default=None)
    a = ap.parse_args(argv)
    base = SolverConfig()
    if a.max_iterations:
        base = dataclasses.replace(base, max_iterations=a.max_iterations)
    print(format_table(benchmark(a.seconds, a.fps, tuple(a.methods), a.seed, a.threads, base)))


if __name__ == "__main__":
    main()
