"""Head metrics: the whole-pose gauge, ATE, rotation error, RPE@1s pairing, fitted scale."""

from __future__ import annotations

import numpy as np
import pytest

from megovista_core.eval.head import (HeadParams, fit_gauge, head_metrics, head_report,
                                      largest_extent, rpe_pairs)
from megovista_core.geometry.se3 import Rigid3
from megovista_core.geometry.so3 import so3_exp
from megovista_core.labels.trajectory import PoseTrajectory

from eval_synth import Episode


def _pair(ep: Episode) -> tuple[PoseTrajectory, PoseTrajectory]:
    return ep.world_from_rig, ep.mocap_from_rig_frames


def test_truth_scores_zero_and_gauge_is_recovered(episode: Episode) -> None:
    est, ref = _pair(episode)
    m = head_metrics(est, ref)
    assert m.ate_rmse_mm < 1e-6 and m.rotation_deg < 1e-6
    assert m.rpe1s_trans_mm < 1e-6 and m.rpe1s_rot_deg < 1e-6
    assert m.fitted_scale == pytest.approx(1.0, abs=1e-9) and not m.ill_conditioned
    G = fit_gauge(est, ref)
    np.testing.assert_allclose(G.R, episode.gauge.R, atol=1e-12)
    np.testing.assert_allclose(G.t, episode.gauge.t, atol=1e-12)


@pytest.mark.parametrize("rotvec", [[0, 0, 1.3], [0.4, -1.0, 2.0]])
def test_any_gauge_change_is_absorbed(episode: Episode, rotvec: list[float]) -> None:
    est, ref = _pair(episode)
    H = Rigid3(so3_exp(np.array(rotvec)), [5.0, -3.0, 0.7])
    moved = PoseTrajectory(est.timestamps_ns, H.R @ est.R, est.t @ H.R.T + H.t)
    m = head_metrics(moved, ref)
    assert m.ate_rmse_mm < 1e-6 and m.rotation_deg < 1e-6 and m.rpe1s_trans_mm < 1e-6


def test_constant_offset_in_the_rig_frame_scores_its_analytic_ate(episode: Episode) -> None:
    est, ref = _pair(episode)
    delta = np.array([3e-3, 0.0, 0.0])  # 3 mm along the rig's x
    off = PoseTrajectory(est.timestamps_ns, est.R, est.t + est.R @ delta)
    m = head_metrics(off, ref)
    # The gauge's rotation is untouched (rotations are); its translation absorbs the mean
    # offset, so the residual is R_i δ minus its mean (in mocap axes, R_i = R_ref,i).
    d = ref.R @ delta
    ate = np.sqrt(np.mean(np.sum((d - d.mean(0)) ** 2, axis=1)))
    assert m.ate_rmse_mm == pytest.approx(ate * 1e3, rel=1e-9)
    assert 0.5 < m.ate_rmse_mm < 3.0
    assert m.rotation_deg < 1e-6
    # Relative motion M = T_i⁻¹ T_j of the rig: the error translation is δ − R_Mᵀ δ.
    pairs = rpe_pairs(est.timestamps_ns)
    RM = np.swapaxes(ref.R[pairs[:, 0]], 1, 2) @ ref.R[pairs[:, 1]]
    e = delta - np.swapaxes(RM, 1, 2) @ delta
    assert m.rpe1s_trans_mm == pytest.approx(np.sqrt(np.mean(np.sum(e**2, 1))) * 1e3, rel=1e-9)


def test_scaled_estimate_gives_fitted_scale(episode: Episode) -> None:
    est, ref = _pair(episode)
    big = PoseTrajectory(est.timestamps_ns, est.R, est.t * 1.01)
    m = head_metrics(big, ref)
    assert m.fitted_scale == pytest.approx(1.01, abs=1e-9)
    assert m.ate_rmse_mm > 1.0  # scale is fixed at 1 in the errors


