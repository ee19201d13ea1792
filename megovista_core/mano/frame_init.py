"""Per-frame MANO initialisation of the wearer's hands in the MID camera frame.

The input the sequence optimiser starts from (the paper's per-frame regressor stage). For
each frame and wearer hand of ``hands/tracks.jsonl``: palm PnP against the hand model gives
the wrist and the hand's rotation (:mod:`~megovista_core.mano.palm_pose`), each finger is
lifted from its keypoints with its depth ambiguities resolved by the range of motion
(:mod:`~megovista_core.mano.lifting`), and the articulated fit refines pose and shape
against the keypoints (:mod:`~megovista_core.mano.fit`). Where the depth stage measured the
wrist's range (``depth/hands.csv``, DESIGN 4.4) it constrains the wrist depth and the hand's
size; elsewhere the depth comes from the hand model's metric size.

This is a library function: the depth stage runs after detect, so the ``mano`` stage calls
:func:`init_frames` first. Output conventions: ``global_orient``/``hand_pose`` axis-angle
(MANO layout, ``hand_pose`` 45 values), ``betas`` 10, ``transl`` metres, all in the MID
camera frame, i.e. ``layer(global_orient, hand_pose, betas, transl).joints`` are MID-frame
joints; ``valid`` marks frames with an accepted fit; ``residual_px`` is its RMS keypoint
residual.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Mapping, Sequence

import numpy as np
import torch
from numpy.typing import NDArray
from threadpoolctl import threadpool_limits

from megovista_core.camera.rig import RigCalibration
from megovista_core.detect.detections import FrameDetections
from megovista_core.mano.anatomy import joint_axes
from megovista_core.mano.fit import RELAXED_DEG, FitParams, fit_hands
from megovista_core.mano.layer import NUM_BETAS, HandLayer, builtin_hand_layer
from megovista_core.mano.lifting import lift_hand_pose
from megovista_core.mano.optimise.observations import HandInit
from megovista_core.mano.palm_pose import PALM_JOINTS, palm_poses
from megovista_core.mano.skeleton import OPENPOSE_FROM_MANO21
from megovista_core.params import Params, bad

Array = NDArray[np.float64]
RANGE_NONE, RANGE_SIZE, RANGE_DEPTH = 0, 1, 2


@dataclass
class WristRanges:
    """Wrist ranges per (timestamp, track), as the depth stage measured them.

    Attributes:
        table: (timestamp_ns, track) -> (range_m, confidence).
    """

    table: dict[tuple[int, int], tuple[float, float]] = field(default_factory=dict)

    def get(self, timestamp_ns: int, track: int) -> tuple[float, float] | None:
        return self.table.get((int(timestamp_ns), int(track)))

    @staticmethod
    def read_csv(path: str | Path) -> "WristRanges":
        """Read the depth stage's ``hands.csv`` (:func:`megovista_core.depth.stage.read_wrist_ranges`)."""
        from megovista_core.depth.stage import read_wrist_ranges

        return WristRanges(read_wrist_ranges(path))


@dataclass(frozen=True, kw_only=True)
class InitParams(Params):
    """Settings of the per-frame initialisation.

    Attributes:
        fit: the articulated fit's settings.
        min_keypoints: keypoints with confidence ≥ ``keypoint_conf`` a hand needs.
        keypoint_conf: the confidence that counts a keypoint as seen.
        max_residual_fraction: a fit whose median keypoint residual exceeds this fraction of
            the hand's keypoint spread is rejected (``valid`` False).
        use_filled: also initialise hands the tracker interpolated.
        retry: refit rejected hands once from more starts (relaxed fingers too) with twice
            the iterations.
        threads: torch (intra-op) and BLAS threads of the fits (0: leave them as they are).
            Thousands of small fits: a second thread only adds synchronisation (12 s, 400²
            episode: 26 s CPU with one, 34 s with two).
    """

    fit: FitParams = field(default_factory=FitParams)
    min_keypoints: int = 8
    keypoint_conf: float = 0.1
    max_residual_fraction: float = 0.06
    use_filled: bool = True
    retry: bool = True
    threads: int = 1

    def validate(self) -> None:
        if self.threads < 0:
            raise bad("threads", "must be >= 0 (0: leave them as they are)")


def _empty(side: str, ts: NDArray[np.int64], source: str) -> HandInit:
    T = len(ts)
    return HandInit(np.zeros((T, 3)), np.zeros((T, 45)), np.zeros((T, NUM_BETAS)), np.zeros((T, 3)),
                    np.zeros(T, bool), side=side, timestamps_ns=ts, joints=np.full((T, 21, 3), np.nan),
                    residual_px=np.full(T, np.nan), track=np.full(T, -1, np.int64),
                    range_source=np.zeros(T, np.int8), filled=np.zeros(T, bool), source=source,
                    palm_range_m=np.full(T, np.nan))


def init_frames(tracks: Sequence[FrameDetections], wrist_ranges: WristRanges | Mapping | None,
                calibration: RigCalibration, layers: Mapping[str, HandLayer] | None = None,
                params: InitParams = InitParams()) -> dict[str, HandInit]:
    """Per-frame MANO parameters of the wearer's hands in the MID frame.

    Args:
        tracks: ``hands/tracks.jsonl`` as read by
            :func:`~megovista_core.detect.detections.read_tracks` (one entry per MID frame).
        wrist_ranges: the depth stage's ranges (:class:`WristRanges`, or a mapping
            ``(timestamp_ns, track) -> (range_m, confidence)``), or None.
        calibration: the rig calibration (its MID camera).
        layers: ``{"left": layer, "right": layer}``; default the built-in skeleton.
        params: settings.

    Returns:
        ``{"left": HandInit, "right": HandInit}``.

    The fits run with ``params.threads`` torch and BLAS threads (see :class:`InitParams`).
    """
    old = torch.get_num_threads()
    if params.threads > 0:
        torch.set_num_threads(params.threads)
    try:
        with threadpool_limits(params.threads if params.threads > 0 else None):
            return _init_frames(tracks, wrist_ranges, calibration, layers, params)
    finally:
        torch.set_num_threads(old)


