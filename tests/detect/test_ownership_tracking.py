"""Ownership and tracking on detections built from simulated truth: a bystander's hand touching
the wearer's, handedness flips in the input, identity switches, one wearer hand per side."""

from __future__ import annotations

import numpy as np
import pytest

from megovista_core.detect.detections import FrameDetections, HandDetection
from megovista_core.detect.frontend import track_and_assign
from megovista_core.detect.ownership import OwnershipParams, decide_track_owner, two_state_viterbi
from megovista_core.detect.track_finalize import split_by_handedness
from megovista_core.detect.tracker import TrackerParams
from megovista_core.sim.detections import DetectorModel
from megovista_core.sim.episode import SimConfig
from tests.detect.synth import SynthEpisode, make_synth

pytestmark = pytest.mark.slow  # ownership over simulated sequences

CFG = SimConfig(seed=1, seconds=4.0, fps=30.0, width=800, height=800, bystanders=2)


def _score(S: SynthEpisode, frames: list[FrameDetections]) -> dict:
    """Match output hands to truth hands (nearest projected joints) and tally."""
    model = S.episode.device.calibration.mid.model
    out = {"by": 0, "by_wearer": 0, "hd": 0, "hd_wrong": 0, "tp": 0, "fp": 0, "fn": 0}
    for f, fr in enumerate(frames):
        proj = {k: model.project(j)[0] for k, j in S.hands[f].items()}
        for h in fr.hands:
            k = min(proj, key=lambda k: np.median(np.linalg.norm(proj[k] - h.keypoints[:, :2], axis=1)))
            out["hd"] += 1
            out["hd_wrong"] += h.handedness != k.rsplit("_", 1)[1]
            if not k.startswith("wearer"):
                out["by"] += 1
                out["by_wearer"] += h.owner == "wearer"
        for side in ("left", "right"):
            J = S.hands[f][f"wearer_{side}"]
            uv, ok = model.project(J[0])
            scored = bool(ok and model.in_image(uv))
            pred = [h for h in fr.hands if h.owner == "wearer" and h.handedness == side]
            assert len(pred) <= 1
            if pred:
                # The wearer slot holds the wearer's hand (its keypoints, not only its wrist).
                near = scored and np.median(np.linalg.norm(pred[0].keypoints[:, :2] - model.project(J)[0], axis=1)) < 20
                out["tp"] += near
                out["fp"] += not near
                out["fn"] += scored and not near
            else:
                out["fn"] += scored
    return out


@pytest.fixture(scope="module")
def touching() -> SynthEpisode:
    return make_synth(CFG, touch=(1.0, 3.0), touch_person="bystander0", touch_side="right", target_side="left")


def test_bystander_touching_the_wearer_never_becomes_the_wearer(touching: SynthEpisode) -> None:
    S = touching
    model = S.episode.device.calibration.mid.model
    # The touch really happens: some joints of the two hands come within 2 cm.
    gap = min(np.linalg.norm(h["bystander0_right"][:, None] - h["wearer_left"][None], axis=2).min() for h in S.hands)
    assert gap < 0.02
    res = track_and_assign(S.frames, model, CFG.fps)
    s = _score(S, res.frames)
    assert s["by_wearer"] == 0, s
    p, r = s["tp"] / (s["tp"] + s["fp"]), s["tp"] / (s["tp"] + s["fn"])
    assert p >= 0.98 and r >= 0.97, s


def test_input_ownership_is_overwritten(touching: SynthEpisode) -> None:
    S = touching
    model = S.episode.device.calibration.mid.model
    lying = [FrameDetections(fr.timestamp_ns, [h.copy(owner="wearer", wearer_prob=None) for h in fr.hands])
             for fr in S.frames]
    res = track_and_assign(lying, model, CFG.fps)
    assert _score(S, res.frames)["by_wearer"] == 0


def test_handedness_flips_in_the_input_are_repaired() -> None:
    S = make_synth(CFG, det=DetectorModel(flip_rate=0.2), seed=3)
    model = S.episode.device.calibration.mid.model
    raw = sum(h.handedness != lab.rsplit("_", 1)[1] for fr, labs in zip(S.frames, S.labels)
              for h, lab in zip(fr.hands, labs))
    n = sum(len(fr.hands) for fr in S.frames)
    assert raw / n > 0.15
    res = track_and_assign(S.frames, model, CFG.fps)
    s = _score(S, res.frames)
    assert s["hd_wrong"] / s["hd"] <= 0.01, s
    assert s["by_wearer"] == 0


