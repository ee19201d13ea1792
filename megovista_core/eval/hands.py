"""Hand metrics of the protocol (DESIGN 5): PA-MPJPE-p, CT-p, EPE-P, jitter, detection P/R/F1.

Everything here works on one wearer hand at the rig frames (:class:`HandFrames`): the
reference already interpolated and carried into the MID camera frame, the predictions of the
label files, and which slots the audit and the head reference leave to be scored.

A slot (hand, frame) is *scored* when it is considered (not excluded), the reference hand is
present, and its wrist projects inside the MID image with a valid projection at an incidence
angle below 95° (the angle between the optical axis +z and the wrist's ray). On a scored slot
without a prediction the coverage-aware ("-p") metrics charge a placeholder:

* PA-MPJPE-p (mm): mean joint error after a per-frame Procrustes *similarity* of the 21
  predicted joints onto the reference; missing → the flat rest hand (mirrored in x for the
  left hand), aligned the same way;
* CT-p (mm): wrist error in the MID frame, unaligned; missing → a wrist at (0, 0, 0.5) m;
* EPE-P (px): mean 2D joint error in the MID fisheye image (joints whose reference projection
  is valid); missing → all 21 joints at the projection of (0, 0, 0.5) m;
* jitter (mm/frame²): reference-free, over predicted frames t with t−1, t, t+1 predicted:
  the mean over joints of ``‖p(t+1) − 2 p(t) + p(t−1)‖`` in the world frame;
* detection over considered slots: TP — scored, predicted, predicted wrist within 40 px of
  the reference wrist; FP — a prediction with no scored reference or too far from it; FN —
  a scored reference without a matching prediction (a far prediction counts FP and FN).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from megovista_core.camera.kannala_brandt import KannalaBrandt

Array = NDArray[np.float64]
BoolArray = NDArray[np.bool_]

# The flat rest hand, right, millimetres, joint order of DESIGN 4.5.
REST_HAND_RIGHT_MM = np.array([
    (0, 0, 0), (22, 18, -10), (54.2, 50.2, -16.9), (76.5, 72.5, -21.7), (95.4, 91.4, -25.7),
    (86, 24, 2), (125.7, 28.9, 2), (149.5, 31.8, 2), (170.4, 34.4, 2),
    (90, 4, 3), (135, 4, 3), (163, 4, 3), (186, 4, 3),
    (84, -14, 1), (125.7, -19.1, 1), (152.5, -22.4, 1), (174.3, -25.1, 1),
    (74, -31, -2), (105.9, -39.5, -2), (124.2, -44.5, -2), (142.6, -49.4, -2),
], dtype=np.float64)

PLACEHOLDER_WRIST_MID = np.array([0.0, 0.0, 0.5])


@dataclass(frozen=True)
class HandParams:
    """Thresholds of the hand metrics (DESIGN 5 defaults).

    Attributes:
        max_incidence_deg: a reference wrist at this angle from the optical axis or more is
            not visible.
        detection_radius_px: largest wrist distance of a true positive, MID pixels.
        placeholder_wrist_m: (3,) the CT-p / EPE-P placeholder point in the MID frame.
    """

    max_incidence_deg: float = 95.0
    detection_radius_px: float = 40.0
    placeholder_wrist_m: tuple[float, float, float] = (0.0, 0.0, 0.5)


def rest_hand(hand: str) -> Array:
    """The flat rest hand in metres, (21, 3); the left hand is the right mirrored in x."""
    j = REST_HAND_RIGHT_MM * 1e-3
    if hand == "left":
        j = j * np.array([-1.0, 1.0, 1.0])
    return j


def procrustes_errors(pred: Array, ref: Array) -> Array:
    """Per-frame Procrustes similarity of predictions onto references, then mean joint error.

    Args:
        pred: (K, J, 3) predicted joints, metres.
        ref: (K, J, 3) reference joints, metres.

    Returns:
        (K,) mean over joints of ``‖s R pred + t − ref‖``, metres. A prediction collapsed to
        a point is aligned to the reference centroid.
    """
    pred = np.asarray(pred, dtype=np.float64)
    ref = np.asarray(ref, dtype=np.float64)
    if len(pred) == 0:
        return np.zeros(0)
    mx, my = pred.mean(1, keepdims=True), ref.mean(1, keepdims=True)
    xc, yc = pred - mx, ref - my
    var_x = np.sum(xc**2, axis=(1, 2)) / pred.shape[1]
    cov = np.einsum("kni,knj->kij", yc, xc) / pred.shape[1]
    U, d, Vt = np.linalg.svd(cov)
    sign = np.sign(np.linalg.det(U) * np.linalg.det(Vt))
    S = np.ones((len(pred), 3))
    S[:, 2] = np.where(sign < 0, -1.0, 1.0)
    R = np.einsum("kij,kj,kjl->kil", U, S, Vt)
    ok = var_x > 1e-18
    s = np.where(ok, np.sum(d * S, axis=1) / np.where(ok, var_x, 1.0), 0.0)
    aligned = s[:, None, None] * np.einsum("kij,knj->kni", R, xc) + my
    return np.linalg.norm(aligned - ref, axis=2).mean(axis=1)


def visible(joints_mid: Array, present: BoolArray, camera: KannalaBrandt,
            max_incidence_deg: float = 95.0) -> BoolArray:
    """Slots whose wrist the MID camera could see.

    Args:
        joints_mid: (F, 21, 3) MID-frame joints, metres (NaN where absent).
        present: (F,) reference presence.
        camera: the MID camera.
        max_incidence_deg: strict upper bound on the wrist's angle from +z.

    Returns:
        (F,) present, valid projection, inside the image, incidence below the bound.
    """
    w = np.where(np.isfinite(joints_mid[:, 0]), joints_mid[:, 0], 0.0)
    uv, ok = camera.project(w)
    incidence = np.degrees(np.arctan2(np.hypot(w[:, 0], w[:, 1]), w[:, 2]))
    return (present & ok & camera.in_image(uv) & (incidence < max_incidence_deg)
            & np.isfinite(joints_mid[:, 0]).all(axis=1))


@dataclass
class HandFrames:
    """One wearer hand at the rig frames, ready to score.

    Attributes:
        hand: ``left`` or ``right``.
        considered: (F,) slots the audit left in and where the head reference places the
            hand in the MID frame.
        ref_present: (F,) the interpolated reference hand is present.
        ref_mid: (F, 21, 3) reference joints in the MID frame, metres (NaN where absent).
        pred_present: (F,) the label has a present, finite hand.
        pred_mid: (F, 21, 3) predicted joints in the MID frame, metres.
        pred_world: (F, 21, 3) predicted joints in the world frame, metres (None: no file).
        pred_world_present: (F,) presence in the world-frame labels (None: no file).
    """

    hand: str
    considered: BoolArray
    ref_present: BoolArray
    ref_mid: Array
    pred_present: BoolArray
    pred_mid: Array
    pred_world: Array | None = None
    pred_world_present: BoolArray | None = None


@dataclass
class HandSums:
    """Additive tallies of one or more hands (so hands pool exactly).

    Attributes:
        n_considered: slots considered.
        n_scored: scored slots.
        n_covered: scored slots with a prediction.
        pa_sum_m, ct_sum_m, epe_sum_px: sums of per-slot errors over scored slots.
        tp, fp, fn: detection counts.
        jitter_sum_m, jitter_n: sum and count of per-frame jitter values.
    """

    n_considered: int = 0
    n_scored: int = 0
    n_covered: int = 0
    pa_sum_m: float = 0.0
    ct_sum_m: float = 0.0
    epe_sum_px: float = 0.0
    tp: int = 0
    fp: int = 0
    fn: int = 0
    jitter_sum_m: float = 0.0
    jitter_n: int = 0

    def __add__(self, o: "HandSums") -> "HandSums":
        return HandSums(*(getattr(self, f) + getattr(o, f) for f in self.__dataclass_fields__))

    def summary(self) -> dict[str, float | int | None]:
        """The reported numbers (None where undefined)."""
        def ratio(a: float, b: float) -> float | None:
            return float(a / b) if b > 0 else None

        p = ratio(self.tp, self.tp + self.fp)
        r = ratio(self.tp, self.tp + self.fn)
        f1 = None if p is None or r is None or p + r == 0 else 2 * p * r / (p + r)
        if p is not None and r is not None and p + r == 0:
            f1 = 0.0
        return {
            "precision": p, "recall": r, "f1": f1,
            "pa_mpjpe_p_mm": None if self.n_scored == 0 else self.pa_sum_m / self.n_scored * 1e3,
            "ct_p_mm": None if self.n_scored == 0 else self.ct_sum_m / self.n_scored * 1e3,
            "epe_p_px": ratio(self.epe_sum_px, self.n_scored),
            "jitter_mm_per_frame2": (None if self.jitter_n == 0
                                     else self.jitter_sum_m / self.jitter_n * 1e3),
            "n_scored": self.n_scored, "n_considered": self.n_considered,
            "coverage": ratio(self.n_covered, self.n_scored),
            "tp": self.tp, "fp": self.fp, "fn": self.fn, "jitter_frames": self.jitter_n,
        }


def jitter_values(joints_world: Array, present: BoolArray) -> Array:
    """Per-frame jitter over frames whose neighbours are predicted too.

    Args:
        joints_world: (F, 21, 3) metres, consecutive rig frames.
        present: (F,) predicted.

    Returns:
        (K,) mean over joints of ``‖p(t+1) − 2p(t) + p(t−1)‖``, metres per frame².
    """
    if len(present) < 3:
        return np.zeros(0)
    ok = present[:-2] & present[1:-1] & present[2:]
    acc = joints_world[2:] - 2.0 * joints_world[1:-1] + joints_world[:-2]
    return np.linalg.norm(acc[ok], axis=2).mean(axis=1)


def _epe(pred_mid: Array, ref_mid: Array, camera: KannalaBrandt) -> Array:
    """(K,) mean 2D error over joints with a valid reference projection, pixels."""
    uv_r, ok_r = camera.project(ref_mid)
    uv_p, _ = camera.project(pred_mid)
    d = np.linalg.norm(uv_p - uv_r, axis=2)
    n = ok_r.sum(axis=1)
    return np.where(n > 0, np.sum(np.where(ok_r, d, 0.0), axis=1) / np.maximum(n, 1), 0.0)


def score_hand(frames: HandFrames, camera: KannalaBrandt,
               params: HandParams = HandParams()) -> HandSums:
    """Tally one hand's metrics.

    Args:
        frames: the hand at the rig frames.
        camera: the MID camera (the recording's calibration).
        params: thresholds.

    Returns:
        The additive tallies; :meth:`HandSums.summary` turns them into the report.
    """
    cons = frames.considered
    vis = visible(frames.ref_mid, frames.ref_present, camera, params.max_incidence_deg)
    scored = cons & vis
    pred = frames.pred_present & np.isfinite(frames.pred_mid).all(axis=(1, 2))
    idx = np.nonzero(scored)[0]
    ref = frames.ref_mid[idx]
    have = pred[idx]
    placeholder = np.asarray(params.placeholder_wrist_m, dtype=np.float64)

    pa_pred = np.where(have[:, None, None], np.nan_to_num(frames.pred_mid[idx]),
                       rest_hand(frames.hand)[None])
    pa = procrustes_errors(pa_pred, ref)
    wrist_pred = np.where(have[:, None], np.nan_to_num(frames.pred_mid[idx, 0]), placeholder)
    ct = np.linalg.norm(wrist_pred - ref[:, 0], axis=1)
    epe_pred = np.where(have[:, None, None], np.nan_to_num(frames.pred_mid[idx]),
                        np.broadcast_to(placeholder, (21, 3))[None])
    epe = _epe(epe_pred, ref, camera)

    # Detection over considered slots.
    uv_ref, _ = camera.project(np.nan_to_num(frames.ref_mid[:, 0]))
    uv_pred, ok_pred = camera.project(np.nan_to_num(frames.pred_mid[:, 0]))
    near = ok_pred & (np.linalg.norm(uv_pred - uv_ref, axis=1) <= params.detection_radius_px)
    tp = cons & scored & pred & near
    fp = cons & pred & ~(scored & near)
    fn = cons & scored & ~(pred & near)

    jit = np.zeros(0)
    if frames.pred_world is not None and frames.pred_world_present is not None:
        wp = frames.pred_world_present & np.isfinite(frames.pred_world).all(axis=(1, 2))
        jit = jitter_values(np.nan_to_num(frames.pred_world), wp)
    return HandSums(
        n_considered=int(cons.sum()), n_scored=int(len(idx)), n_covered=int(have.sum()),
        pa_sum_m=float(pa.sum()), ct_sum_m=float(ct.sum()), epe_sum_px=float(epe.sum()),
        tp=int(tp.sum()), fp=int(fp.sum()), fn=int(fn.sum()),
        jitter_sum_m=float(jit.sum()), jitter_n=int(len(jit)))


def score_hands(hands: dict[str, HandFrames], camera: KannalaBrandt,
                params: HandParams = HandParams()) -> dict[str, object]:
    """Both wearer hands, pooled and per hand.

    Returns:
        The pooled summary (:meth:`HandSums.summary`) with ``per_hand``: hand -> summary.
    """
    per = {h: score_hand(f, camera, params) for h, f in sorted(hands.items())}
    total = HandSums()
    for s in per.values():
        total = total + s
    out: dict[str, object] = dict(total.summary())
    out["per_hand"] = {h: s.summary() for h, s in per.items()}
    return out
