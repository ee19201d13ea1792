"""A lightweight hand tracker: temporally stable identities across the sequence.

Frames are processed in order. Each live track predicts its 21 keypoints with a
constant-velocity model (damped across gaps); detections are assigned to tracks by the
Hungarian method on a cost made of the median predicted-keypoint distance (in box
diagonals: two hands whose wrists meet still differ in where their fingers point), the
apparent range ratio (:mod:`megovista_core.detect.ownership`'s reach, so a near and a far
hand that overlap in the image are not confused), disagreement with the track's handedness
so far, the turn of the hand's 3D forearm direction and the change of wearer evidence;
pairs beyond the gates start new tracks. A track ends after ``max_gap_s`` without a
detection. :mod:`megovista_core.detect.track_finalize` then repairs, splits and labels the
tracks (handedness, owner, gap filling, one wearer hand per side).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import numpy as np
from numpy.typing import NDArray
from scipy.optimize import linear_sum_assignment

from megovista_core.detect.detections import FrameDetections, HandDetection
from megovista_core.params import Params

Array = NDArray[np.float64]


@dataclass(frozen=True, kw_only=True)
class TrackerParams(Params):
    """Settings of the tracker.

    Attributes:
        max_gap_s: a track without detections for longer than this ends.
        gate_diag: largest median predicted-keypoint distance of a match, in box diagonals.
        gate_log_range: largest ``|log(range ratio)|`` of a match.
        w_range: cost per unit of ``|log(range ratio)|``.
        w_handedness: cost of a handedness disagreement, times the track's vote margin.
        velocity_damping: fraction of the velocity kept per frame when predicting across a gap.
        velocity_gain: weight of the newest measured velocity in the track's estimate.
        fill_gap_s: gaps up to this long between detections of one owner are interpolated.
        weak_handedness: a vote margin (|Σ±score| / Σscore) below this is weak.
        placed_handedness: when two wearer hands claim one side, the one lying on the free
            side of the other (a left hand left of the right one, in the image) takes that side
            if its vote margin is below this ...
        placed_separation: ... or, whatever its margin, if it lies on that side in at least
            ``placed_consistency`` of their shared frames, by a median of at least this many
            box diagonals (two hands apart, not one hand seen twice), and no third wearer
            hand holds the free side there. Ownership already judged both the wearer's; of
            the two cues left, where the hands are is the firmer one on head-worn footage
            (the network's handedness and the seen-from-behind chirality both flip for a hand
            turned palm up). 0: margins only.
        placed_consistency: see ``placed_separation``.
        one_track_per_wearer_hand: give all of the wearer's left-hand detections one track id
            and all right-hand ones another (the tracker's fragments are counted in the summary).
        w_forearm: cost per π of angle between the track's and the detection's 3D forearm
            direction (two hands that touch point different ways).
        w_owner: cost of a wearer log-odds difference of 10 (a touching bystander's hand
            looks less like the wearer's than the wearer's own does).
        handedness_evidence: log-odds one detection's handedness label carries (a 5 % flip
            rate is log(0.95 / 0.05) ≈ 2.9).
        handedness_switch_cost: log-odds a track pays to change handedness (split).
        spike_fraction: a detection further than this fraction of the box diagonal from its
            track's interpolation (nearest detections before and after) is moved off it.
        spike_window: the interpolation's detections lie within this many frames.
        min_wearer_frames: a track with fewer detections is never the wearer's (the
            wearer's hands are tracked; a flash — often a detection moved off a wearer track
            as a jump — is not).
        spike_turn_fraction: a smaller jump (beyond this fraction) counts when the forearm
            direction turns away (> 45°) from both bracketing detections (< 30° apart).
    """

    max_gap_s: float = 0.35
    gate_diag: float = 0.6
    gate_log_range: float = 0.7
    w_range: float = 0.6
    w_handedness: float = 0.3
    velocity_damping: float = 0.8
    velocity_gain: float = 0.6
    fill_gap_s: float = 0.25
    weak_handedness: float = 0.3
    placed_handedness: float = 0.7
    placed_separation: float = 0.5
    placed_consistency: float = 0.9
    one_track_per_wearer_hand: bool = True
    w_forearm: float = 0.8
    w_owner: float = 0.5
    handedness_evidence: float = 2.9
    handedness_switch_cost: float = 20.0
    spike_fraction: float = 0.15
    spike_window: int = 8
    spike_turn_fraction: float = 0.08
    min_wearer_frames: int = 3


@dataclass
class DetectionFeatures:
    """What the tracker uses of each detection besides its keypoints (per frame).

    Attributes:
        log_range: (n,) log of the range estimate, metres (NaN: unknown).
        log_odds: (n,) wearer log-odds.
        forearm: (n, 3) unit 3D forearm direction in the MID frame (NaN: unknown).
    """

    log_range: Array
    log_odds: Array
    forearm: Array


@dataclass
class _Track:
    tid: int
    last_frame: int
    keypoints: Array          # (21, 2) last keypoints, pixels
    velocity: Array           # (2,) pixels per frame
    diag: float
    log_range: float
    log_odds: float
    forearm: Array
    vote: float = 0.0
    weight: float = 0.0

    def predict(self, frame: int, damping: float) -> Array:
        """(21, 2) predicted keypoints at ``frame``."""
        k = frame - self.last_frame
        # Σ damping^i for i < k: a decaying velocity.
        gain = (1 - damping**k) / (1 - damping) if damping < 1 else float(k)
        return self.keypoints + gain * self.velocity


def _finite(x: float) -> bool:
    return bool(np.isfinite(x))


def match_cost(t: _Track, d: HandDetection, pred: Array, lr: float, lo: float, fa: Array,
               params: TrackerParams) -> float:
    """Cost of continuing track ``t`` with detection ``d`` (inf beyond the gates)."""
    scale = max(0.5 * (t.diag + d.diagonal), 8.0)
    # The whole hand's layout, not only the wrist: two hands whose wrists meet still differ
    # in where their fingers point.
    dist = float(np.median(np.linalg.norm(d.keypoints[:, :2] - pred, axis=1))) / scale
    if dist > params.gate_diag:
        return np.inf
    dr = abs(lr - t.log_range) if _finite(lr) and _finite(t.log_range) else 0.0
    if dr > params.gate_log_range:
        return np.inf
    margin = t.vote / t.weight if t.weight > 0 else 0.0
    sign = 1.0 if d.handedness == "right" else -1.0
    cost = dist + params.w_range * dr + params.w_handedness * max(0.0, -sign * margin)
    if np.all(np.isfinite(fa)) and np.all(np.isfinite(t.forearm)):
        cost += params.w_forearm * float(np.arccos(np.clip(fa @ t.forearm, -1.0, 1.0))) / np.pi
    if _finite(lo) and _finite(t.log_odds):
        cost += params.w_owner * min(abs(lo - t.log_odds) / 10.0, 1.0)
    return cost


def associate(frames: Sequence[FrameDetections], features: Sequence[DetectionFeatures], fps: float,
              params: TrackerParams = TrackerParams()) -> list[list[int]]:
    """Track ids for every detection.

    Args:
        frames: detections per frame, in order.
        features: per frame the detections' :class:`DetectionFeatures`.
        fps: frame rate, Hz.
        params: settings.

    Returns:
        Per frame, the track id of each detection.
    """
    max_gap = max(1, int(round(params.max_gap_s * fps)))
    live: list[_Track] = []
    ids: list[list[int]] = []
    next_id = 0
    for f, (fr, ft) in enumerate(zip(frames, features)):
        live = [t for t in live if f - t.last_frame <= max_gap]
        n = len(fr.hands)
        out = [-1] * n
        if n and live:
            C = np.full((len(live), n), np.inf)
            for a, t in enumerate(live):
                pred = t.predict(f, params.velocity_damping)
                for b, d in enumerate(fr.hands):
                    C[a, b] = match_cost(t, d, pred, float(ft.log_range[b]), float(ft.log_odds[b]),
                                         ft.forearm[b], params)
            finite = np.isfinite(C)
            if finite.any():
                r, c = linear_sum_assignment(np.where(finite, C, 1e6))
                for a, b in zip(r, c):
                    if finite[a, b]:
                        out[b] = live[a].tid
                        _update(live[a], f, fr.hands[b], ft, b, params)
        for b, d in enumerate(fr.hands):
            if out[b] < 0:
                t = _Track(next_id, f, d.keypoints[:, :2].copy(), np.zeros(2), d.diagonal,
                           float(ft.log_range[b]), float(np.clip(ft.log_odds[b], -10, 10)),
                           np.asarray(ft.forearm[b], float).copy())
                _vote(t, d)
                live.append(t)
                out[b] = next_id
                next_id += 1
        ids.append(out)
    return ids


def _vote(t: _Track, d: HandDetection) -> None:
    t.vote += d.score * (1.0 if d.handedness == "right" else -1.0)
    t.weight += d.score


def _ema(old: float, new: float, a: float) -> float:
    if not _finite(new):
        return old
    return new if not _finite(old) else (1 - a) * old + a * new


def _update(t: _Track, f: int, d: HandDetection, ft: DetectionFeatures, b: int, params: TrackerParams) -> None:
    k = max(f - t.last_frame, 1)
    v = np.median(d.keypoints[:, :2] - t.keypoints, axis=0) / k
    t.velocity = (1.0 - params.velocity_gain) * t.velocity + params.velocity_gain * v
    t.keypoints = d.keypoints[:, :2].copy()
    t.diag = 0.7 * t.diag + 0.3 * d.diagonal
    t.log_range = _ema(t.log_range, float(ft.log_range[b]), 0.3)
    t.log_odds = _ema(t.log_odds, float(np.clip(ft.log_odds[b], -10, 10)), 0.2)
    fa = np.asarray(ft.forearm[b], float)
    if np.all(np.isfinite(fa)):
        if np.all(np.isfinite(t.forearm)):
            m = 0.7 * t.forearm + 0.3 * fa
            t.forearm = m / max(float(np.linalg.norm(m)), 1e-9)
        else:
            t.forearm = fa.copy()
    t.last_frame = f
    _vote(t, d)


__all__ = ["DetectionFeatures", "TrackerParams", "associate", "match_cost"]
