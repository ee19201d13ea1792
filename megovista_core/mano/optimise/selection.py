"""Observation selection before optimising (paper, Hand Reconstruction C).

Every frame of every hand is checked for detection confidence, depth validity and
dispersion, joint spread, bone-ratio consistency and left–right agreement. A failing check
removes the observation from the terms it would corrupt:

============================  =========================================================
check                         leaves
============================  =========================================================
detection (score, keypoints)  L_reproj, L_sdepth, L_pose (nothing was seen)
keypoint outlier (per joint)  that keypoint's L_reproj
joint spread                  L_reproj (collapsed or exploded keypoints)
bone ratio                    L_reproj and L_pose (2D and the regressor disagree)
depth validity / dispersion   L_sdepth
left–right agreement          all three, for the weaker of two hands claiming one place
============================  =========================================================

Keypoint outliers are found against the initialisation's projection after a weighted 2D
similarity fit (so the regressor's depth and hand-size errors do not count).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from megovista_core.camera.kannala_brandt import KannalaBrandt
from megovista_core.mano.layer import HandLayer
from megovista_core.mano.optimise.config import SelectionConfig
from megovista_core.mano.optimise.observations import (
    HandInit,
    HandObservations,
    SequenceObservations,
)
from megovista_core.mano.skeleton import OPENPOSE_PARENTS

Array = NDArray[np.float64]
BoolArray = NDArray[np.bool_]
CHECKS = ("detection", "spread", "bone_ratio", "depth_validity", "depth_dispersion",
          "depth_init", "depth_size", "depth_occluded", "left_right")
BONES = np.array([(int(OPENPOSE_PARENTS[j]), j) for j in range(1, 21)])
BONE_OF = {j: j - 1 for j in range(1, 21)}  # the bone ending at joint j (rows of BONES)
FINGERS = [[1, 2, 3, 4], [5, 6, 7, 8], [9, 10, 11, 12], [13, 14, 15, 16], [17, 18, 19, 20]]


@dataclass
class HandSelection:
    """What one hand's observations may constrain, per frame.

    Attributes:
        kp_weight: (T, 21) weight of each keypoint in L_reproj (0: unused).
        depth_weight: (T,) weight of the wrist range in L_sdepth (0: unused).
        range_m: (T,) the range L_sdepth compares the wrist with: the measured one, or where
            none was accepted, the one the hand's image size implies (NaN: none).
        size_range: (T,) ``range_m`` is the size-implied one (weight
            ``SelectionConfig.size_range_weight``).
        pose_weight: (T,) weight of the initialisation in L_pose (0: unused).
        observed: (T,) a confident observation: usable keypoints, or a usable range and
            initialisation.
        failed: check name (:data:`CHECKS`) -> (T,) frames where the hand was present and
            the check failed.
        outliers: (T, 21) keypoints rejected as outliers.
        init_mid_joints: (T, 21, 3) the initialisation's joints in the MID frame (NaN where
            invalid), metres.
        box_scale: (T,) ``sqrt(box area)``, pixels.
    """

    kp_weight: Array
    depth_weight: Array
    pose_weight: Array
    observed: BoolArray
    failed: dict[str, BoolArray] = field(default_factory=dict)
    outliers: BoolArray | None = None
    init_mid_joints: Array | None = None
    box_scale: Array | None = None
    range_m: Array | None = None
    size_range: BoolArray | None = None

    def counts(self) -> dict[str, int]:
        """Frames failing each check, keypoint outliers and observed frames."""
        out = {k: int(v.sum()) for k, v in self.failed.items()}
        out["keypoint_outliers"] = int(self.outliers.sum()) if self.outliers is not None else 0
        out["observed"] = int(self.observed.sum())
        out["size_ranges"] = int(self.size_range.sum()) if self.size_range is not None else 0
        return out


def similarity_2d(src: Array, dst: Array, w: Array) -> tuple[Array, Array, Array]:
    """Weighted 2D similarity ``dst ≈ s R src + t`` per frame (Umeyama).

    Args:
        src, dst: (T, J, 2). w: (T, J) non-negative weights.

    Returns:
        (s (T,), R (T, 2, 2), t (T, 2)); identity where the weights are degenerate.
    """
    W = w.sum(1)
    ok = W > 0
    Wn = np.where(ok, W, 1.0)
    ms = (w[..., None] * src).sum(1) / Wn[:, None]
    md = (w[..., None] * dst).sum(1) / Wn[:, None]
    xs, yd = src - ms[:, None], dst - md[:, None]
    var = (w * (xs ** 2).sum(-1)).sum(1) / Wn
    cov = np.einsum("tj,tja,tjb->tab", w, yd, xs) / Wn[:, None, None]
    U, d, Vt = np.linalg.svd(cov)
    sgn = np.sign(np.linalg.det(U) * np.linalg.det(Vt))
    sgn = np.where(sgn == 0, 1.0, sgn)
    S = np.stack([np.ones_like(sgn), sgn], -1)
    R = np.einsum("tab,tb,tbc->tac", U, S, Vt)
    good = ok & (var > 1e-12)
    s = np.where(good, (d * S).sum(-1) / np.where(good, var, 1.0), 1.0)
    R = np.where(good[:, None, None], R, np.eye(2))
    t = md - s[:, None] * np.einsum("tab,tb->ta", R, ms)
    t = np.where(good[:, None], t, 0.0)
    return s, R, t


def init_joints_mid(init: HandInit, layer: HandLayer) -> Array:
    """(T, 21, 3) the initialisation's MID-frame joints, NaN where it is invalid."""
    T = len(init)
    out = np.full((T, 21, 3), np.nan)
    idx = np.nonzero(init.valid)[0]
    if len(idx):
        out[idx] = layer.joints_numpy(init.global_orient[idx], init.hand_pose[idx], init.episode_betas,
                                      init.transl[idx])
    return out


