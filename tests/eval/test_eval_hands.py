"""Hand metrics: Procrustes, placeholders, CT-p, EPE-P, visibility, detection, jitter."""

from __future__ import annotations

import copy
from pathlib import Path

import numpy as np
import pytest

from megovista_core.camera.kannala_brandt import KannalaBrandt
from megovista_core.eval.hands import (REST_HAND_RIGHT_MM, jitter_values, procrustes_errors,
                                       rest_hand, visible)
from megovista_core.eval.protocol import evaluate_labels
from megovista_core.geometry.so3 import so3_exp
from megovista_core.geometry.umeyama import umeyama
from megovista_core.labels.hands_table import HandsTable

from eval_synth import Episode


def test_rest_hand_is_the_design_table_and_left_is_mirrored() -> None:
    assert REST_HAND_RIGHT_MM.shape == (21, 3)
    np.testing.assert_allclose(rest_hand("right")[12], [0.186, 0.004, 0.003])
    np.testing.assert_allclose(rest_hand("left")[:, 0], -rest_hand("right")[:, 0])
    np.testing.assert_allclose(rest_hand("left")[:, 1:], rest_hand("right")[:, 1:])


def test_procrustes_removes_similarity_and_matches_umeyama() -> None:
    rng = np.random.default_rng(0)
    ref = rng.normal(size=(20, 21, 3)) * 0.05
    R = so3_exp(rng.normal(size=(20, 3)))
    s = rng.uniform(0.5, 2.0, 20)
    pred = s[:, None, None] * np.einsum("kij,knj->kni", R, ref) + rng.normal(size=(20, 1, 3))
    assert procrustes_errors(pred, ref).max() < 1e-12
    noisy = pred + rng.normal(size=pred.shape) * 0.003
    got = procrustes_errors(noisy, ref)
    for k in range(20):
        sim = umeyama(noisy[k], ref[k], with_scale=True)
        want = np.linalg.norm(sim.apply(noisy[k]) - ref[k], axis=1).mean()
        assert got[k] == pytest.approx(want, rel=1e-10)
    # A prediction collapsed to a point is aligned to the reference centroid.
    flat = procrustes_errors(np.zeros((1, 21, 3)), ref[:1])
    assert flat[0] == pytest.approx(np.linalg.norm(ref[0] - ref[0].mean(0), axis=1).mean())


def test_visibility_needs_the_image_and_an_incidence_below_95_degrees() -> None:
    cam = KannalaBrandt(800, 800, 150.0, 150.0, 399.5, 399.5, np.zeros(4))
    def at(deg: float) -> np.ndarray:
        a = np.radians(deg)
        j = np.zeros((1, 21, 3))
        j[0, :, 0], j[0, :, 2] = 0.5 * np.sin(a), 0.5 * np.cos(a)
        return j
    pres = np.ones(1, bool)
    assert visible(at(94.0), pres, cam)[0]
    assert not visible(at(96.0), pres, cam)[0]
    small = KannalaBrandt(200, 200, 150.0, 150.0, 99.5, 99.5, np.zeros(4))
    assert visible(at(10.0), pres, small)[0] and not visible(at(60.0), pres, small)[0]
    assert not visible(at(10.0), np.zeros(1, bool), cam)[0]


def test_jitter_of_constant_acceleration() -> None:
    t = np.arange(10, dtype=float)
    a = np.array([0.001, -0.002, 0.0005])  # m / frame²
    joints = (0.5 * t[:, None] ** 2 * a)[:, None, :] + np.zeros((10, 21, 3))
    present = np.ones(10, bool)
    present[5] = False  # frames 4, 5, 6 lose their triple
    v = jitter_values(joints, present)
    assert len(v) == 8 - 3
    np.testing.assert_allclose(v, np.linalg.norm(a), rtol=1e-9)


# --------------------------------------------------------------------------- via the protocol
def _run(tmp: Path, ep: Episode, hands_mid: HandsTable | None = None,
         hands_world: HandsTable | None = None) -> dict:
    lab = ep.write_labels(tmp, hands_mid=hands_mid, hands_world=hands_world)
    ref = ep.write_reference(tmp)
    return evaluate_labels(lab, ref, ep.cluster_from_rig, ep.calibration, ep.frames)


def _copy(table: HandsTable) -> HandsTable:
    return {k: copy.deepcopy(v) for k, v in table.items()}


