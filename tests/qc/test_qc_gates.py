"""The QC gates (DESIGN 6) and qc.json (DESIGN 4.4)."""

from __future__ import annotations

import copy
import json
from pathlib import Path

import numpy as np
import pytest

from megovista_core.errors import InputError
from megovista_core.qc.gates import (
    GateResult,
    QcParams,
    coverage_gates,
    fitted_scale_gate,
    frame_ranges,
    frozen_fingers_gate,
    solver_spikes_gate,
)
from megovista_core.qc.imu_scale import estimate_imu_scale
from megovista_core.qc.report import QcReport, read_qc_json, write_qc_json
from tests.qc.conftest import HeadCase


def _freeze(hands, side: str, start: int, stop: int):
    """The fingers locked to the moving wrist over [start, stop): a frozen solve."""
    out = copy.deepcopy(hands)
    J = out[side].joints
    rel = J[start] - J[start, 0]
    J[start:stop] = J[start:stop, :1] + rel[None]
    return out


# ---------------------------------------------------------------- frozen fingers
def test_moving_hands_pass_the_frozen_gate(wearer_hands) -> None:
    _, hands = wearer_hands
    g = frozen_fingers_gate(hands)
    assert g.passed and g.value == 0 and g.threshold == 0
    assert g.detail["hands"]["right"]["median_finger_speed_mm_per_frame"] > 0.1


def test_a_hand_frozen_for_two_seconds_fails(wearer_hands) -> None:
    ep, hands = wearer_hands
    frozen = _freeze(hands, "right", 60, 180)  # 2 s at 60 fps
    g = frozen_fingers_gate(frozen)
    assert not g.passed
    right = g.detail["hands"]["right"]
    assert g.detail["hands"]["left"]["frozen_frames"] == 0
    (r,) = right["ranges"]
    a, b = r["frames"]
    assert abs(a - 60) <= 3 and abs(b - 179) <= 3  # the frozen stretch, named
    assert r["timestamps_ns"] == [int(ep.frame_timestamps_ns[a]), int(ep.frame_timestamps_ns[b])]
    assert r["mean_finger_speed_mm_per_frame"] < 0.02
    assert g.value == right["frozen_frames"] >= 110
    # Half a second is shorter than the window: not frozen.
    assert frozen_fingers_gate(_freeze(hands, "right", 60, 90)).passed


def test_absent_frames_are_not_frozen(wearer_hands) -> None:
    _, hands = wearer_hands
    h = copy.deepcopy(hands)
    h["left"].present[100:200] = False
    h["left"].joints[100:200] = np.nan  # absent rows carry NaN joints in the labels
    assert frozen_fingers_gate(h).passed


def test_a_stuck_detector_fails_although_the_labels_move(wearer_hands) -> None:
    """Keypoints repeated exactly for 2 s fail the gate even though the labels' fingers move;
    a live detector's noise does not."""
    ep, hands = wearer_hands
    rng = np.random.default_rng(0)
    T = len(ep.frame_timestamps_ns)
    kp = {s: 200 + 30 * rng.standard_normal((T, 21, 2)) for s in hands}
    kp["left"][5] = np.nan                                    # a frame without the hand
    live = frozen_fingers_gate(hands, keypoints=kp)
    assert live.passed and live.detail["hands"]["right"]["frozen_observation_frames"] == 0
    # A still hand seen by a live detector (noise 0.2 px) is not stuck either.
    still = {s: 200 + 0.2 * rng.standard_normal((T, 21, 2)) for s in hands}
    assert frozen_fingers_gate(hands, keypoints=still).passed
    stuck = copy.deepcopy(kp)
    stuck["right"][60:180] = stuck["right"][60]
    g = frozen_fingers_gate(hands, keypoints=stuck)
    right = g.detail["hands"]["right"]
    assert not g.passed and right["frozen_label_frames"] == 0
    (r,) = right["ranges"]
    a, b = r["frames"]
    assert abs(a - 60) <= 3 and abs(b - 179) <= 3 and right["frozen_observation_frames"] >= 110


# ---------------------------------------------------------------- solver spikes
def test_spikes_out_and_back_and_residual(wearer_hands) -> None:
    ep, hands = wearer_hands
    T = len(ep.frame_timestamps_ns)
    res = {s: np.full(T, 1.0) + 0.1 * np.sin(np.arange(T)) for s in hands}
    g = solver_spikes_gate(hands, res)
    assert g.passed and g.value == 0
    spiky = copy.deepcopy(hands)
    spiky["left"].joints[123, 12] += np.array([0.0, 0.0, 0.025])  # a fingertip jumps 25 mm and back
    res2 = {s: v.copy() for s, v in res.items()}
    res2["right"][77] = 8.0  # 8× the median residual
    res2["right"][88] = 5.0  # 5×: below the factor
    g = solver_spikes_gate(spiky, res2)
    assert not g.passed and g.value == 2
    assert g.detail["hands"]["left"]["out_and_back"] == frame_ranges(np.arange(T) == 123, ep.frame_timestamps_ns)
    assert [r["frames"] for r in g.detail["hands"]["right"]["residual"]] == [[77, 77]]
    assert g.detail["hands"]["right"]["residual_max_ratio"] > 7
    with pytest.raises(ValueError):
        solver_spikes_gate(hands, {"left": np.ones(3)})