def _local_prediction(x: Array, half: int) -> tuple[Array, Array]:
    """Each finite value predicted from its neighbours (not itself): a robust local quadratic
    over ``±half`` frames, and the neighbours' robust residual scale (NaN where fewer than 4
    neighbours are finite)."""
    T = len(x)
    pred = np.full(T, np.nan)
    scale = np.full(T, np.nan)
    for t in range(T):
        j = np.arange(max(0, t - half), min(T, t + half + 1))
        j = j[(j != t) & np.isfinite(x[j])]
        if len(j) < 4:
            continue
        u = (j - t).astype(np.float64)
        v = x[j]
        keep = np.ones(len(j), bool)
        for _ in range(2):
            deg = 2 if keep.sum() >= 5 else 1
            c = np.polyfit(u[keep], v[keep], deg)
            r = v - np.polyval(c, u)
            mad = 1.4826 * np.median(np.abs(r[keep])) + 1e-6
            keep = np.abs(r) <= 3.0 * mad + 1e-9
            if keep.sum() < 4:
                keep = np.ones(len(j), bool)
                break
        pred[t] = np.polyval(c, 0.0)
        scale[t] = mad
    return pred, scale


def _box_iou(a: Array, b: Array) -> Array:
    lo = np.maximum(a[:, :2], b[:, :2])
    hi = np.minimum(a[:, 2:], b[:, 2:])
    inter = np.prod(np.clip(hi - lo, 0, None), axis=1)
    area = lambda x: np.prod(np.clip(x[:, 2:] - x[:, :2], 0, None), axis=1)
    union = area(a) + area(b) - inter
    return np.where(union > 0, inter / np.where(union > 0, union, 1.0), 0.0)


