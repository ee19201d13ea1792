"""The QC worker's gates (DESIGN 6): what must hold before labels are published.

* **frozen fingers** — finger speed relative to the wrist below 0.02 mm/frame over a 1 s
  window while the hand is present (the audit's frozen signature,
  :func:`megovista_core.eval.audit.frozen_frames`, run on the labels), or the observed
  keypoints' below 0.01 px/frame (a stuck detector, which the optimised labels smooth over);
* **solver spikes** — an out-and-back jump (:func:`megovista_core.eval.audit.spike_frames`) or
  a frame whose optimiser residual exceeds 6× the episode median;
* **fitted scale** — the metric gauge checked by independent routes: the IMU's acceleration
  against the visual trajectory's (:mod:`megovista_core.qc.imu_scale`) and the head stage's
  stereo seed against its map; fails at ``|s − 1| > 0.02``;
* **coverage** — the fraction of frames with a head pose and, per hand, with a confident
  observation;
* **track jumps** — the observed keypoints jumping away and back within a second (a track on
  a bystander's hand or the other hand, a shifted skeleton; :mod:`megovista_core.qc.track_jumps`).

The hand gates (frozen fingers, solver spikes, track jumps) also say which frames of which
hand they flag (:attr:`GateResult.frames`), so the stage may mask those segments instead of
failing the episode (:mod:`megovista_core.qc.masking`).

Every gate returns a :class:`GateResult` whose ``detail`` names the failing frames (index
ranges and timestamps) and the values behind the verdict. Thresholds are parameters.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from megovista_core.eval.audit import AuditParams, finger_speed, frozen_frames, spike_frames, still_frames
from megovista_core.labels.hands_table import HandsTable
from megovista_core.qc.imu_scale import ScaleEstimate
from megovista_core.qc.track_jumps import jump_segments, stuck_runs
from megovista_core.params import Params, bad

BoolArray = NDArray[np.bool_]


@dataclass(frozen=True, kw_only=True)
class QcParams(Params):
    """Gate thresholds (DESIGN 6 defaults).

    Attributes:
        frozen_speed_mm_per_frame: finger speed (relative to the wrist) below which a window
            is frozen.
        frozen_keypoint_px_per_frame: the same on the observed MID keypoints (pixels): below
            it the detector repeated itself (a stuck detector).
        frozen_window_s: the window, seconds.
        max_frozen_frames: frozen frames tolerated (per episode, all hands).
        spike_factor: a step is large above this multiple of the joint's median step.
        spike_angle_deg: an out-and-back jump turns by more than this.
        residual_factor: a frame's optimiser residual above this multiple of the episode
            median is a spike.
        max_spike_frames: spike frames tolerated.
        max_scale_error: the fitted-scale gate fails at ``|s − 1|`` above this.
        max_seed_sigma: the stereo-seed route is inconclusive when its scale's standard error
            is above this (a quarter of ``max_scale_error``: a 2 % error shows at 4σ).
        min_head_coverage: fewest frames with a head pose (fraction).
        min_hand_coverage: fewest frames with a confident observation, per hand (fraction).
        max_listed_ranges: frame ranges listed in a gate's detail (the count is always given).
        frozen_run_min_s: a run of repeated observations (keypoint speed below
            ``frozen_keypoint_px_per_frame``) at least this long is frozen, whatever the window.
        jump_factor: a track jump is a step of the observations above this multiple of the
            track's median step ...
        jump_min_hand_fraction: ... and above this fraction of the hand's image extent.
        jump_max_segment_s: ... that comes back within this long.
        mask_hand_gates: mask the segments the hand gates flag (published with ``present = 0``)
            instead of failing the episode on them.
        mask_margin_s: a masked segment also covers this long before and after the flagged
            frames (the sequence optimiser's smoothing drags its neighbours).
        max_masked_fraction: the verdict fails when a hand's masked frames exceed this
            fraction of its present frames.
    """

    frozen_speed_mm_per_frame: float = 0.02
    frozen_keypoint_px_per_frame: float = 0.01
    frozen_window_s: float = 1.0
    max_frozen_frames: int = 0
    spike_factor: float = 6.0
    spike_angle_deg: float = 120.0
    residual_factor: float = 6.0
    max_spike_frames: int = 0
    max_scale_error: float = 0.02
    max_seed_sigma: float = 0.005
    min_head_coverage: float = 0.95
    min_hand_coverage: float = 0.5
    max_listed_ranges: int = 20
    frozen_run_min_s: float = 0.2
    jump_factor: float = 8.0
    jump_min_hand_fraction: float = 0.35
    jump_max_segment_s: float = 1.5
    mask_hand_gates: bool = True
    mask_margin_s: float = 0.4
    max_masked_fraction: float = 0.05

    def validate(self) -> None:
        for name in ("frozen_run_min_s", "jump_factor", "jump_max_segment_s"):
            if not getattr(self, name) > 0:
                raise bad(name, "must be positive")
        for name in ("mask_margin_s", "jump_min_hand_fraction"):
            if not getattr(self, name) >= 0:
                raise bad(name, "must be >= 0")
        if not 0 <= self.max_masked_fraction <= 1:
            raise bad("max_masked_fraction", "must be in [0, 1]")

    def audit_params(self) -> AuditParams:
        return AuditParams(frozen_speed_mm_per_frame=self.frozen_speed_mm_per_frame,
                           frozen_window_s=self.frozen_window_s, spike_factor=self.spike_factor,
                           spike_angle_deg=self.spike_angle_deg)


@dataclass
class GateResult:
    """One gate's verdict (an entry of ``qc.json``'s ``gates``).

    Attributes:
        name: gate name.
        value: the measured value the threshold applies to.
        threshold: the threshold.
        passed: the verdict.
        detail: JSON-ready: failing frames and the values behind the verdict.
        frames: a hand gate's flagged frames, side -> (T,) bool (not written; what the
            stage may mask).
        frame_values: side -> (T,) the measure behind each flagged frame (not written).
    """

    name: str
    value: float | None
    threshold: float
    passed: bool
    detail: dict[str, Any] = field(default_factory=dict)
    frames: dict[str, BoolArray] = field(default_factory=dict, repr=False)
    frame_values: dict[str, np.ndarray] = field(default_factory=dict, repr=False)

    def to_dict(self) -> dict[str, Any]:
        v = self.value
        if v is not None and not np.isfinite(v):
            v = None
        return {"name": self.name, "value": None if v is None else round(float(v), 6),
                "threshold": float(self.threshold), "passed": bool(self.passed),
                "detail": self.detail}


def frame_ranges(mask: BoolArray, timestamps_ns: NDArray[np.int64] | None = None,
                 limit: int | None = None) -> list[dict[str, list[int]]]:
    """Runs of True frames as ``{"frames": [first, last], "timestamps_ns": [t_first, t_last]}``.

    Args:
        mask: (T,) bool.
        timestamps_ns: (T,) timestamps (omitted from the output if None).
        limit: list at most this many runs (the first ones).
    """
    m = np.asarray(mask, bool)
    if not m.any():
        return []
    d = np.diff(np.concatenate([[0], m.astype(np.int8), [0]]))
    starts, stops = np.nonzero(d == 1)[0], np.nonzero(d == -1)[0] - 1
    out = []
    for a, b in list(zip(starts, stops))[:limit]:
        r: dict[str, list[int]] = {"frames": [int(a), int(b)]}
        if timestamps_ns is not None:
            r["timestamps_ns"] = [int(timestamps_ns[a]), int(timestamps_ns[b])]
        out.append(r)
    return out


def _speed(points: np.ndarray, present: BoolArray, scale: float = 1.0) -> np.ndarray:
    """(T,) mean finger speed relative to the wrist of the step into each frame, times
    ``scale`` (NaN where the step is not between two present frames)."""
    sp, ok = finger_speed(points, present)
    return np.where(ok, sp * scale, np.nan)


def _median(x: np.ndarray) -> float | None:
    return round(float(np.nanmedian(x)), 5) if np.isfinite(x).any() else None


def frozen_fingers_gate(hands: HandsTable, params: QcParams = QcParams(),
                        keypoints: dict[str, np.ndarray] | None = None) -> GateResult:
    """Frozen fingers on the labels (any frame space; speeds are relative to the wrist), and
    on the observations they were fitted to.

    A detector that is stuck repeats its keypoints exactly, while the optimiser's labels still
    drift a little (the wrist depth, the head's motion and the priors move them), so a stuck
    stretch is caught on the observations: their mean finger speed relative to the wrist
    below ``frozen_keypoint_px_per_frame`` over the window (a live detector's noise alone is
    tens of times that).

    Args:
        hands: the label hand table (``left``, ``right``), joints in metres.
        params: thresholds.
        keypoints: side -> (T, 21, 2) the observed MID keypoints (pixels; NaN where the hand
            was not observed) on the labels' frames, or None to check the labels only.

    Returns:
        value: frozen frames over all hands; threshold: ``max_frozen_frames``.
    """
    ap = params.audit_params()
    detail: dict[str, Any] = {"speed_threshold_mm_per_frame": params.frozen_speed_mm_per_frame,
                              "keypoint_threshold_px_per_frame": params.frozen_keypoint_px_per_frame,
                              "window_s": params.frozen_window_s, "hands": {}}
    total = 0
    flagged: dict[str, BoolArray] = {}
    measure: dict[str, np.ndarray] = {}
    for side in sorted(hands):
        tr = hands[side]
        present = tr.present & np.isfinite(tr.joints).all(axis=(1, 2))
        tr_ok = type(tr)(tr.timestamps_ns, present, np.nan_to_num(tr.joints), tr.confidence)
        fz = frozen_frames(tr_ok, ap) if len(tr_ok) else np.zeros(0, bool)
        sp = _speed(tr_ok.joints, present, 1e3)
        value = sp.copy()
        info: dict[str, Any] = {"frozen_label_frames": int(fz.sum())}
        kp = None if keypoints is None else keypoints.get(side)
        if kp is not None and len(kp) == len(tr):
            seen = np.isfinite(kp).all(axis=(1, 2))
            kp_ok = np.nan_to_num(kp)
            ks, kok = finger_speed(kp_ok, seen)
            fz_obs = still_frames(ks, kok, seen, tr.timestamps_ns, params.frozen_window_s,
                                  params.frozen_keypoint_px_per_frame) & present
            run, run_speed = stuck_runs(kp, tr.timestamps_ns, px_per_frame=params.frozen_keypoint_px_per_frame,
                                        min_s=params.frozen_run_min_s)
            fz_obs |= run & present
            value = np.where(fz_obs, np.where(np.isfinite(run_speed), run_speed, ks), value)
            info["frozen_observation_frames"] = int(fz_obs.sum())
            info["median_keypoint_speed_px_per_frame"] = _median(_speed(kp_ok, seen))
            fz = fz | fz_obs
        n = int(fz.sum())
        total += n
        ranges = frame_ranges(fz, tr.timestamps_ns, params.max_listed_ranges)
        for r in ranges:
            a, b = r["frames"]
            seg = sp[a + 1:b + 1]
            r["mean_finger_speed_mm_per_frame"] = (round(float(np.nanmean(seg)), 5)
                                                   if np.isfinite(seg).any() else None)
        detail["hands"][side] = {"frozen_frames": n, **info, "ranges": ranges,
                                 "median_finger_speed_mm_per_frame": _median(sp)}
        flagged[side], measure[side] = fz, value
    return GateResult("frozen_fingers", float(total), float(params.max_frozen_frames),
                      total <= params.max_frozen_frames, detail, flagged, measure)


def solver_spikes_gate(hands: HandsTable, residuals: dict[str, np.ndarray] | None = None,
                       params: QcParams = QcParams()) -> GateResult:
    """Out-and-back jumps in the labels, and frames whose optimiser residual is an outlier.

    Args:
        hands: the label hand table (world frame), joints in metres.
        residuals: side -> (T,) per-frame optimiser residuals on the same frames (NaN where
            none), e.g. :attr:`megovista_core.mano.optimise.result.HandSequence.residual`.
        params: thresholds.

    Returns:
        value: spike frames over all hands; threshold: ``max_spike_frames``.
    """
    ap = params.audit_params()
    detail: dict[str, Any] = {"spike_factor": params.spike_factor,
                              "spike_angle_deg": params.spike_angle_deg,
                              "residual_factor": params.residual_factor, "hands": {}}
    total = 0
    flagged: dict[str, BoolArray] = {}
    measure: dict[str, np.ndarray] = {}
    for side in sorted(hands):
        tr = hands[side]
        present = tr.present & np.isfinite(tr.joints).all(axis=(1, 2))
        tr_ok = type(tr)(tr.timestamps_ns, present, np.nan_to_num(tr.joints), tr.confidence)
        jump = spike_frames(tr_ok, ap) & present if len(tr_ok) else np.zeros(0, bool)
        res_flag = np.zeros(len(tr), bool)
        ratio = np.full(len(tr), np.nan)
        info: dict[str, Any] = {}
        if residuals is not None and side in residuals:
            r = np.asarray(residuals[side], dtype=np.float64)
            if r.shape != (len(tr),):
                raise ValueError(f"{side} residuals have shape {r.shape}, expected ({len(tr)},)")
            ok = np.isfinite(r) & present
            if ok.any():
                med = float(np.median(r[ok]))
                res_flag = ok & (r > params.residual_factor * med)
                if med > 0:
                    ratio = np.where(ok, r / med, np.nan)
                info = {"residual_median": round(med, 6),
                        "residual_max_ratio": round(float(np.max(r[ok]) / med), 4) if med > 0 else None}
        flagged_side = jump | res_flag
        if (jump & ~res_flag).any():
            ratio = np.where(jump & ~np.isfinite(ratio), params.spike_factor, ratio)
        n = int(flagged_side.sum())
        total += n
        detail["hands"][side] = {"spike_frames": n, "out_and_back": frame_ranges(jump, tr.timestamps_ns, params.max_listed_ranges),
                                 "residual": frame_ranges(res_flag, tr.timestamps_ns, params.max_listed_ranges),
                                 **info}
        flagged[side], measure[side] = flagged_side, ratio
    return GateResult("solver_spikes", float(total), float(params.max_spike_frames),
                      total <= params.max_spike_frames, detail, flagged, measure)


def track_jumps_gate(hands: HandsTable, keypoints: dict[str, np.ndarray],
                     params: QcParams = QcParams()) -> GateResult:
    """Segments where a hand's observations jumped away and came back
    (:func:`megovista_core.qc.track_jumps.jump_segments`) while the hand is published.

    Args:
        hands: the label hand table (for the frames and ``present``).
        keypoints: side -> (T, 21, 2) observed MID keypoints (NaN where not observed).
        params: thresholds.

    Returns:
        value: flagged frames over all hands; threshold: 0.
    """
    detail: dict[str, Any] = {"jump_factor": params.jump_factor,
                              "jump_min_hand_fraction": params.jump_min_hand_fraction,
                              "max_segment_s": params.jump_max_segment_s, "hands": {}}
    total = 0
    flagged: dict[str, BoolArray] = {}
    measure: dict[str, np.ndarray] = {}
    for side in sorted(hands):
        tr = hands[side]
        kp = keypoints.get(side)
        if kp is None or len(kp) != len(tr):
            continue
        fl, size = jump_segments(kp, tr.timestamps_ns, jump_factor=params.jump_factor,
                                 jump_min_hand_fraction=params.jump_min_hand_fraction,
                                 max_segment_s=params.jump_max_segment_s)
        fl &= tr.present
        total += int(fl.sum())
        ranges = frame_ranges(fl, tr.timestamps_ns, params.max_listed_ranges)
        for r in ranges:
            r["jump_px"] = round(float(np.nanmax(size[r["frames"][0]:r["frames"][1] + 1])), 2)
        detail["hands"][side] = {"jump_frames": int(fl.sum()), "ranges": ranges}
        flagged[side], measure[side] = fl, size
    return GateResult("track_jumps", float(total), 0.0, total == 0, detail, flagged, measure)


def fitted_scale_gate(imu: ScaleEstimate | None, seed_scale: float | None,
                      params: QcParams = QcParams(), seed_sigma: float | None = None) -> GateResult:
    """The metric gauge by independent routes.

    Args:
        imu: the IMU route's estimate (:func:`megovista_core.qc.imu_scale.estimate_imu_scale`),
            or None for a rig without an IMU.
        seed_scale: the head stage's stereo seed scale against its map (its summary's
            ``seed_scale``; ``s`` with the map ≈ s · seed), or None if not reported.
        params: thresholds.
        seed_sigma: that scale's standard error (``seed_scale_sigma``); above
            ``max_seed_sigma`` the route is inconclusive (None: taken as conclusive).

    Returns:
        value: the ``s`` of the conclusive route furthest from 1; threshold: ``max_scale_error``
        (on ``|s − 1|``). With no conclusive route the gate fails: the scale is unverified.
    """
    routes: dict[str, Any] = {}
    values: list[tuple[str, float]] = []
    if imu is not None:
        routes["imu"] = imu.to_dict()
        if imu.conclusive:
            values.append(("imu", float(imu.scale)))
    else:
        routes["imu"] = {"conclusive": False, "reason": "no IMU"}
    if seed_scale is not None and np.isfinite(seed_scale) and seed_scale > 0:
        route: dict[str, Any] = {"scale": round(float(seed_scale), 6), "conclusive": True}
        if seed_sigma is not None:
            route["sigma"] = round(float(seed_sigma), 6)
            if not (np.isfinite(seed_sigma) and seed_sigma <= params.max_seed_sigma):
                route.update(conclusive=False,
                             reason=f"uncertainty {seed_sigma:.4f} above {params.max_seed_sigma}")
        routes["stereo_seed"] = route
        if route["conclusive"]:
            values.append(("stereo_seed", float(seed_scale)))
    else:
        routes["stereo_seed"] = {"conclusive": False, "reason": "not reported"}
    detail: dict[str, Any] = {"routes": routes, "max_abs_error": params.max_scale_error}
    if not values:
        detail["reason"] = "no conclusive route: the metric scale is unverified"
        return GateResult("fitted_scale", None, params.max_scale_error, False, detail)
    name, s = max(values, key=lambda v: abs(v[1] - 1.0))
    failing = [n for n, v in values if abs(v - 1.0) > params.max_scale_error]
    detail["decisive_route"] = name
    detail["failing_routes"] = failing
    return GateResult("fitted_scale", s, params.max_scale_error, not failing, detail)


def coverage_gates(timestamps_ns: NDArray[np.int64], has_head_pose: BoolArray,
                   observed: dict[str, BoolArray], params: QcParams = QcParams(),
                   held_back: list[dict] | None = None) -> list[GateResult]:
    """Head-pose coverage and, per hand, the coverage of confident observations.

    Args:
        timestamps_ns: (T,) rig-frame timestamps.
        has_head_pose: (T,) frames with a head pose.
        observed: side -> (T,) frames with a confident observation of that hand
            (:attr:`megovista_core.mano.optimise.result.HandSequence.observed`).
        params: thresholds.
        held_back: the observations the mano stage refused (its ``convergence.segments``:
            ``side``, inclusive ``frames``, ``reason``); each hand's gate lists its own under
            ``held_back`` with their timestamps, so the missing frames say why they are missing.

    Returns:
        ``coverage_head`` and ``coverage_{side}`` for each side given.
    """
    T = len(timestamps_ns)
    out = []

    def gate(name: str, mask: BoolArray, threshold: float, what: str) -> GateResult:
        mask = np.asarray(mask, bool)
        if mask.shape != (T,):
            raise ValueError(f"{name}: mask has shape {mask.shape}, expected ({T},)")
        frac = float(mask.mean()) if T else 0.0
        missing = ~mask
        return GateResult(name, frac, threshold, frac >= threshold,
                          {"frames": T, "covered": int(mask.sum()), "what": what,
                           "missing_frames": int(missing.sum()),
                           "missing": frame_ranges(missing, timestamps_ns, params.max_listed_ranges)})

    out.append(gate("coverage_head", has_head_pose, params.min_head_coverage,
                    "frames with a head pose"))
    for side in sorted(observed):
        g = gate(f"coverage_{side}", observed[side], params.min_hand_coverage,
                 f"frames with a confident observation of the {side} hand")
        held = []
        for seg in held_back or []:
            a, b = (int(f) for f in seg["frames"])
            if seg.get("side") == side and 0 <= a <= b < T:
                held.append({"frames": [a, b], "timestamps_ns": [int(timestamps_ns[a]), int(timestamps_ns[b])],
                             "reason": str(seg.get("reason", ""))})
        g.detail["held_back_frames"] = sum(h["frames"][1] - h["frames"][0] + 1 for h in held)
        g.detail["held_back"] = held[:params.max_listed_ranges]
        out.append(g)
    return out
