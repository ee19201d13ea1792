"""The observation checks behind track jumps and short stuck runs, on synthetic tracks."""

from __future__ import annotations

import numpy as np

from megovista_core.qc.gates import GateResult, QcParams
from megovista_core.qc.masking import mask_hand_gates, masked_share_gate
from megovista_core.qc.track_jumps import jump_segments, stuck_runs

TS = 1_000_000_000 + np.arange(120) * 33_333_333  # 4 s at 30 fps


def _track(seed: int = 0) -> np.ndarray:
    """(120, 21, 2) a hand drifting 1 px/frame with 0.3 px noise, 20 px across."""
    rng = np.random.default_rng(seed)
    shape = rng.uniform(-10, 10, (21, 2))
    centre = np.stack([100 + np.arange(120) * 1.0, 120 + 5 * np.sin(np.arange(120) / 10)], axis=1)
    return centre[:, None, :] + shape[None] + rng.normal(0, 0.3, (120, 21, 2))


def _jumps(kp: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    p = QcParams()
    return jump_segments(kp, TS, jump_factor=p.jump_factor, jump_min_hand_fraction=p.jump_min_hand_fraction,
                         max_segment_s=p.jump_max_segment_s)


def test_a_smooth_track_has_no_jump_and_no_stuck_run() -> None:
    kp = _track()
    assert not _jumps(kp)[0].any()
    assert not stuck_runs(kp, TS, px_per_frame=0.01, min_s=0.2)[0].any()


def test_a_shifted_segment_is_one_jump_segment() -> None:
    kp = _track()
    kp[40:58] += [20.0, 0.0]
    kp[50] = np.nan  # a missed frame inside does not break it
    flags, size = _jumps(kp)
    assert np.array_equal(np.nonzero(flags)[0], np.arange(40, 58))
    assert 19 < np.nanmax(size) < 23  # the shift plus a frame of motion


def test_a_jump_that_never_returns_is_not_a_segment() -> None:
    kp = _track()
    kp[60:] += [30.0, 0.0]
    assert not _jumps(kp)[0].any()


def test_a_repeated_detection_of_a_fifth_of_a_second_is_a_stuck_run() -> None:
    kp = _track()
    kp[30:37] = kp[30]
    flags, _ = stuck_runs(kp, TS, px_per_frame=0.01, min_s=0.2)
    assert np.array_equal(np.nonzero(flags)[0], np.arange(30, 37))
    kp = _track()
    kp[30:34] = kp[30]  # 4 frames: below 0.2 s
    assert not stuck_runs(kp, TS, px_per_frame=0.01, min_s=0.2)[0].any()


def test_masking_widens_the_flags_counts_the_share_and_clears_the_gate() -> None:
    flags = np.zeros(120, bool)
    flags[50:53] = True
    present = {"left": np.ones(120, bool), "right": np.zeros(120, bool)}
    present["right"][:60] = True
    gate = GateResult("solver_spikes", 3.0, 0.0, False, {}, {"left": flags, "right": np.zeros(120, bool)},
                      {"left": np.where(flags, 7.0, np.nan)})
    params = QcParams(mask_margin_s=0.1)
    masks, segments = mask_hand_gates([gate], present, TS, params)
    assert [(s.hand, s.first_frame, s.last_frame, s.gate, s.value) for s in segments] == [
        ("left", 47, 55, "solver_spikes", 7.0)]
    assert segments[0].to_dict()["first_timestamp_ns"] == int(TS[47])
    assert gate.passed and gate.value == 0.0 and masks["left"].sum() == 9 and not masks["right"].any()
    share = masked_share_gate(masks, present, segments, params)
    assert share.value == 9 / 120 and not share.passed  # above 5 %
    assert masked_share_gate(masks, present, segments, QcParams(max_masked_fraction=0.1)).passed