def _det(u: float, v: float, side: str, score: float = 0.9) -> HandDetection:
    kp = np.c_[np.linspace(u, u + 40, 21), np.linspace(v, v - 30, 21), np.full(21, 0.8)]
    return HandDetection(np.array([u, v - 30, u + 40, v]), score, side, kp)


def test_identity_switch_splits_a_track_and_isolated_flips_do_not() -> None:
    rng = np.random.default_rng(0)
    frames, ids = [], []
    for f in range(80):
        side = "left" if f < 40 else "right"
        if rng.random() < 0.05 and 5 < f < 75 and abs(f - 40) > 3:
            side = "left" if side == "right" else "right"
        frames.append(FrameDetections(f, [_det(300 + f, 400, side)]))
        ids.append([0])
    parts = split_by_handedness(frames, ids, TrackerParams())
    assert len(parts) == 2
    a, b = sorted(parts.values(), key=lambda m: m[0][0])
    assert a[-1][0] == 39 and b[0][0] == 40


def test_owner_viterbi_is_asymmetric() -> None:
    p = OwnershipParams()
    # A track that came in as someone else's and lingers with mild wearer evidence stays other,
    # however long it lingers.
    lo = np.r_[np.full(30, -8.0), np.full(400, 3.0), np.full(30, -8.0)]
    assert not decide_track_owner(lo, p).any()
    # Strong, lasting wearer evidence does win.
    lo = np.r_[np.full(10, -8.0), np.full(60, 6.0)]
    assert decide_track_owner(lo, p)[-40:].all()
    # A wearer track whose evidence turns against it lets go quickly.
    lo = np.r_[np.full(30, 8.0), np.full(10, -6.0)]
    w = decide_track_owner(lo, p)
    assert w[:30].all() and not w[-6:].any()
    np.testing.assert_array_equal(two_state_viterbi(np.array([-1.0, 3, -1]), 0.0, 0.0, 5.0), [False, True, False])


def test_one_wearer_hand_per_side() -> None:
    model = make_synth(SimConfig(seed=1, seconds=0.1, fps=30.0, width=800, height=800)).episode.device.calibration.mid.model
    # Two hands in the lower field near the camera both look like the wearer's right hand.
    frames = [FrameDetections(f, [_det(380 + f, 600, "right", 0.9), _det(520 + f, 600, "right", 0.6)])
              for f in range(20)]
    res = track_and_assign(frames, model, 30.0)
    assert res.n_demoted + res.n_side_swapped > 0          # both claimed the side; the rule acted
    for fr in res.frames:
        sides = [h.handedness for h in fr.hands if h.owner == "wearer"]
        assert len(sides) == len(set(sides))


def test_two_hands_apart_that_claim_one_side_are_placed_by_where_they_are() -> None:
    """The wearer's right hand turned palm up reads as a left hand, confidently, all along
    (the network and the seen-from-behind chirality both flip): it is not made someone else's
    but takes the free side, because it lies right of the other one."""
    model = make_synth(SimConfig(seed=1, seconds=0.1, fps=30.0, width=800, height=800)).episode.device.calibration.mid.model
    frames = [FrameDetections(f, [_det(250 + f, 600, "left", 0.9), _det(480 + f, 600, "left", 0.95)])
              for f in range(30)]
    res = track_and_assign(frames, model, 30.0)
    assert res.n_demoted == 0
    for fr in res.frames:
        wearer = sorted((h.keypoints[0, 0], h.handedness) for h in fr.hands if h.owner == "wearer")
        assert [s for _, s in wearer] == ["left", "right"]


def test_one_hand_seen_twice_is_not_given_the_free_side() -> None:
    model = make_synth(SimConfig(seed=1, seconds=0.1, fps=30.0, width=800, height=800)).episode.device.calibration.mid.model
    frames = [FrameDetections(f, [_det(380 + f, 600, "left", 0.9), _det(392 + f, 604, "left", 0.9)])
              for f in range(30)]
    res = track_and_assign(frames, model, 30.0)
    for fr in res.frames:
        assert [h.handedness for h in fr.hands if h.owner == "wearer"] in (["left"], [])