def select_hand(obs: HandObservations, init: HandInit, camera: KannalaBrandt, layer: HandLayer,
                cfg: SelectionConfig) -> HandSelection:
    """The per-hand checks (all but left–right agreement, see :func:`select_observations`).

    Args:
        obs: one hand's observations. init: its initialisation (MID frame).
        camera: the MID camera. layer: the hand's layer. cfg: thresholds.

    Returns:
        The hand's selection.
    """
    T = len(obs)
    present = obs.present & np.isfinite(obs.keypoints).all(axis=(1, 2))
    kp_ok = present[:, None] & (obs.keypoint_conf >= cfg.min_keypoint_conf)
    box = obs.boxes
    side = np.clip(box[:, 2:] - box[:, :2], 0, None)
    area = side[:, 0] * side[:, 1]
    ext = np.nanmax(obs.keypoints, 1) - np.nanmin(obs.keypoints, 1)
    area = np.where(area > 1.0, area, np.prod(np.clip(ext, 1.0, None), axis=1))
    box_scale = np.sqrt(area)
    diag = np.hypot(*np.where(side.max(1, keepdims=True) > 1, side, np.clip(ext, 1, None)).T)

    # The initialisation's projection.
    J_init = init_joints_mid(init, layer)
    uv_init, ok_init = camera.project(np.nan_to_num(J_init))
    ok_init &= init.valid[:, None] & np.isfinite(J_init).all(-1)
    have_init = ok_init.sum(1) >= 5

    # Per-keypoint outliers against the similarity-aligned initialisation.
    outliers = np.zeros((T, 21), bool)
    w = (kp_ok & ok_init).astype(np.float64) * np.clip(obs.keypoint_conf, 0, 1)
    kp = np.nan_to_num(obs.keypoints)
    for _ in range(3):
        s, R, t = similarity_2d(uv_init, kp, w)
        pred = s[:, None, None] * np.einsum("tab,tjb->tja", R, uv_init) + t[:, None]
        err = np.linalg.norm(pred - kp, axis=-1) / diag[:, None]
        bad = err > cfg.outlier_box_fraction
        w = np.where(bad, 0.0, (kp_ok & ok_init) * np.clip(obs.keypoint_conf, 0, 1))
    outliers = bad & kp_ok & ok_init & have_init[:, None]
    usable = kp_ok & ~outliers
    n_usable = usable.sum(1)

    failed: dict[str, BoolArray] = {}
    detection = present & (obs.score >= cfg.min_score) & (n_usable >= cfg.min_keypoints)
    failed["detection"] = obs.present & ~detection

    # Joint spread: RMS distance of the usable keypoints from their centroid / box diagonal.
    wu = usable.astype(np.float64)
    n = np.maximum(wu.sum(1), 1)
    c = (wu[..., None] * kp).sum(1) / n[:, None]
    spread = np.sqrt((wu * ((kp - c[:, None]) ** 2).sum(-1)).sum(1) / n) / diag
    spread_ok = (spread >= cfg.spread_range[0]) & (spread <= cfg.spread_range[1])
    failed["spread"] = detection & ~spread_ok

    # Bone ratios: 2D bone lengths over the initialisation's projected ones, common scale removed.
    pa, ch = BONES[:, 0], BONES[:, 1]
    l_kp = np.linalg.norm(kp[:, ch] - kp[:, pa], axis=-1)
    l_in = np.linalg.norm(uv_init[:, ch] - uv_init[:, pa], axis=-1)
    bone_use = (usable[:, ch] & usable[:, pa] & ok_init[:, ch] & ok_init[:, pa]
                & (l_in > 0.04 * diag[:, None]) & (l_kp > 0))
    logr = np.where(bone_use, np.log(np.where(bone_use, l_kp, 1.0) / np.where(bone_use, l_in, 1.0)), np.nan)
    enough = bone_use.sum(1) >= 6
    med = np.nanmedian(np.where(enough[:, None], logr, 0.0), axis=1)
    dev = np.nanmedian(np.abs(np.where(enough[:, None], logr, 0.0) - med[:, None]), axis=1)
    # Proportions: each finger's length against its metacarpal, 2D over the init's projection
    # (a consistent distortion of most bones escapes the median test above).
    chain = []
    for f in FINGERS:
        meta = BONE_OF[f[0]]
        phal = [BONE_OF[j] for j in f[1:]]
        lk = l_kp[:, phal].sum(1) / np.maximum(l_kp[:, meta], 1e-9)
        li = l_in[:, phal].sum(1) / np.maximum(l_in[:, meta], 1e-9)
        use = bone_use[:, [meta, *phal]].all(1)
        chain.append(np.where(use, np.abs(np.log(np.maximum(lk, 1e-9) / np.maximum(li, 1e-9))), np.nan))
    chain = np.stack(chain, 1)
    n_chain = np.isfinite(chain).sum(1)
    prop = np.where(n_chain >= 3, np.nanmedian(np.where(n_chain[:, None] >= 3, chain, 0.0), axis=1), 0.0)
    bone_ok = (~enough | (dev <= cfg.bone_ratio_log_tol)) & (prop <= cfg.bone_ratio_log_tol)
    failed["bone_ratio"] = detection & ~bone_ok

    # Depth validity and dispersion.
    r = obs.wrist_range_m
    lo, hi = cfg.depth_range_m
    spread_d = obs.wrist_range_spread_m
    depth_valid = (detection & np.isfinite(r) & (r >= lo) & (r <= hi)
                   & (obs.wrist_range_conf >= cfg.min_depth_conf)
                   & (obs.wrist_valid_fraction >= cfg.min_valid_fraction)
                   & ~(np.isfinite(spread_d) & (spread_d > cfg.max_depth_spread_m)))
    failed["depth_validity"] = detection & np.isfinite(r) & ~depth_valid
    pred_r, scale_r = _local_prediction(np.where(depth_valid, r, np.nan), max(2, cfg.depth_window // 2))
    dev_r = np.abs(r - pred_r)
    tol_r = cfg.depth_max_dev_m + cfg.depth_mad_factor * np.nan_to_num(scale_r)
    consistent = ~np.isfinite(pred_r) | (dev_r <= tol_r)
    failed["depth_dispersion"] = depth_valid & ~consistent
    r_init = np.linalg.norm(np.nan_to_num(J_init[:, 0]), axis=1)
    agree = ~init.valid | (np.abs(r - r_init) <= cfg.depth_init_tolerance * np.maximum(r_init, 1e-6))
    failed["depth_init"] = depth_valid & consistent & ~agree
    depth_ok = depth_valid & consistent & agree
    size_ok, size_r = _range_fits_size(r, init.palm_range_m, depth_ok, cfg)
    failed["depth_size"] = depth_ok & ~size_ok
    depth_ok &= size_ok
    # Under another hand a range must also agree with the size frame by frame: the surface
    # measured may be the other hand's, for long enough to pass the running median.
    with np.errstate(invalid="ignore", divide="ignore"):
        fits = np.abs(np.log(r / size_r)) <= cfg.occluded_size_tolerance
    failed["depth_occluded"] = depth_ok & obs.wrist_range_occluded & ~fits
    depth_ok &= ~failed["depth_occluded"]

    reproj_ok = detection & spread_ok & bone_ok
    kp_weight = np.where(reproj_ok[:, None] & usable, np.clip(obs.keypoint_conf, 0, 1), 0.0)
    pose_ok = detection & bone_ok & init.valid
    # Where no range is accepted, the hand's image size may stand in for one (off by default,
    # see SelectionConfig.size_range_weight): otherwise the depth along the ray is held only by
    # how the fingers happen to fit.
    size_range = reproj_ok & ~depth_ok & np.isfinite(size_r) & (cfg.size_range_weight > 0)
    depth_weight = np.where(depth_ok, np.clip(obs.wrist_range_conf, 0, 1),
                            np.where(size_range, cfg.size_range_weight, 0.0))
    sel = HandSelection(kp_weight=kp_weight, depth_weight=depth_weight,
                        pose_weight=pose_ok.astype(np.float64),
                        observed=np.zeros(T, bool), failed=failed, outliers=outliers,
                        init_mid_joints=J_init, box_scale=box_scale,
                        range_m=np.where(depth_ok, r, np.where(size_range, size_r, np.nan)),
                        size_range=size_range)
    sel.failed["left_right"] = np.zeros(T, bool)
    _update_observed(sel, cfg)
    return sel


def _range_fits_size(r: Array, palm_r: Array, measured: BoolArray, cfg: SelectionConfig
                     ) -> tuple[BoolArray, Array]:
    """Whether each measured range agrees with the hand's image size, and the range that size
    implies at every frame.

    ``log(r / palm_r)`` is the hand's size over the mean hand's at every measured frame; its
    median over the track is the hand's own. The running median of the deviation from it over
    ``depth_size_window`` measured frames on each side must stay within
    ``depth_size_tolerance`` (see :class:`SelectionConfig`).

    Returns:
        (T,) agreement (True everywhere when the test is off or has fewer than
        ``depth_size_min_frames`` frames to go on), and (T,) ``palm_r`` at the hand's size
        (NaN where there is no palm range or no size).
    """
    ok = np.ones(len(r), bool)
    none = np.full(len(r), np.nan)
    has_palm = np.isfinite(palm_r) & (palm_r > 0)
    idx = np.flatnonzero(measured & has_palm)
    if cfg.depth_size_window == 0 or len(idx) < cfg.depth_size_min_frames:
        return ok, none
    dev = np.log(r[idx] / palm_r[idx])
    size = np.median(dev)
    ok[idx] = np.abs(_running_median(dev - size, cfg.depth_size_window)) <= cfg.depth_size_tolerance
    # The palm's range is noisy frame to frame (a few per cent at 800², ten at 256²): smoothed
    # the same way before it stands in for a measurement.
    have = np.flatnonzero(has_palm)
    implied = none.copy()
    implied[have] = np.exp(_running_median(np.log(palm_r[have]), cfg.depth_size_window) + size)
    return ok, implied


def _running_median(x: Array, k: int) -> Array:
    """The median of each value and its ``k`` neighbours on either side (ends held)."""
    padded = np.pad(x, k, mode="edge")
    return np.median(np.lib.stride_tricks.sliding_window_view(padded, 2 * k + 1), axis=1)


def _update_observed(sel: HandSelection, cfg: SelectionConfig) -> None:
    sel.observed = (((sel.kp_weight > 0).sum(1) >= cfg.min_keypoints)
                    | ((sel.depth_weight > 0) & (sel.pose_weight > 0)))


def drop_frames(sel: HandSelection, frames: BoolArray, check: str, cfg: SelectionConfig) -> None:
    """Remove ``frames`` of one hand from every term (keypoints, range, pose anchor), recorded
    as failing ``check`` (in place; for the segments found against the rest of the sequence)."""
    frames = np.asarray(frames, bool)
    prev = sel.failed.get(check)
    sel.failed[check] = frames.copy() if prev is None else prev | frames
    sel.kp_weight[frames] = 0.0
    sel.depth_weight[frames] = 0.0
    sel.pose_weight[frames] = 0.0
    _update_observed(sel, cfg)


def select_observations(obs: SequenceObservations, init: dict[str, HandInit],
                        camera: KannalaBrandt, layers: dict[str, HandLayer],
                        cfg: SelectionConfig) -> dict[str, HandSelection]:
    """Select both hands' observations, then resolve left–right disagreements.

    Two hands disagree at a frame when both are usable and their 2D wrists nearly coincide,
    their boxes overlap heavily, or their initialisations' wrists nearly coincide in 3D: one
    place claimed twice. The hand with the lower score loses the frame (both on a tie).

    Args:
        obs: both hands' observations. init: both hands' initialisations.
        camera: the MID camera. layers: side -> layer. cfg: thresholds.

    Returns:
        side -> selection.
    """
    sel = {side: select_hand(obs.hands[side], init[side], camera, layers[side], cfg)
           for side in ("left", "right")}
    L, R = obs.hands["left"], obs.hands["right"]
    sl, sr = sel["left"], sel["right"]
    both = (sl.kp_weight.sum(1) > 0) & (sr.kp_weight.sum(1) > 0)
    if not both.any():
        return sel
    diag = 0.5 * (np.hypot(*(L.boxes[:, 2:] - L.boxes[:, :2]).T)
                  + np.hypot(*(R.boxes[:, 2:] - R.boxes[:, :2]).T))
    d2 = np.linalg.norm(np.nan_to_num(L.keypoints[:, 0] - R.keypoints[:, 0]), axis=1)
    close2d = d2 < cfg.lr_min_wrist_box_fraction * np.maximum(diag, 1.0)
    overlap = _box_iou(L.boxes, R.boxes) > cfg.lr_max_iou
    wl, wr = sl.init_mid_joints[:, 0], sr.init_mid_joints[:, 0]
    d3 = np.linalg.norm(wl - wr, axis=1)
    close3d = np.isfinite(d3) & (d3 < cfg.lr_min_wrist_3d_m)
    conflict = both & (close2d | overlap | close3d)
    lose_l = conflict & (L.score <= R.score)
    lose_r = conflict & (R.score <= L.score)
    for s, lose in ((sl, lose_l), (sr, lose_r)):
        s.failed["left_right"] = lose
        s.kp_weight[lose] = 0.0
        s.depth_weight[lose] = 0.0
        s.pose_weight[lose] = 0.0
        _update_observed(s, cfg)
    return sel