# ---------------------------------------------------------------- fitted scale
def test_fitted_scale_gate_on_the_true_and_a_corrupted_gauge(head_8s: HeadCase) -> None:
    """The same episode with its calibration's baseline scaled by 1.05 (the head stage's
    world then 5 % too large) fails; the true gauge passes."""
    c = head_8s
    good = fitted_scale_gate(estimate_imu_scale(c.visual, c.imu, c.calibration), seed_scale=1.004)
    assert good.passed and abs(good.value - 1.0) <= 0.02
    bad_imu = estimate_imu_scale(c.scaled(1.05), c.imu, c.calibration)
    bad = fitted_scale_gate(bad_imu, seed_scale=1.05)
    assert not bad.passed and abs(bad.value - 1.05) < 0.01
    assert set(bad.detail["failing_routes"]) == {"imu", "stereo_seed"}
    # The IMU route alone catches it even when the stereo seed agrees with the map.
    only_imu = fitted_scale_gate(bad_imu, seed_scale=1.0)
    assert not only_imu.passed and only_imu.detail["failing_routes"] == ["imu"]


def test_fitted_scale_gate_routes() -> None:
    assert fitted_scale_gate(None, 1.01).passed                      # no IMU: stereo route only
    assert not fitted_scale_gate(None, 1.03).passed
    g = fitted_scale_gate(None, None)
    assert not g.passed and g.value is None and "unverified" in g.detail["reason"]
    assert g.to_dict()["value"] is None


# ---------------------------------------------------------------- coverage
def test_coverage_gates() -> None:
    T = 200
    ts = np.arange(T, dtype=np.int64) * 16_666_667
    head = np.ones(T, bool)
    head[50:70] = False  # 90 %
    obs = {"left": np.ones(T, bool), "right": np.arange(T) < 60}
    gates = {g.name: g for g in coverage_gates(ts, head, obs, QcParams())}
    assert not gates["coverage_head"].passed and np.isclose(gates["coverage_head"].value, 0.9)
    assert gates["coverage_head"].detail["missing"][0]["frames"] == [50, 69]
    assert gates["coverage_left"].passed
    assert not gates["coverage_right"].passed and np.isclose(gates["coverage_right"].value, 0.3)
    assert gates["coverage_right"].detail["held_back"] == [] and gates["coverage_right"].detail["held_back_frames"] == 0
    # The observations the mano stage refused are listed with the hand they belong to, and why.
    held = [{"side": "right", "frames": [60, 89], "reason": "track_jump"},
            {"side": "left", "frames": [5, 5], "reason": "range_jump"}]
    gates = {g.name: g for g in coverage_gates(ts, head, obs, QcParams(), held)}
    assert gates["coverage_right"].detail["held_back"] == [
        {"frames": [60, 89], "timestamps_ns": [int(ts[60]), int(ts[89])], "reason": "track_jump"}]
    assert gates["coverage_right"].detail["held_back_frames"] == 30
    assert gates["coverage_left"].detail["held_back_frames"] == 1 and gates["coverage_left"].passed
    assert "held_back" not in gates["coverage_head"].detail


# ---------------------------------------------------------------- qc.json
def test_qc_json_round_trip(tmp_path: Path, wearer_hands) -> None:
    _, hands = wearer_hands
    gates = [frozen_fingers_gate(hands), fitted_scale_gate(None, 1.0)]
    doc = write_qc_json(tmp_path, gates)
    d = json.loads((tmp_path / "qc.json").read_text())
    assert d == doc and d["verdict"] == "pass"
    assert [set(g) for g in d["gates"]] == [{"name", "value", "threshold", "passed", "detail"}] * 2
    assert read_qc_json(tmp_path).verdict == "pass"
    gates.append(frozen_fingers_gate(_freeze(hands, "left", 0, 120)))
    rep = QcReport(gates)
    assert rep.verdict == "fail" and rep.failed == ["frozen_fingers"]
    rep.write(tmp_path / "qc.json")
    assert read_qc_json(tmp_path / "qc.json").verdict == "fail"
    d = json.loads((tmp_path / "qc.json").read_text())
    d["verdict"] = "pass"
    (tmp_path / "bad.json").write_text(json.dumps(d))
    with pytest.raises(InputError):
        read_qc_json(tmp_path / "bad.json")
    assert QcReport([]).verdict == "fail"  # nothing checked, nothing published
    assert GateResult("x", float("nan"), 1.0, False).to_dict()["value"] is None


def test_an_uncertain_stereo_seed_is_inconclusive() -> None:
    """A seed scale from noisy two-view depths decides nothing: 1.019 ± 0.009 neither passes
    nor fails the gate on its own; ± 0.002 it does."""
    g = fitted_scale_gate(None, 1.019, seed_sigma=0.009)
    assert not g.passed and g.value is None and not g.detail["routes"]["stereo_seed"]["conclusive"]
    assert fitted_scale_gate(None, 1.019, seed_sigma=0.002).passed
    assert not fitted_scale_gate(None, 1.03, seed_sigma=0.002).passed
    assert not fitted_scale_gate(None, 1.0, seed_sigma=float("nan")).passed
