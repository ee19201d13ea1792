"""Observation selection: each check catches its failure and removes the right terms."""

from __future__ import annotations

import copy

import numpy as np
import pytest

from megovista_core.mano.optimise import SelectionConfig
from megovista_core.mano.optimise.selection import select_observations, similarity_2d

CFG = SelectionConfig()


@pytest.fixture()
def case(small_problem, layers):
    """A private copy of the small problem's observations, and a selection function."""
    obs = copy.deepcopy(small_problem.observations)
    cam = small_problem.calibration.mid.model

    def select(o=None):
        return select_observations(o or obs, small_problem.init, cam, layers, CFG)

    return obs, select


def _frame(obs, side: str) -> int:
    """A frame where the hand is detected with all keypoints confident."""
    h = obs.hands[side]
    ok = h.present & (h.keypoint_conf >= 0.5).all(1) & np.isfinite(h.wrist_range_m)
    return int(np.nonzero(ok)[0][len(np.nonzero(ok)[0]) // 2])


def test_similarity_2d_recovers_a_similarity(rng: np.random.Generator) -> None:
    src = rng.normal(0, 10, (4, 21, 2))
    a = rng.uniform(-np.pi, np.pi, 4)
    R = np.stack([np.stack([np.cos(a), -np.sin(a)], -1), np.stack([np.sin(a), np.cos(a)], -1)], -2)
    dst = 1.7 * np.einsum("tab,tjb->tja", R, src) + np.array([5.0, -3.0])
    s, Rf, t = similarity_2d(src, dst, np.ones((4, 21)))
    assert np.allclose(s, 1.7) and np.allclose(Rf, R) and np.allclose(t, [5.0, -3.0])


def test_clean_frames_pass_and_noise_outliers_are_found(case, small_problem) -> None:
    obs, select = case
    sel = select()
    for side in ("left", "right"):
        s = sel[side]
        present = obs.hands[side].present
        assert s.observed[present].mean() > 0.95
        assert s.failed["detection"].sum() == 0 and s.failed["left_right"].sum() == 0
        # The detector's 3 % outliers (uniform in the box) are caught: flagged keypoints sit
        # far from the truth's projection.
        uv, _ = small_problem.calibration.mid.model.project(small_problem.truth[side].joints_mid)
        err = np.linalg.norm(obs.hands[side].keypoints - uv, axis=-1)
        diag = np.hypot(*(obs.hands[side].boxes[:, 2:] - obs.hands[side].boxes[:, :2]).T)
        far = present[:, None] & (err > 0.2 * diag[:, None]) & (obs.hands[side].keypoint_conf >= CFG.min_keypoint_conf)
        assert (s.kp_weight[far] == 0).mean() > 0.9
        assert (s.outliers & ~far).sum() <= 0.015 * present.sum() * 21


def test_injected_keypoint_outlier_leaves_only_that_keypoint(case) -> None:
    obs, select = case
    f = _frame(obs, "right")
    h = obs.hands["right"]
    h.keypoints[f, 8] = h.boxes[f, :2] + 2.0  # the index tip at the box corner
    h.keypoint_conf[f, 8] = 0.9
    s = select()["right"]
    assert s.outliers[f, 8] and s.kp_weight[f, 8] == 0
    assert (s.kp_weight[f, np.arange(21) != 8] > 0).sum() >= 18
    assert s.depth_weight[f] > 0 and s.pose_weight[f] > 0


def test_low_score_drops_the_whole_observation(case) -> None:
    obs, select = case
    f = _frame(obs, "left")
    obs.hands["left"].score[f] = 0.1
    s = select()["left"]
    assert s.failed["detection"][f] and not s.observed[f]
    assert s.kp_weight[f].sum() == 0 and s.depth_weight[f] == 0 and s.pose_weight[f] == 0


def test_collapsed_keypoints_fail_the_spread_check(case) -> None:
    obs, select = case
    f = _frame(obs, "left")
    h = obs.hands["left"]
    c = h.keypoints[f].mean(0)
    h.keypoints[f] = c + 0.02 * (h.keypoints[f] - c)  # all joints within a pixel or two
    s = select()["left"]
    assert s.failed["spread"][f] or s.failed["detection"][f]
    assert s.kp_weight[f].sum() == 0


def test_inconsistent_bone_ratios_fail(case, small_problem) -> None:
    obs, select = case
    f = _frame(obs, "right")
    h = obs.hands["right"]
    # The fingers' 2D bones stretched 2.2× and the palm kept: a hand of another shape
    # (e.g. the keypoints of another person's hand, or a confused regressor).
    from megovista_core.mano.skeleton import OPENPOSE_PARENTS
    kp = h.keypoints[f].copy()
    new = kp.copy()
    for j in range(1, 21):
        par = OPENPOSE_PARENTS[j]
        k = 1.0 if par == 0 else 2.2
        new[j] = new[par] + k * (kp[j] - kp[par])
    h.keypoints[f] = new
    h.boxes[f] = [*new.min(0) - 5, *new.max(0) + 5]
    s = select()["right"]
    assert s.failed["bone_ratio"][f] or s.failed["detection"][f]
    assert s.kp_weight[f].sum() == 0 and s.pose_weight[f] == 0


def test_depth_checks(case) -> None:
    obs, select = case
    h = obs.hands["left"]
    f = _frame(obs, "left")
    base = select()["left"]
    assert base.depth_weight[f] > 0
    g = f + 2 if f + 2 < len(h.present) else f - 2
    h.wrist_range_m[f] += 0.08            # a jump of 8 cm against its neighbours
    h.wrist_range_conf[g] = 0.05          # a low-confidence range
    s = select()["left"]
    assert s.failed["depth_dispersion"][f] and s.depth_weight[f] == 0
    assert s.failed["depth_validity"][g] and s.depth_weight[g] == 0
    assert s.kp_weight[f].sum() > 0 and s.pose_weight[f] > 0  # only L_sdepth loses them
    h.wrist_range_m[:] = 2.0 * obs.hands["left"].wrist_range_m  # the background, everywhere
    h.wrist_range_m[:] = np.where(np.isfinite(h.wrist_range_m), np.clip(h.wrist_range_m, 0, 1.4), np.nan)
    s = select()["left"]
    assert (s.failed["depth_init"] | s.failed["depth_validity"] | s.failed["depth_dispersion"])[h.present & np.isfinite(h.wrist_range_m)].mean() > 0.9


def test_left_right_disagreement_drops_the_weaker_hand(case) -> None:
    obs, select = case
    L, R = obs.hands["left"], obs.hands["right"]
    f = int(np.nonzero(L.present & R.present)[0][5])
    # The left slot claims the right hand's detection (the same place twice), with a lower score.
    L.keypoints[f] = R.keypoints[f] + 1.0
    L.keypoint_conf[f] = R.keypoint_conf[f]
    L.boxes[f] = R.boxes[f]
    L.score[f] = R.score[f] - 0.1
    s = select()
    assert s["left"].failed["left_right"][f] and not s["left"].observed[f]
    assert not s["right"].failed["left_right"][f] and s["right"].observed[f]


def _with_palm_ranges(problem, side: str, size: float, noise: float, rng):
    """Copies of the problem's observations and inits, ``side``'s init holding the palm range
    a hand ``size`` times the mean one would give (log-normal noise ``noise`` a frame)."""
    obs = copy.deepcopy(problem.observations)
    init = {s: copy.deepcopy(i) for s, i in problem.init.items()}
    true_r = np.linalg.norm(problem.truth[side].joints_mid[:, 0], axis=1)
    init[side].palm_range_m = true_r / size * np.exp(rng.normal(0, noise, len(true_r)))
    return obs, init, true_r


def test_a_steady_range_on_another_surface_fails_the_size_test(small_problem, layers, rng) -> None:
    """A confident, smooth range 28 % short for a third of a second (another hand in front of
    the wrist in a side camera): only the hand's image size gives it away."""
    # What the palm keypoints imply at the mean hand's size: this hand is 6 % larger, ±4 % a frame.
    obs, init, true_r = _with_palm_ranges(small_problem, "right", 1.06, 0.04, rng)
    cam = small_problem.calibration.mid.model
    h = obs.hands["right"]
    measured = h.present & np.isfinite(h.wrist_range_m)
    clean = select_observations(obs, init, cam, layers, CFG)["right"]
    assert not clean.failed["depth_size"].any()
    frames = np.flatnonzero(measured)
    planted = frames[len(frames) // 2 - 5: len(frames) // 2 + 5]
    h.wrist_range_m[planted] *= 0.72
    s = select_observations(obs, init, cam, layers, CFG)["right"]
    # The planted range is used nowhere.
    assert (s.depth_weight[planted] == 0).all()
    assert s.failed["depth_size"][planted[2:-2]].all()
    assert not s.failed["depth_size"][~np.isin(np.arange(len(h.present)), planted)].any()
    assert s.kp_weight[planted].sum() > 0          # only the range goes
    # Without a palm range (no test possible) nothing is flagged by it.
    init["right"].palm_range_m = np.full(len(true_r), np.nan)
    assert not select_observations(obs, init, cam, layers, CFG)["right"].failed["depth_size"].any()


def test_a_covered_range_is_used_only_where_it_fits_the_hand_size(small_problem, layers, rng) -> None:
    """The other hand in front of the wrist: 12 % short, too little for the running size test,
    but these ranges are flagged as covered and each must fit the size on its own."""
    obs, init, true_r = _with_palm_ranges(small_problem, "right", 1.06, 0.02, rng)
    cam = small_problem.calibration.mid.model
    h = obs.hands["right"]
    frames = np.flatnonzero(h.present & np.isfinite(h.wrist_range_m))
    under = frames[len(frames) // 2 - 6: len(frames) // 2 + 6]
    h.wrist_range_occluded[under] = True
    s = select_observations(obs, init, cam, layers, CFG)["right"]
    assert not s.failed["depth_occluded"].any()        # covered, but its own surface: kept
    h.wrist_range_m[under] *= 0.88
    s = select_observations(obs, init, cam, layers, CFG)["right"]
    assert s.failed["depth_occluded"][under].all() and (s.depth_weight[under] == 0).all()
    assert not s.failed["depth_size"][under].any()    # the running size test alone passes them
    rest = np.setdiff1d(frames, under)
    assert not s.failed["depth_occluded"][rest].any()
    init["right"].palm_range_m = np.full(len(true_r), np.nan)   # no size: a covered range goes
    assert (select_observations(obs, init, cam, layers, CFG)["right"].depth_weight[under] == 0).all()


def test_frames_without_a_range_get_the_one_the_hand_size_implies(small_problem, layers, rng) -> None:
    obs, init, true_r = _with_palm_ranges(small_problem, "left", 0.95, 0.03, rng)
    cam = small_problem.calibration.mid.model
    h = obs.hands["left"]
    frames = np.flatnonzero(h.present & np.isfinite(h.wrist_range_m))
    gap = frames[len(frames) // 2 - 4: len(frames) // 2 + 4]
    h.wrist_range_m[gap] = np.nan                      # the side cameras lose the wrist
    on = SelectionConfig(size_range_weight=0.5)
    s = select_observations(obs, init, cam, layers, on)["left"]
    filled = gap[s.kp_weight[gap].sum(1) > 0]
    assert len(filled) >= 6
    assert s.size_range[filled].all() and (s.depth_weight[filled] == 0.5).all()
    # At the hand's own size (learnt from the measured frames), within the palm's noise.
    assert np.abs(np.log(s.range_m[filled] / true_r[filled])).max() < 0.12
    measured = np.setdiff1d(frames, gap)
    keep = s.depth_weight[measured] > 0
    assert np.array_equal(s.range_m[measured][keep], h.wrist_range_m[measured][keep])
    assert not s.size_range[measured].any()
    off = select_observations(obs, init, cam, layers, SelectionConfig(size_range_weight=0.0))["left"]
    assert not off.size_range.any() and (off.depth_weight[gap] == 0).all()