def test_small_path_is_ill_conditioned(episode: Episode) -> None:
    est, ref = _pair(episode)
    n = len(ref)
    rng = np.random.default_rng(3)
    for radius, flagged in ((0.02, True), (0.03, False)):
        # A head pivoting in place: positions on a sphere of this radius (extent ≈ 2 r).
        u = rng.normal(size=(n, 3))
        p = np.array([1.0, 1.0, 1.6]) + radius * u / np.linalg.norm(u, axis=1, keepdims=True)
        r2 = PoseTrajectory(ref.timestamps_ns, ref.R, p)
        e2 = PoseTrajectory(est.timestamps_ns, est.R, p * 0.5)
        m = head_metrics(e2, r2)
        assert m.ill_conditioned is flagged
        assert m.reference_extent_m == pytest.approx(
            float(np.max(np.linalg.norm(p[:, None] - p[None], axis=2))), rel=1e-12)


def test_largest_extent_exact_on_many_and_degenerate_points() -> None:
    rng = np.random.default_rng(1)
    p = rng.normal(size=(3000, 3))
    brute = max(np.linalg.norm(p[i] - p, axis=1).max() for i in range(0, 3000))
    assert largest_extent(p) == pytest.approx(brute, rel=1e-12)
    line = np.outer(np.linspace(0, 0.04, 2000), [1.0, 2.0, 2.0]) / 3
    assert largest_extent(line) == pytest.approx(0.04, rel=1e-9)


def _oracle_pairs(t: np.ndarray, delta_ns: int) -> list[tuple[int, int]]:
    half = np.median(np.diff(t)) / 2
    out = []
    for i in range(len(t)):
        d = np.abs(t - (t[i] + delta_ns))
        j = int(np.argmin(d))
        if d[j] <= half and j > i:
            out.append((i, j))
    return out


def test_rpe_pairs_when_one_second_falls_between_frames() -> None:
    # 30 ms frames: t + 1 s lies 10 ms after frame i+33 and 20 ms before frame i+34.
    t = np.arange(100, dtype=np.int64) * 30_000_000
    pairs = rpe_pairs(t)
    assert (pairs[:, 1] - pairs[:, 0] == 33).all() and len(pairs) == 100 - 33
    # Drop frame 40: frame 7's nearest to t+1s is now 20 ms away (> 15 ms): no pair for i=7.
    t2 = np.delete(t, 40)
    p2 = rpe_pairs(t2)
    assert [tuple(p) for p in p2] == _oracle_pairs(t2, 1_000_000_000)
    assert 7 not in p2[:, 0]
    # Exactly half a period from two frames (40 ms frames, t+1s = frame + 20 ms... on 25 fps
    # 1 s is a whole number of frames; use 80 ms: 1 s = 12.5 frames): the earlier one wins.
    t3 = np.arange(60, dtype=np.int64) * 80_000_000
    p3 = rpe_pairs(t3)
    assert (p3[:, 1] - p3[:, 0] == 12).all()
    assert [tuple(p) for p in p3] == _oracle_pairs(t3, 1_000_000_000)
    # Jittered timestamps agree with the brute-force rule.
    rng = np.random.default_rng(5)
    t4 = np.cumsum(rng.integers(14_000_000, 20_000_000, 300)).astype(np.int64)
    assert [tuple(p) for p in rpe_pairs(t4)] == _oracle_pairs(t4, 1_000_000_000)


def test_steady_drops_the_first_five_seconds_and_refits(episode: Episode) -> None:
    est, ref = _pair(episode)
    t_rel = (est.timestamps_ns - est.timestamps_ns[0]) * 1e-9
    bad = t_rel < 2.0
    jumped = PoseTrajectory(est.timestamps_ns, est.R, est.t + bad[:, None] * 0.02)
    rep = head_report(jumped, ref)
    assert rep["full"]["ate_rmse_mm"] > 5.0
    assert rep["steady"]["ate_rmse_mm"] < 1e-6
    assert rep["steady"]["n_frames"] == int((t_rel >= 5.0).sum())
    short = head_report(est.subset(t_rel < 4.0), ref.subset(t_rel < 4.0))
    assert short["steady"] is None


def test_too_few_frames_is_an_error(episode: Episode) -> None:
    est, ref = _pair(episode)
    with pytest.raises(ValueError):
        head_metrics(est.subset(np.arange(2)), ref.subset(np.arange(2)), HeadParams())
