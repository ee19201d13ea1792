"""The sequence optimiser's robust weights (IRLS) and its segment step, on their own arrays."""

from __future__ import annotations

import numpy as np
import pytest

from megovista_core.errors import InputError
from megovista_core.mano.optimise.consistency import (
    ConsistencyConfig,
    inconsistent_frames,
    range_jump_segments,
)
from megovista_core.mano.optimise.robust import (
    RobustConfig,
    collapsed_segments,
    frame_weights,
    geman_mcclure_weights,
    keypoint_weights,
)

FPS = 30.0
TS = (np.arange(120) * 1e9 / FPS).astype(np.int64)


def test_geman_mcclure_redescends() -> None:
    w = geman_mcclure_weights(np.array([0.0, 4.0, 40.0]), 4.0)
    assert w[0] == 1.0 and w[1] == pytest.approx(0.25) and w[2] < 1e-3


def test_only_clear_outliers_lose_weight_and_a_wrong_frame_collapses() -> None:
    rng = np.random.default_rng(0)
    N = 40
    kp = rng.uniform(50, 150, (N, 21, 2))
    box = np.full(N, 100.0)
    conf = np.full((N, 21), 0.9)
    uv = kp + rng.normal(0, 2.0, kp.shape)  # 2 px noise, σ = 0.02 · 100 px / sqrt(0.9)
    uv[5, 3] += 60.0                          # one bad keypoint
    uv[20:24] += 80.0                         # four frames of a wrong hand
    cfg = RobustConfig()
    w = keypoint_weights(uv, kp, conf, box, 0.02, cfg)
    assert w[5, 3] < cfg.min_weight
    changed = w < 1
    changed[5, 3] = changed[20:24] = False
    assert not changed.any()                  # noise alone changes nothing
    fw = frame_weights(w, conf)
    assert fw[5] > 0.9 and (fw[20:24] < cfg.collapse_weight).all()
    assert collapsed_segments(fw < cfg.collapse_weight, cfg) == [(20, 23)]


def test_collapsed_runs_join_over_short_gaps_and_single_frames_are_not_segments() -> None:
    m = np.zeros(30, bool)
    m[[2, 10, 11, 14, 15]] = True
    assert collapsed_segments(m, RobustConfig(min_frames=2, join_gap_frames=2)) == [(10, 15)]


def _track(T: int = 120) -> tuple[np.ndarray, np.ndarray]:
    """A hand drifting smoothly in the image, a smoothly varying wrist range."""
    t = np.arange(T) / FPS
    rest = np.random.default_rng(1).uniform(-20, 20, (21, 2))
    centre = np.stack([120 + 30 * np.sin(t), 120 + 10 * t], 1)
    return centre[:, None] + rest[None], 0.45 + 0.03 * np.sin(2 * t)


def test_a_clean_track_has_no_segment() -> None:
    kp, r = _track()
    flags = inconsistent_frames(kp, np.ones(120, bool), r, TS, ConsistencyConfig())
    assert not flags["track_jump"].any() and not flags["range_jump"].any()


def test_an_offset_segment_with_its_range_off_the_hand_is_found_by_both_tests() -> None:
    kp, r = _track()
    kp[69:87] += (20.0, 0.0)
    r[69:87] += 0.1
    flags = inconsistent_frames(kp, np.ones(120, bool), r, TS, ConsistencyConfig())
    for name in ("track_jump", "range_jump"):
        assert np.array_equal(np.nonzero(flags[name])[0], np.arange(69, 87)), name
    assert not inconsistent_frames(kp, np.ones(120, bool), r, TS,
                                   ConsistencyConfig(enabled=False))["track_jump"].any()


def test_a_range_that_steps_and_stays_is_no_segment() -> None:
    _, r = _track()
    r[60:] += 0.1  # a real step (another surface), never back: not an out-and-back segment
    assert not range_jump_segments(r, TS, jump_factor=8.0, min_jump=0.1, max_segment_s=1.5).any()
    r2 = r.copy()
    r2[30:40] = np.nan  # unmeasured frames do not make steps
    assert not range_jump_segments(r2, TS, jump_factor=8.0, min_jump=0.1, max_segment_s=1.5).any()


def test_settings_are_validated() -> None:
    with pytest.raises(InputError):
        RobustConfig(min_weight=0.0)
    with pytest.raises(InputError):
        RobustConfig(margin_frames=2)
    with pytest.raises(InputError):
        ConsistencyConfig(range_min_jump=0.0)
