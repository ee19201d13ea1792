"""Observations judged against each other before the solve: inconsistent *segments*.

A detector that fails does so for a run of frames: it jumps to a bystander's hand or to the
wearer's other hand, or shifts the whole skeleton, and comes back a fraction of a second
later; the stereo wrist range measured at a wrong wrist pixel steps with it. Such a run is
consistent with itself — a per-frame check passes it, and its frames agree on a wrong hand —
so it pulls the solve, and through the one hand shape per episode (the shape pass) it pulls
the good frames too: a shifted skeleton whose range was measured on the background reads as a
larger hand further away, and every frame without a range of its own inherits that size.

Two tests, each on one hand's track alone:

* **the track's own motion** — the 2D keypoints jump away and back
  (:func:`megovista_core.qc.track_jumps.jump_segments`, the same test the QC gate applies to
  the published observations);
* **the stereo wrist range** — the depth stage's range (log, so a step is relative) jumps away
  by more than ``range_jump_factor`` × the track's median range step and
  ``range_min_jump`` and comes back within ``jump_max_segment_s`` (:func:`range_jump_segments`).

The sequence optimiser drops every observation of a segment (keypoints, range, pose anchor),
starts its frames from the good neighbours (the warm start interpolates across them) and lets
the frames go unpublished where the segment is longer than a fillable gap.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from megovista_core.params import Params, bad
from megovista_core.qc.track_jumps import jump_segments

BoolArray = NDArray[np.bool_]


@dataclass(frozen=True, kw_only=True)
class ConsistencyConfig(Params):
    """The segment step before the solve.

    Attributes:
        enabled: look for inconsistent segments.
        jump_factor: a 2D jump is a step of the hand's median keypoint above this multiple of
            the track's median step ...
        jump_min_hand_fraction: ... and above this fraction of the hand's image extent.
        jump_max_segment_s: the return must come within this long (2D and range).
        range_jump_factor: a range jump is a step of ``log(range)`` above this multiple of the
            track's median step ...
        range_min_jump: ... and above this relative step (0.1: 10 %).
        max_gap_frames: steps across at most this many frames without an observation count.
    """

    enabled: bool = True
    jump_factor: float = 8.0
    jump_min_hand_fraction: float = 0.35
    jump_max_segment_s: float = 1.5
    range_jump_factor: float = 8.0
    range_min_jump: float = 0.1
    max_gap_frames: int = 2

    def validate(self) -> None:
        for name in ("jump_factor", "jump_min_hand_fraction", "jump_max_segment_s",
                     "range_jump_factor", "range_min_jump"):
            if not getattr(self, name) > 0:
                raise bad(name, "must be > 0")
        if self.max_gap_frames < 0:
            raise bad("max_gap_frames", "must be >= 0")


def range_jump_segments(range_m: NDArray, timestamps_ns: NDArray[np.int64], *, jump_factor: float,
                        min_jump: float, max_segment_s: float, max_gap_frames: int = 2) -> BoolArray:
    """(T,) frames where the wrist range jumped away and back.

    A jump is a step of ``log(range)`` (between measured frames at most ``max_gap_frames``
    apart) above ``jump_factor`` × the median step and ``min_jump``; it is closed by the
    first later step of the opposite sign, at least half its size, within ``max_segment_s``
    (or by the range coming back to within half the jump of where it left). The frames from the
    jump to the one before the return are flagged.

    Args:
        range_m: (T,) ranges, metres; NaN where not measured.
        timestamps_ns: (T,) frame times.
    """
    r = np.asarray(range_m, dtype=np.float64)
    T = len(r)
    flags = np.zeros(T, bool)
    idx = np.nonzero(np.isfinite(r) & (r > 0))[0]
    if len(idx) < 3:
        return flags
    lr = np.log(r[idx])
    gap_ok = np.diff(idx) <= max_gap_frames + 1
    step = np.diff(lr)
    if not gap_ok.any():
        return flags
    med = float(np.median(np.abs(step[gap_ok])))
    thr = max(jump_factor * med, min_jump)
    period = float(np.median(np.diff(timestamps_ns))) if T > 1 else 1e9 / 30.0
    horizon = int(round(max_segment_s * 1e9 / period))
    i = 0
    n = len(step)
    while i < n:
        if not (gap_ok[i] and abs(step[i]) > thr):
            i += 1
            continue
        before, jump = lr[i], step[i]
        end = None
        for k in range(i + 1, n):
            if idx[k + 1] - idx[i + 1] > horizon:
                break
            back = gap_ok[k] and np.sign(step[k]) == -np.sign(jump) and abs(step[k]) >= 0.5 * abs(jump)
            if back or abs(lr[k + 1] - before) < 0.5 * abs(jump):
                end = k + 1
                break
        if end is None:
            i += 1
            continue
        flags[idx[i + 1]:idx[end]] = True
        i = end
    return flags


def inconsistent_frames(keypoints: NDArray, observed: BoolArray, range_m: NDArray,
                        timestamps_ns: NDArray[np.int64], cfg: ConsistencyConfig
                        ) -> dict[str, BoolArray]:
    """One hand's inconsistent segments, per test.

    Args:
        keypoints: (T, 21, 2) the observed MID keypoints, pixels. observed: (T,) frames the
            front end observed the hand in (its keypoints are judged there).
        range_m: (T,) the wrist ranges the solve would use (NaN where none).
        timestamps_ns: (T,) frame times.
        cfg: settings.

    Returns:
        ``{"track_jump": (T,), "range_jump": (T,)}`` flags (all False when disabled).
    """
    T = len(observed)
    none = {"track_jump": np.zeros(T, bool), "range_jump": np.zeros(T, bool)}
    if not cfg.enabled:
        return none
    kp = np.where(np.asarray(observed, bool)[:, None, None], keypoints, np.nan)
    jumps, _ = jump_segments(kp, timestamps_ns, jump_factor=cfg.jump_factor,
                             jump_min_hand_fraction=cfg.jump_min_hand_fraction,
                             max_segment_s=cfg.jump_max_segment_s, max_gap_frames=cfg.max_gap_frames)
    ranges = range_jump_segments(range_m, timestamps_ns, jump_factor=cfg.range_jump_factor,
                                 min_jump=cfg.range_min_jump, max_segment_s=cfg.jump_max_segment_s,
                                 max_gap_frames=cfg.max_gap_frames)
    return {"track_jump": jumps, "range_jump": ranges}


__all__ = ["ConsistencyConfig", "inconsistent_frames", "range_jump_segments"]