def _init_frames(tracks: Sequence[FrameDetections], wrist_ranges: WristRanges | Mapping | None,
                 calibration: RigCalibration, layers: Mapping[str, HandLayer] | None = None,
                 params: InitParams = InitParams()) -> dict[str, HandInit]:
    """The body of :func:`init_frames`."""
    model = calibration.mid.model
    ts = np.array([fr.timestamp_ns for fr in tracks], dtype=np.int64)
    layers = dict(layers or {})
    ranges = wrist_ranges.table if isinstance(wrist_ranges, WristRanges) else (wrist_ranges or {})
    out: dict[str, HandInit] = {}
    for side in ("left", "right"):
        layer = layers.get(side) or builtin_hand_layer(side)
        res = _empty(side, ts, layer.source)
        pick: list[tuple[int, object]] = []
        for f, fr in enumerate(tracks):
            for h in fr.hands:
                if h.owner == "wearer" and h.handedness == side and (params.use_filled or not h.filled):
                    pick.append((f, h))
                    break
        if not pick:
            out[side] = res
            continue
        fidx = np.array([f for f, _ in pick])
        kp = np.stack([h.keypoints for _, h in pick])                      # type: ignore[attr-defined]
        seen = (kp[:, :, 2] >= params.keypoint_conf).sum(1)
        enough = seen >= params.min_keypoints
        rest_op = layer.rest_joints()[0].detach().cpu().numpy().astype(np.float64)[OPENPOSE_FROM_MANO21]
        pp = palm_poses(model, kp, rest_op[PALM_JOINTS] - rest_op[0], min_conf=params.keypoint_conf)
        use = enough & pp.ok
        r = np.full(len(pick), np.nan)
        c = np.ones(len(pick))
        for i, (f, h) in enumerate(pick):
            got = ranges.get((int(ts[f]), int(h.track)))                    # type: ignore[attr-defined]
            if got is not None:
                r[i], c[i] = got
        idx = np.nonzero(use)[0]
        if len(idx):
            # Scale the palm candidates to the measured range where there is one (PnP depth
            # comes from the mean hand size; the fit then settles size and depth together).
            W = pp.wrist[idx].copy()
            known = np.isfinite(r[idx])
            norm = np.linalg.norm(W, axis=2)
            res.palm_range_m[fidx[idx]] = norm[:, 0]   # the best candidate's, at the mean size
            W[known] *= (r[idx][known][:, None] / np.maximum(norm[known], 1e-9))[:, :, None]
            pose0, _ = lift_hand_pose(model, kp[idx], pp.R[idx], W, rest_op, side, np.radians(RELAXED_DEG),
                                      params.fit.w_rom, params.fit.w_prior, params.fit.prior_sigma_deg)
            fit = fit_hands(layer, model, kp[idx], pp.R[idx], W, r[idx], c[idx], params.fit, pose_init=pose0)
            spread = np.linalg.norm(kp[idx, :, :2].max(1) - kp[idx, :, :2].min(1), axis=1)
            ok = fit.median_residual_px <= params.max_residual_fraction * np.maximum(spread, 1.0)
            ok &= np.all(np.isfinite(fit.joints), axis=(1, 2))
            if params.retry and (~ok).any():
                # A second chance for the rejected: relaxed starts beside the lifted ones, and
                # twice the iterations.
                bad = np.nonzero(~ok)[0]
                K = pp.R.shape[1]
                relaxed = np.broadcast_to(np.einsum("kj,kji->ki", np.radians(RELAXED_DEG),
                                                    joint_axes(side)).reshape(45), (len(bad), K, 45))
                again = fit_hands(layer, model, kp[idx][bad], np.concatenate([pp.R[idx][bad]] * 2, 1),
                                  np.concatenate([W[bad]] * 2, 1), r[idx][bad], c[idx][bad],
                                  replace(params.fit, iterations=2 * params.fit.iterations),
                                  pose_init=np.concatenate([pose0[bad], relaxed], 1))
                better = again.objective < fit.objective[bad]
                for name in ("global_orient", "hand_pose", "betas", "transl", "joints", "residual_px",
                             "objective", "median_residual_px"):
                    getattr(fit, name)[bad[better]] = getattr(again, name)[better]
                ok = fit.median_residual_px <= params.max_residual_fraction * np.maximum(spread, 1.0)
                ok &= np.all(np.isfinite(fit.joints), axis=(1, 2))
            rows = fidx[idx]
            res.valid[rows] = ok
            res.global_orient[rows] = fit.global_orient
            res.hand_pose[rows] = fit.hand_pose
            res.betas[rows] = fit.betas
            res.transl[rows] = fit.transl
            res.joints[rows] = np.where(ok[:, None, None], fit.joints, np.nan)
            res.residual_px[rows] = fit.residual_px
            res.range_source[rows] = np.where(known, RANGE_DEPTH, RANGE_SIZE)
        res.track[fidx] = [int(h.track) for _, h in pick]                   # type: ignore[attr-defined]
        res.filled[fidx] = [bool(h.filled) for _, h in pick]               # type: ignore[attr-defined]
        out[side] = replace(res)  # constructed again: the filled arrays are checked (finite, shapes)
    return out


__all__ = ["HandInit", "InitParams", "RANGE_DEPTH", "RANGE_NONE", "RANGE_SIZE",
           "WristRanges", "init_frames"]
