"""``optimise_sequence`` end to end on synthetic problems from the simulator's truth."""

from __future__ import annotations

import dataclasses
import itertools

import numpy as np
import pytest

from benchmarks.synthetic_hands import init_world_joints, make_problem
from megovista_core.errors import InputError
from megovista_core.eval.hands import jitter_values, procrustes_errors
from megovista_core.labels.trajectory import PoseTrajectory
from megovista_core.mano.anatomy import pose_to_anatomical, rom_limits_rad
from megovista_core.mano.optimise import (
    HandInit,
    OptimiseConfig,
    SequenceObservations,
    SolverConfig,
    TermScales,
    optimise_sequence,
)
from megovista_core.mano.optimise.sequence import FILLED_CONFIDENCE
from megovista_core.mano.optimise.torch_geometry import bend_angles
from tests.mano.optimise.conftest import NOISE_FREE, SMALL

pytestmark = pytest.mark.slow  # whole-sequence optimisations

SIDES = ("left", "right")


def _metrics(joints_world: np.ndarray, joints_mid: np.ndarray, present: np.ndarray,
             truth) -> tuple[float, float, float]:
    """(PA-MPJPE mm, CT mm, jitter mm/frame²) over the present frames."""
    m = present
    pa = procrustes_errors(joints_world[m], truth.joints_world[m]).mean() * 1e3
    ct = np.linalg.norm(joints_mid[m, 0] - truth.joints_mid[m, 0], axis=1).mean() * 1e3
    jit = jitter_values(np.nan_to_num(joints_world), m).mean() * 1e3
    return float(pa), float(ct), float(jit)


def test_optimiser_beats_the_initialisation(small_problem, small_result) -> None:
    p, r = small_problem, small_result
    for side in SIDES:
        h, tr = r.hands[side], p.truth[side]
        assert h.present.mean() > 0.9
        pa, ct, jit = _metrics(h.joints_world, h.joints_mid, h.present, tr)
        jw, valid = init_world_joints(p, side)
        Rw, tw = p.world_from_rig.R, p.world_from_rig.t
        jm = np.einsum("tji,tkj->tki", Rw, jw - tw[:, None])
        pa0, ct0, jit0 = _metrics(jw, jm, valid, tr)
        # The init: ~7 mm PA, ~2 cm CT, tens of mm/frame² jitter (independent per-frame noise).
        assert pa < 0.5 * pa0 and pa < 3.5, (side, pa, pa0)
        assert ct < 0.3 * ct0 and ct < 6.0, (side, ct, ct0)
        assert jit < 0.1 * jit0, (side, jit, jit0)
        # Jitter at most a little above the truth's own (30 fps: real motion is ~1.8 mm/frame²).
        jit_true = jitter_values(tr.joints_world, h.present).mean() * 1e3
        assert jit < jit_true + 2.0
        # 2D: well inside the keypoint noise (σ = 1.5 % of the box diagonal, ~1–3 px here).
        uv, _ = p.calibration.mid.model.project(h.joints_mid[h.present])
        uv_t, _ = p.calibration.mid.model.project(tr.joints_mid[h.present])
        assert np.linalg.norm(uv - uv_t, axis=-1).mean() < 2.0


def test_result_respects_rom_bend_and_omega(small_result) -> None:
    import torch

    cfg = OptimiseConfig()
    L = cfg.limits
    lim = rom_limits_rad()
    margin = np.radians(L.rom_margin_deg + 0.5)  # the barrier is soft: a fraction of a degree
    for side in SIDES:
        h = small_result.hands[side]
        m = h.present
        a = pose_to_anatomical(h.hand_pose[m], side)
        assert (a >= lim[..., 0] - margin).all() and (a <= lim[..., 1] + margin).all()
        flex, lat = (v.numpy() for v in bend_angles(torch.as_tensor(h.joints_world[m]), side))
        tol = np.radians(0.5)
        assert flex.min() >= np.radians(min(L.bend_flex_deg[0], L.bend_mcp_flex_deg[0])) - tol
        assert flex.max() <= np.radians(max(L.bend_flex_deg[1], L.bend_mcp_flex_deg[1])) + tol
        assert np.abs(lat).max() <= np.radians(max(L.bend_lateral_deg[1], L.bend_mcp_lateral_deg[1])) + tol
        rate = np.abs(np.diff(a, axis=0)) * 30.0  # 30 fps, consecutive present frames
        assert rate.max() <= L.finger_omega_max_rad_s + 0.5


def test_noise_free_problem_recovers_the_truth(layers) -> None:
    """Exact observations and initialisation: the solve stays on the truth (tight)."""
    p = make_problem(SMALL, NOISE_FREE, seed=1)
    cfg = OptimiseConfig(scales=dataclasses.replace(TermScales(), reproj=0.002, sdepth_m=0.0005))
    r = optimise_sequence(p.observations, p.init, p.world_from_rig, p.calibration, layers, cfg)
    for side in SIDES:
        h, tr = r.hands[side], p.truth[side]
        assert h.present.all()
        err = np.linalg.norm(h.joints_world - tr.joints_world, axis=2)
        assert err.mean() < 5e-4
        assert procrustes_errors(h.joints_world, tr.joints_world).mean() < 3e-4
        assert np.abs(h.betas - tr.betas).max() < 0.02


