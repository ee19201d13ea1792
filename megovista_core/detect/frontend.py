"""Ownership and tracking over a whole sequence of detections (the core of the detect stage).

:func:`track_and_assign` takes every MID frame's detections, whatever backend made them,
computes the ownership cues of each (:mod:`~megovista_core.detect.ownership`), links them
into tracks (:mod:`~megovista_core.detect.tracker`, :mod:`~megovista_core.detect.track_finalize`) and decides owner and handedness per
track. Input ownership is never read: a detection's ``owner`` is overwritten, and only an
ego-aware detector's ``wearer_prob`` — produced by a pipeline backend, not by the user's
file — enters as one cue among the others.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Sequence

import numpy as np

from megovista_core.camera.kannala_brandt import KannalaBrandt
from megovista_core.detect.detections import FrameDetections
from megovista_core.detect.ownership import (OnnxOwnershipClassifier, OwnershipParams, WristRangeProvider,
                                            compute_cues, wearer_log_odds)
from megovista_core.detect.track_finalize import TrackResult, finalize
from megovista_core.detect.tracker import DetectionFeatures, TrackerParams, associate
from megovista_core.params import Params


@dataclass(frozen=True, kw_only=True)
class FrontendParams(Params):
    """Ownership and tracking settings.

    Attributes:
        ownership: the wearer score's weights and geometry.
        tracker: the tracker's settings.
        min_score: detections below this score are dropped before tracking.
        ownership_onnx: path of a learned ownership classifier replacing the hand-set score
            (see :class:`~megovista_core.detect.ownership.OnnxOwnershipClassifier`), or None.
    """

    ownership: OwnershipParams = field(default_factory=OwnershipParams)
    tracker: TrackerParams = field(default_factory=TrackerParams)
    min_score: float = 0.0
    ownership_onnx: str | None = None


def track_and_assign(frames: Sequence[FrameDetections], model: KannalaBrandt, fps: float,
                     params: FrontendParams = FrontendParams(),
                     wrist_range: WristRangeProvider | None = None) -> TrackResult:
    """Ownership cues, tracks, track-level handedness and owner for a sequence.

    Args:
        frames: per MID frame its detections, in order.
        model: the MID camera.
        fps: the recording's frame rate, Hz.
        params: settings.
        wrist_range: optional metric wrist-range provider (frame index, detection) -> (m, conf).

    Returns:
        The :class:`~megovista_core.detect.track_finalize.TrackResult`.
    """
    kept = [FrameDetections(fr.timestamp_ns, [h for h in fr.hands if h.score >= params.min_score])
            for fr in frames]
    flat = [(f, h) for f, fr in enumerate(kept) for h in fr.hands]
    cues = compute_cues(model, [h for _, h in flat], [f for f, _ in flat], params.ownership, wrist_range)
    if params.ownership_onnx:
        lo = OnnxOwnershipClassifier(params.ownership_onnx).log_odds(cues)
    else:
        lo = wearer_log_odds(cues, params.ownership)
    log_range = np.log(np.where(np.isfinite(cues.range_m) & (cues.range_m > 0), cues.range_m, np.nan))
    feats: list[DetectionFeatures] = []
    k = 0
    for fr in kept:
        n = len(fr.hands)
        feats.append(DetectionFeatures(log_range[k:k + n], lo[k:k + n], cues.forearm_mid[k:k + n]))
        k += n
    ids = associate(kept, feats, fps, params.tracker)
    return finalize(kept, ids, feats, fps, params.ownership, params.tracker)


__all__ = ["FrontendParams", "track_and_assign"]