def test_truth_hands_score_zero(tmp_path: Path, episode: Episode) -> None:
    h = _run(tmp_path, episode)["hands"]
    assert h["pa_mpjpe_p_mm"] < 0.01 and h["ct_p_mm"] < 0.01 and h["epe_p_px"] < 0.01
    assert h["precision"] == h["recall"] == h["f1"] == 1.0
    assert h["n_scored"] == h["tp"] > 1000 and h["coverage"] == 1.0


def test_missing_predictions_are_charged_the_placeholders(tmp_path: Path,
                                                          episode: Episode) -> None:
    mid = _copy(episode.hands_mid)
    k_frames = np.arange(100, 130)
    mid["right"].present[k_frames] = False
    out = _run(tmp_path, episode, hands_mid=mid)["hands"]["per_hand"]["right"]
    ref = episode.hands_mid["right"].joints[k_frames]  # the truth in the MID frame
    cam = episode.calibration.mid.model
    pa = procrustes_errors(np.broadcast_to(rest_hand("right"), ref.shape), ref)
    ct = np.linalg.norm(ref[:, 0] - [0, 0, 0.5], axis=1)
    uv0, _ = cam.project(np.array([0.0, 0.0, 0.5]))
    uv, _ = cam.project(ref)
    epe = np.linalg.norm(uv - uv0, axis=2).mean(axis=1)
    n = out["n_scored"]
    assert out["pa_mpjpe_p_mm"] == pytest.approx(pa.sum() / n * 1e3, abs=2e-3)
    assert out["ct_p_mm"] == pytest.approx(ct.sum() / n * 1e3, abs=2e-3)
    assert out["epe_p_px"] == pytest.approx(epe.sum() / n, abs=2e-3)
    assert out["coverage"] == pytest.approx(1 - len(k_frames) / n)
    assert out["fn"] == len(k_frames) and out["fp"] == 0


def test_ct_offset_of_10_mm(tmp_path: Path, episode: Episode) -> None:
    mid = _copy(episode.hands_mid)
    mid["right"].joints = mid["right"].joints + np.array([0.0, 0.0, 0.010])
    out = _run(tmp_path, episode, hands_mid=mid)["hands"]["per_hand"]["right"]
    assert out["ct_p_mm"] == pytest.approx(10.0, abs=2e-3)
    assert out["pa_mpjpe_p_mm"] < 0.01  # a translation is removed by Procrustes
    assert out["epe_p_px"] > 0.5 and out["precision"] == 1.0


def test_bystander_claimed_as_wearer_is_a_false_positive(tmp_path: Path,
                                                         episode: Episode) -> None:
    mid = _copy(episode.hands_mid)
    gap = ~episode.hands_mid["left"].present  # the wearer's left hand is out of the scene
    assert gap.sum() > 30
    bystander = rest_hand("left") + np.array([0.3, 0.1, 1.2])  # someone else's hand, ahead
    mid["left"].present[gap] = True
    mid["left"].joints[gap] = bystander
    h = _run(tmp_path, episode, hands_mid=mid)["hands"]
    left = h["per_hand"]["left"]
    assert left["fp"] == int(gap.sum()) and left["fn"] == 0 and left["recall"] == 1.0
    assert left["precision"] == pytest.approx(left["tp"] / (left["tp"] + gap.sum()))
    assert h["fp"] == int(gap.sum())


def test_far_prediction_counts_false_positive_and_false_negative(tmp_path: Path,
                                                                 episode: Episode) -> None:
    mid = _copy(episode.hands_mid)
    k = np.arange(200, 210)
    mid["right"].joints[k] += np.array([0.25, 0.0, 0.0])  # ~100 px away at 0.4 m
    out = _run(tmp_path, episode, hands_mid=mid)["hands"]["per_hand"]["right"]
    assert out["fp"] == len(k) and out["fn"] == len(k)
    assert out["tp"] == out["n_scored"] - len(k)


def test_jitter_is_reported_from_world_labels(tmp_path: Path, episode: Episode) -> None:
    world = _copy(episode.hands_world)
    F = len(episode.frames)
    f = np.arange(F, dtype=float)
    a = np.array([0.0, 0.0, 0.002])
    for h in world.values():
        h.joints = (0.5 * f[:, None] ** 2 * a)[:, None, :] + np.zeros((F, 21, 3))
        h.present[:] = True
    out = _run(tmp_path, episode, hands_world=world)["hands"]
    assert out["jitter_mm_per_frame2"] == pytest.approx(2.0, rel=1e-6)
    assert out["jitter_frames"] == 2 * (F - 2)