def test_world_and_mid_outputs_agree(small_problem, small_result, layers) -> None:
    R, t = small_problem.world_from_rig.R, small_problem.world_from_rig.t
    for side in SIDES:
        h = small_result.hands[side]
        m = h.present
        jm = np.einsum("tji,tkj->tki", R[m], h.joints_world[m] - t[m][:, None])
        assert np.allclose(jm, h.joints_mid[m], atol=1e-9)
        # The MID-frame MANO parameters reproduce the MID-frame joints through the layer.
        j = layers[side].joints_numpy(h.global_orient_mid[m], h.hand_pose[m], h.betas, h.transl_mid[m])
        assert np.allclose(j, h.joints_mid[m], atol=1e-9)
        j = layers[side].joints_numpy(h.global_orient_world[m], h.hand_pose[m], h.betas, h.transl_world[m])
        assert np.allclose(j, h.joints_world[m], atol=1e-9)
        assert np.isnan(h.joints_world[~m]).all()
    tab = small_result.hands_table("mid")
    assert set(tab) == set(SIDES) and tab["left"].joints.shape == (len(small_result.timestamps_ns), 21, 3)
    arr = small_result.mano_arrays()
    for side in SIDES:
        for k in ("global_orient", "hand_pose", "betas", "transl", "present"):
            assert f"{side}_{k}" in arr
    assert arr["left_hand_pose"].shape[1] == 45 and arr["right_betas"].shape == (10,)


def test_short_gaps_are_filled_and_residuals_recorded(small_result) -> None:
    for side in SIDES:
        h = small_result.hands[side]
        filled = h.present & ~h.observed
        assert np.all(h.confidence[filled] == FILLED_CONFIDENCE)
        assert np.all(h.confidence[h.observed] > 0.5)
        assert np.isfinite(h.residual[h.observed]).all()
        assert np.isnan(h.residual[~h.present]).all()
    rec = small_result.convergence
    assert rec.chunks and rec.shape_pass is not None
    assert all(c.solve.final_cost < c.solve.initial_cost for c in rec.chunks)
    assert all(c.solve.iterations <= SolverConfig().max_iterations for c in rec.chunks)
    # Every solve stopped on a tolerance, not on its bound (the shape pass too).
    assert rec.converged and rec.shape_pass.converged
    assert all(c.solve.reason.startswith("tolerance") for c in rec.chunks)
    d = rec.to_dict()
    assert d["chunks"][0]["term_costs"]["reproj"] > 0


def test_chunked_solve_matches_one_chunk(small_problem, small_result, layers) -> None:
    p = small_problem
    cfg = OptimiseConfig(solver=SolverConfig(chunk_frames=20, overlap_frames=8, anchor_frames=3))
    r = optimise_sequence(p.observations, p.init, p.world_from_rig, p.calibration, layers, cfg)
    assert len(r.convergence.chunks) >= 3
    owned = [c.owned for c in r.convergence.chunks]
    assert owned[0][0] == 0 and owned[-1][1] == len(p.observations)
    assert all(a[1] == b[0] for a, b in itertools.pairwise(owned))  # no frame owned twice or lost
    for side in SIDES:
        a, b = r.hands[side], small_result.hands[side]
        assert np.array_equal(a.present, b.present)
        d = np.linalg.norm(a.joints_world - b.joints_world, axis=2)[a.present]
        assert d.mean() < 1e-3 and d.max() < 5e-3
        # No seam: the chunked result is as smooth as the single solve.
        ja = jitter_values(np.nan_to_num(a.joints_world), a.present).mean()
        jb = jitter_values(np.nan_to_num(b.joints_world), b.present).mean()
        assert ja < 1.1 * jb


def test_frames_without_head_pose_carry_no_hand(small_problem, layers) -> None:
    p = small_problem
    keep = np.ones(len(p.observations), bool)
    keep[20:26] = False
    traj = p.world_from_rig.subset(keep)
    cfg = OptimiseConfig(solver=SolverConfig(max_iterations=30, shape_pass=False))
    r = optimise_sequence(p.observations, p.init, traj, p.calibration, layers, cfg)
    assert not r.has_head_pose[20:26].any() and r.has_head_pose[keep].all()
    for side in SIDES:
        assert not r.hands[side].present[20:26].any()
        assert r.hands[side].present[:20].any() and r.hands[side].present[26:].any()


def test_inconsistent_inputs_are_input_errors(small_problem, layers) -> None:
    p = small_problem
    with pytest.raises(InputError):
        SequenceObservations(p.observations.timestamps_ns[:-1], dict(p.observations.hands))
    with pytest.raises(InputError):
        HandInit(np.zeros((3, 3)), np.zeros((3, 44)), np.zeros(10), np.zeros((3, 3)), np.ones(3, bool))
    short = {s: HandInit(i.global_orient[:5], i.hand_pose[:5], i.betas[:5], i.transl[:5], i.valid[:5])
             for s, i in p.init.items()}
    with pytest.raises(InputError):
        optimise_sequence(p.observations, short, p.world_from_rig, p.calibration, layers)
    with pytest.raises(InputError):
        OptimiseConfig(solver=SolverConfig(method="adam")).validate()
    empty = PoseTrajectory(np.zeros(0, np.int64), np.zeros((0, 3, 3)), np.zeros((0, 3)))
    r = optimise_sequence(p.observations, p.init, empty, p.calibration, layers,
                          OptimiseConfig(solver=SolverConfig(shape_pass=False)))
    assert not any(h.present.any() for h in r.hands.values())
