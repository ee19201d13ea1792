"""The reference's self-audit (DESIGN 5, the paper's shared screen), at the reference's rate.

Before anything is scored the solved hand reference is screened for the vendor solver's known
failure signatures; flagged frames are excluded from scoring and counted, nothing else is
excluded. Finger joints are taken relative to the wrist.

* **frozen**: the mean finger speed (mean over the 20 finger joints of ``‖Δ(j − wrist)‖``
  per frame) over a centred 1 s window is below 0.02 mm/frame; every frame of such a window
  is frozen (so a frozen stretch of at least 1 s is flagged whole, and a window that straddles
  moving frames is not);
* **spike**: a joint whose step into frame t and step out of it both exceed 6× that joint's
  episode-median step and point in opposite directions (angle > 120°) — fast but smooth
  motion never is one. Finger joints are screened relative to the wrist, the wrist itself in
  the mocap frame;
* **marker**: where fingertip marker positions are given, a fingertip (joints 4, 8, 12, 16,
  20) more than 40 mm from its marker.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from megovista_core.eval.association import median_period_ns
from megovista_core.labels.hands_table import HandTrack

Array = NDArray[np.float64]
BoolArray = NDArray[np.bool_]

FINGERTIPS = (4, 8, 12, 16, 20)
REASONS = ("frozen", "spike", "marker")


@dataclass(frozen=True)
class AuditParams:
    """Thresholds of the reference screen (paper / DESIGN 5 defaults).

    Attributes:
        frozen_speed_mm_per_frame: mean finger speed below which a window is frozen.
        frozen_window_s: length of the centred window, seconds.
        spike_factor: a step is large above this multiple of the joint's median step.
        spike_angle_deg: in and out steps point apart by more than this angle.
        marker_distance_mm: largest accepted fingertip-to-marker distance.
        spike_min_step_mm: a numerical floor under the spike test's large steps (a joint that
            does not move relative to the wrist has a zero median step, and rounding noise
            must not read as spikes); far below any mocap noise.
    """

    frozen_speed_mm_per_frame: float = 0.02
    frozen_window_s: float = 1.0
    spike_factor: float = 6.0
    spike_angle_deg: float = 120.0
    marker_distance_mm: float = 40.0
    spike_min_step_mm: float = 1e-3


@dataclass(frozen=True)
class FingertipMarkers:
    """Measured fingertip marker positions of one hand at the reference's timestamps.

    Attributes:
        timestamps_ns: (T,) int64, the same as the hand track's.
        positions: (T, 5, 3) metres, thumb to little finger; NaN where a marker is missing.
    """

    timestamps_ns: NDArray[np.int64]
    positions: Array


@dataclass(frozen=True)
class HandAudit:
    """Flags of one reference hand, per reference sample.

    Attributes:
        timestamps_ns: (T,) the reference's timestamps.
        frozen, spike, marker: (T,) bool, each reason.
    """

    timestamps_ns: NDArray[np.int64]
    frozen: BoolArray
    spike: BoolArray
    marker: BoolArray

    @property
    def excluded(self) -> BoolArray:
        """(T,) any reason."""
        return self.frozen | self.spike | self.marker

    def counts(self) -> dict[str, int]:
        """Reference samples flagged per reason and in total."""
        out = {r: int(getattr(self, r).sum()) for r in REASONS}
        out["excluded"] = int(self.excluded.sum())
        return out


def _window_mean(values: Array, valid: BoolArray, half: int) -> tuple[Array, BoolArray]:
    """Centred moving mean over ``2·half + 1`` samples of the valid values; a centre is
    usable when at least half of its window is valid."""
    v = np.where(valid, values, 0.0)
    cs = np.concatenate([[0.0], np.cumsum(v)])
    cn = np.concatenate([[0], np.cumsum(valid.astype(np.int64))])
    n = len(values)
    idx = np.arange(n)
    lo = np.clip(idx - half, 0, n)
    hi = np.clip(idx + half + 1, 0, n)
    cnt = cn[hi] - cn[lo]
    mean = np.where(cnt > 0, (cs[hi] - cs[lo]) / np.maximum(cnt, 1), np.inf)
    return mean, cnt * 2 >= (2 * half + 1)


def frozen_frames(track: HandTrack, params: AuditParams = AuditParams()) -> BoolArray:
    """Frames in a centred window whose mean finger speed is below the threshold.

    Args:
        track: the reference hand (joints (T, 21, 3) metres) at its own rate.
        params: thresholds.

    Returns:
        (T,) bool.
    """
    speed, step_ok = finger_speed(track.joints, track.present)
    return still_frames(np.nan_to_num(speed, nan=1e9, posinf=1e9) * 1e3, step_ok, track.present,
                        track.timestamps_ns, params.frozen_window_s, params.frozen_speed_mm_per_frame)


def finger_speed(points: Array, present: BoolArray) -> tuple[Array, BoolArray]:
    """Mean finger speed relative to the wrist, per step.

    Args:
        points: (T, 21, D) joints or keypoints (any unit), wrist first.
        present: (T,) which frames have them.

    Returns:
        (speed (T,): mean over the 20 finger joints of ``‖Δ(j − wrist)‖`` of the step from
        frame k−1 to k, in ``points``' unit, 0 at frame 0 and where a step is not between two
        present frames; step_ok (T,): the steps that are).
    """
    T = len(points)
    speed, step_ok = np.zeros(T), np.zeros(T, bool)
    if T >= 2:
        rel = points[:, 1:] - points[:, :1]
        step_ok[1:] = present[1:] & present[:-1]
        d = np.linalg.norm(rel[1:] - rel[:-1], axis=2).mean(axis=1)
        speed[1:] = np.where(step_ok[1:], d, 0.0)
    return speed, step_ok


def still_frames(speed: Array, step_ok: BoolArray, present: BoolArray, timestamps_ns: Array,
                 window_s: float, threshold: float) -> BoolArray:
    """Frames of a centred ``window_s`` window whose mean ``speed`` (over its valid steps) is
    below ``threshold``; every frame of such a window is marked, so a still stretch of at
    least one window is flagged whole. Returns (T,) bool (only ``present`` frames)."""
    T = len(speed)
    out = np.zeros(T, bool)
    if T < 2:
        return out
    win = max(1, int(round(window_s * 1e9 / median_period_ns(timestamps_ns))))
    half = win // 2
    mean, usable = _window_mean(speed, step_ok, half)
    centres = np.nonzero(usable & (mean < threshold))[0]
    if len(centres):
        # Dilate every still centre by its window: all frames of a still window are still.
        mark = np.zeros(T + 1, np.int64)
        np.add.at(mark, np.clip(centres - half, 0, T), 1)
        np.add.at(mark, np.clip(centres + half + 1, 0, T), -1)
        out = np.cumsum(mark[:T]) > 0
    return out & present


def spike_frames(track: HandTrack, params: AuditParams = AuditParams()) -> BoolArray:
    """Frames where some joint jumps out and back.

    Args:
        track: the reference hand at its own rate.
        params: thresholds.

    Returns:
        (T,) bool.
    """
    T = len(track)
    out = np.zeros(T, bool)
    if T < 3:
        return out
    J = track.joints.copy()
    J[:, 1:] -= J[:, :1]  # fingers relative to the wrist, the wrist itself absolute
    step = J[1:] - J[:-1]  # (T-1, 21, 3): step[k] from k to k+1
    step_ok = track.present[1:] & track.present[:-1]
    norm = np.linalg.norm(step, axis=2)  # (T-1, 21)
    if not step_ok.any():
        return out
    med = np.median(norm[step_ok], axis=0)  # (21,) per joint
    big = (norm > params.spike_factor * med[None, :]) & (norm * 1e3 > params.spike_min_step_mm)
    s_in, s_out = step[:-1], step[1:]  # into and out of frames 1..T-2
    n_in, n_out = norm[:-1], norm[1:]
    cos = np.sum(s_in * s_out, axis=2) / np.maximum(n_in * n_out, 1e-300)
    opposite = cos < np.cos(np.radians(params.spike_angle_deg))
    hit = big[:-1] & big[1:] & opposite & (step_ok[:-1] & step_ok[1:])[:, None]
    out[1:-1] = hit.any(axis=1)
    return out


def marker_frames(track: HandTrack, markers: FingertipMarkers | None,
                  params: AuditParams = AuditParams()) -> BoolArray:
    """Frames where a fingertip is further than the threshold from its marker.

    Args:
        track: the reference hand.
        markers: fingertip markers at the same timestamps, or None (nothing flagged).
        params: thresholds.

    Returns:
        (T,) bool.

    Raises:
        ValueError: markers on other timestamps than the track's.
    """
    out = np.zeros(len(track), bool)
    if markers is None:
        return out
    if not np.array_equal(np.asarray(markers.timestamps_ns), track.timestamps_ns):
        raise ValueError("fingertip markers must be on the hand reference's timestamps")
    tips = track.joints[:, list(FINGERTIPS)]
    d = np.linalg.norm(tips - np.asarray(markers.positions, dtype=np.float64), axis=2) * 1e3
    far = np.where(np.isfinite(d), d > params.marker_distance_mm, False)
    return far.any(axis=1) & track.present


def audit_hand(track: HandTrack, markers: FingertipMarkers | None = None,
               params: AuditParams = AuditParams()) -> HandAudit:
    """Run the three screens on one reference hand."""
    return HandAudit(track.timestamps_ns, frozen_frames(track, params),
                     spike_frames(track, params), marker_frames(track, markers, params))
