"""Ownership — the wearer's hand or someone else's — decided by the pipeline from geometry.

Each detection gets cues (:class:`OwnershipCues`) from where it sits and how its arm runs
relative to the head-worn MID camera:

* **reach** — the wrist's range from the MID camera centre: from a depth provider (the depth
  stage's metric wrist range) when given, else from the hand's apparent size (palm PnP
  against the metric hand model, :mod:`megovista_core.mano.palm_pose`). A wearer's hands
  stay within arm's reach of the head (0.25–0.6 m); another person's are further (0.8–1.5 m
  across a table);
* **entry from below** — the wrist ray's component along the wearer's "down" in the MID
  frame: the wearer's hands come into view from the lower field;
* **forearm direction** — the hand's 3D orientation from the palm PnP (the mirror-ambiguous
  candidate settled by the fingers' range of motion, :mod:`megovista_core.mano.lifting`)
  gives the forearm's direction, opposite the fingers; a forearm's length along it puts the
  elbow, which for the wearer lies within an upper arm's length of one of the wearer's
  shoulders (their position in the MID frame is a parameter) and for anyone else far
  from both (``elbow_gap_m``). The same direction in the image, from the knuckles through
  the wrist towards the wearer's projected shoulders, is kept as ``forearm_cos``;
* an ego-aware detector's ``wearer_prob``, when its backend gives one.

They combine into a per-detection log-odds :func:`wearer_log_odds` (hand-set weights,
documented in :class:`OwnershipParams`); :func:`decide_track_owner` then decides per track
with a two-state Viterbi pass (turning into the wearer's costs far more than the reverse),
so a bystander's hand that comes close to, or touches, the wearer's keeps the owner its
track had on the way in. A
learned classifier (:class:`OnnxOwnershipClassifier`) can replace the hand-set combination:
it maps the same cue vector to a probability.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Sequence

import numpy as np
from numpy.typing import NDArray

from megovista_core.camera.kannala_brandt import KannalaBrandt
from megovista_core.detect.detections import HandDetection
from megovista_core.errors import InputError
from megovista_core.mano.fit import RELAXED_DEG
from megovista_core.mano.lifting import lift_hand_pose
from megovista_core.mano.palm_pose import PALM_JOINTS, palm_poses
from megovista_core.mano.skeleton import rest_hand
from megovista_core.params import Params

Array = NDArray[np.float64]
# (frame index, detection) -> (wrist range m, confidence in (0, 1]) or None.
WristRangeProvider = Callable[[int, HandDetection], "tuple[float, float] | None"]
CUE_NAMES = ("range_m", "down", "forearm_cos", "elbow_gap_m", "detector_logit", "size_px")


@dataclass(frozen=True, kw_only=True)
class OwnershipParams(Params):
    """Weights and geometry of the wearer score (log-odds units).

    Attributes:
        reach_split_m: range where the reach cue is neutral (between the wearer's 0.6 m and a
            bystander's 0.8 m).
        reach_scale_m: range change per unit of log-odds.
        reach_clip: the reach cue's largest magnitude.
        w_down: weight of the lower-field cue (the wrist ray's ``down`` component − ``down_offset``).
        down_offset: neutral value of that component.
        w_forearm: weight of the image forearm-direction cosine.
        w_elbow: weight of the elbow cue, per ``elbow_scale_m`` of ``elbow_split_m − gap``.
        elbow_split_m: elbow-to-shoulder gap where the elbow cue is neutral.
        elbow_scale_m: its scale; elbow_clip: its largest magnitude.
        forearm_m, upper_arm_m: arm segment lengths, metres.
        w_detector: weight of an ego-aware detector's logit.
        bias: constant term.
        down_mid: the wearer's "down" in the MID frame (unit; MID pitched ~30° down).
        shoulders_mid: the wearer's shoulders in the MID frame, metres (left, right).
        switch_to_wearer: log-odds a track pays to change from other to wearer (Viterbi).
        switch_to_other: log-odds a track pays to change from wearer to other.
        frame_deadzone: per-frame log-odds within ±this count as no evidence in the track
            decision (the rest is shifted towards 0 by it).
        frame_clip: the track decision's per-frame evidence is at most this.
    """

    reach_split_m: float = 0.70
    reach_scale_m: float = 0.06
    reach_clip: float = 4.0
    w_down: float = 4.0
    down_offset: float = 0.55
    w_forearm: float = 0.5
    w_elbow: float = 1.0
    elbow_split_m: float = 0.18
    elbow_scale_m: float = 0.05
    elbow_clip: float = 4.0
    forearm_m: float = 0.26
    upper_arm_m: float = 0.29
    w_detector: float = 1.0
    bias: float = 0.0
    down_mid: tuple[float, float, float] = (0.0, 0.866, 0.5)
    shoulders_mid: tuple[tuple[float, float, float], tuple[float, float, float]] = (
        (-0.19, 0.23, 0.04), (0.19, 0.23, 0.04))
    switch_to_wearer: float = 60.0
    switch_to_other: float = 10.0
    frame_deadzone: float = 3.0
    frame_clip: float = 2.0


@dataclass
class OwnershipCues:
    """Cues of N detections (see the module docstring).

    Attributes:
        range_m: (N,) wrist range, metres (NaN: unknown).
        range_from_depth: (N,) the range came from the depth provider.
        down: (N,) wrist ray · down_mid.
        forearm_cos: (N,) cosine between the hand's image forearm direction and the direction
            towards the nearer of the wearer's projected shoulders (0 when undefined).
        elbow_gap_m: (N,) distance from the elbow (wrist + forearm along the hand's 3D
            forearm direction) to the nearer wearer shoulder, minus the upper arm's length
            (NaN when the palm pose failed).
        detector_logit: (N,) logit of the detector's ``wearer_prob`` (0 when absent).
        size_px: (N,) keypoint spread, pixels.
        forearm_mid: (N, 3) unit 3D forearm direction in the MID frame (NaN when unknown).
    """

    range_m: Array
    range_from_depth: NDArray[np.bool_]
    down: Array
    forearm_cos: Array
    elbow_gap_m: Array
    detector_logit: Array
    size_px: Array
    forearm_mid: Array = None  # type: ignore[assignment]

    def __post_init__(self) -> None:
        if self.forearm_mid is None:
            self.forearm_mid = np.full((len(self.range_m), 3), np.nan)

    def matrix(self) -> NDArray[np.float32]:
        """(N, 6) float32 feature matrix in :data:`CUE_NAMES` order (NaN range -> 0.7 m,
        NaN elbow gap -> 0.25 m)."""
        return np.stack([np.nan_to_num(self.range_m, nan=0.7), self.down, self.forearm_cos,
                         np.nan_to_num(self.elbow_gap_m, nan=0.25), self.detector_logit,
                         self.size_px], 1).astype(np.float32)


def _logit(p: float) -> float:
    p = min(max(p, 1e-4), 1 - 1e-4)
    return float(np.log(p / (1 - p)))


def compute_cues(model: KannalaBrandt, dets: Sequence[HandDetection], frame_index: Sequence[int],
                 params: OwnershipParams = OwnershipParams(),
                 wrist_range: WristRangeProvider | None = None) -> OwnershipCues:
    """Cues of a batch of detections.

    Args:
        model: the MID camera.
        dets: the detections.
        frame_index: (N,) MID frame index of each (for the range provider).
        params: geometry.
        wrist_range: optional metric range provider.
    """
    N = len(dets)
    if N == 0:
        z = np.zeros(0)
        return OwnershipCues(z, np.zeros(0, bool), z, z, z, z, z)
    kp = np.stack([d.keypoints for d in dets])
    wrist3 = np.full((N, 3), np.nan)
    fore3 = np.full((N, 3), np.nan)
    for side in ("left", "right"):
        sel = np.array([i for i, d in enumerate(dets) if d.handedness == side], dtype=np.int64)
        if len(sel) == 0:
            continue
        rest = rest_hand(side)
        pp = palm_poses(model, kp[sel], rest[PALM_JOINTS] - rest[0])
        _, cost = lift_hand_pose(model, kp[sel], pp.R, np.nan_to_num(pp.wrist), rest, side,
                                 np.radians(RELAXED_DEG))
        cost = np.where(np.isfinite(pp.rms_px), np.nan_to_num(cost, nan=np.inf), np.inf)
        best = np.argmin(cost, axis=1)
        ii = np.arange(len(sel))
        fdir = -(rest[9] - rest[0]) / np.linalg.norm(rest[9] - rest[0])
        wrist3[sel] = np.where(pp.ok[:, None], pp.wrist[ii, best], np.nan)
        fore3[sel] = np.einsum("nij,j->ni", pp.R[ii, best], fdir)
    rng = np.linalg.norm(wrist3, axis=1)
    from_depth = np.zeros(N, bool)
    if wrist_range is not None:
        for i, (d, f) in enumerate(zip(dets, frame_index)):
            got = wrist_range(int(f), d)
            if got is not None and np.isfinite(got[0]) and got[0] > 0:
                rng[i] = float(got[0])
                from_depth[i] = True
    rays, ok = model.unproject(kp[:, 0, :2])
    down = np.where(ok, rays @ np.asarray(params.down_mid, float), 0.0)
    # Forearm direction in the image: from the knuckles' centroid through the wrist.
    knuckles = kp[:, [5, 9, 13, 17], :2].mean(1)
    fa = kp[:, 0, :2] - knuckles
    fa_n = np.linalg.norm(fa, axis=1)
    best = np.full(N, -np.inf)
    for S in params.shoulders_mid:
        s_uv, s_ok = model.project(np.asarray(S, float))
        to_s = s_uv[None] - kp[:, 0, :2]
        n = np.linalg.norm(to_s, axis=1)
        cos = np.sum(fa * to_s, 1) / np.maximum(fa_n * n, 1e-9)
        best = np.maximum(best, np.where(s_ok & (n > 1e-6), cos, -np.inf))
    forearm = np.where(np.isfinite(best) & (fa_n > 1.0), best, 0.0)
    # The elbow, from the (depth-corrected) wrist along the 3D forearm direction.
    w3 = np.where(np.isfinite(rng)[:, None] & np.isfinite(wrist3),
                  wrist3 / np.maximum(np.linalg.norm(wrist3, axis=1, keepdims=True), 1e-9) * rng[:, None], np.nan)
    elbow = w3 + params.forearm_m * fore3
    sh = np.asarray(params.shoulders_mid, float)
    gap = np.min(np.linalg.norm(elbow[:, None] - sh[None], axis=2), axis=1) - params.upper_arm_m
    det_logit = np.array([_logit(d.wearer_prob) if d.wearer_prob is not None else 0.0 for d in dets])
    size = np.linalg.norm(kp[:, :, :2].max(1) - kp[:, :, :2].min(1), axis=1)
    return OwnershipCues(rng, from_depth, down, forearm, gap, det_logit, size, fore3)


def wearer_log_odds(cues: OwnershipCues, params: OwnershipParams = OwnershipParams()) -> Array:
    """(N,) hand-set wearer log-odds of each detection (positive: the wearer's)."""
    r = np.nan_to_num(cues.range_m, nan=params.reach_split_m)
    reach = np.clip((params.reach_split_m - r) / params.reach_scale_m, -params.reach_clip, params.reach_clip)
    gap = np.nan_to_num(cues.elbow_gap_m, nan=params.elbow_split_m)
    elbow = np.clip((params.elbow_split_m - gap) / params.elbow_scale_m, -params.elbow_clip, params.elbow_clip)
    return (params.bias + reach + params.w_down * (cues.down - params.down_offset)
            + params.w_forearm * cues.forearm_cos + params.w_elbow * elbow
            + params.w_detector * cues.detector_logit)


class OnnxOwnershipClassifier:
    """A learned ownership classifier (ONNX): input ``(N, 6)`` float32 cues in
    :data:`CUE_NAMES` order, first output ``(N,)`` or ``(N, 1)`` wearer probability.

    Raises:
        InputError: a missing or unloadable model, or a wrong output shape.
    """

    def __init__(self, path: str | Path) -> None:
        from megovista_core.detect.onnx_backend import open_session

        self.path = Path(path)
        self.session = open_session(path)
        self.input_name = self.session.get_inputs()[0].name

    def log_odds(self, cues: OwnershipCues) -> Array:
        x = cues.matrix()
        if len(x) == 0:
            return np.zeros(0)
        p = np.asarray(self.session.run(None, {self.input_name: x})[0], dtype=np.float64).reshape(-1)
        if p.shape != (len(x),):
            raise InputError(f"{self.path}: ownership output has {p.size} values for {len(x)} hands",
                             topic=str(self.path), rule="output (N,) or (N, 1) wearer probability")
        p = np.clip(p, 1e-4, 1 - 1e-4)
        return np.log(p / (1 - p))


def two_state_viterbi(evidence: Array, cost_up: float, cost_down: float, clip: float) -> NDArray[np.bool_]:
    """The most likely on/off sequence given per-frame log-odds of "on" (in time order).

    Args:
        evidence: (T,) per-frame log-odds for the "on" state.
        cost_up: cost of an off -> on change between consecutive frames.
        cost_down: cost of an on -> off change.
        clip: per-frame evidence is clipped to ±clip.

    Returns:
        (T,) True where the state is "on".
    """
    x = np.clip(np.asarray(evidence, dtype=np.float64), -clip, clip)
    T = len(x)
    if T == 0:
        return np.zeros(0, bool)
    cost = np.stack([0.5 * x, -0.5 * x], 1)          # state 0 = off, 1 = on
    acc = cost[0].copy()
    back = np.zeros((T, 2), dtype=np.int64)
    for t in range(1, T):
        from_off = np.array([acc[0], acc[0] + cost_up])     # into (off, on) from off
        from_on = np.array([acc[1] + cost_down, acc[1]])    # into (off, on) from on
        back[t] = np.where(from_off <= from_on, 0, 1)
        acc = np.minimum(from_off, from_on) + cost[t]
    s = int(np.argmin(acc))
    out = np.zeros(T, dtype=np.int64)
    for t in range(T - 1, -1, -1):
        out[t] = s
        s = int(back[t, s])
    return out.astype(bool)


def decide_track_owner(log_odds: Array, params: OwnershipParams = OwnershipParams()) -> NDArray[np.bool_]:
    """Owner along one track (time order): True where it is the wearer's.

    Per-frame evidence is ``sign(x) · clip(|x| − frame_deadzone, 0, frame_clip)``: frames
    of a track are far from independent, so ambiguous frames add nothing and no frame adds
    much. A change *to* the wearer mid-track costs ``switch_to_wearer``, far more than the
    way back (``switch_to_other``): a track that came in as someone else's does not become the
    wearer's because it spends a while where the wearer's hands are — the touching case —
    while a wearer track whose evidence turns against it lets go quickly. (A wrong label is
    worse than a missing one.)

    Args:
        log_odds: (T,) per-frame wearer log-odds.
        params: ``switch_to_wearer``, ``switch_to_other``, ``frame_deadzone``, ``frame_clip``.
    """
    x = np.asarray(log_odds, dtype=np.float64)
    e = np.sign(x) * np.clip(np.abs(x) - params.frame_deadzone, 0.0, params.frame_clip)
    return two_state_viterbi(e, params.switch_to_wearer, params.switch_to_other, params.frame_clip)


__all__ = ["CUE_NAMES", "OnnxOwnershipClassifier", "OwnershipCues", "OwnershipParams",
           "WristRangeProvider", "compute_cues", "decide_track_owner", "two_state_viterbi", "wearer_log_odds"]
