"""Masking (DESIGN 6): a hand gate may hold back a bad segment instead of failing the episode.

The hand gates (frozen fingers, solver spikes, track jumps) say which frames of which hand
they flag (:attr:`~megovista_core.qc.gates.GateResult.frames`). Each run of flagged frames,
widened by ``mask_margin_s`` on both sides (the sequence optimiser's smoothing drags the
neighbours of a bad stretch along) and limited to the frames where the hand is published,
becomes a :class:`MaskedSegment`: its frames are published with ``present = 0`` for that
hand, ``qc.json`` lists it under ``masked``, and the gate then counts only the flagged frames
left unmasked. The ``masked_share`` gate fails when a hand's masked frames exceed
``max_masked_fraction`` of its present frames. Fitted scale and head coverage are never
masked; the label formats (DESIGN 4.4) stay as they are.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from megovista_core.labels.hands_table import HandsTable, HandTrack
from megovista_core.qc.gates import GateResult, QcParams, frame_ranges

BoolArray = NDArray[np.bool_]
MASKABLE_GATES = ("frozen_fingers", "solver_spikes", "track_jumps")
# hands_mano.npz arrays per hand (DESIGN 4.4) that hold NaN where the hand is absent.
MANO_FRAME_ARRAYS = ("global_orient", "hand_pose", "transl")


@dataclass(frozen=True)
class MaskedSegment:
    """One held-back segment of one hand (an entry of ``qc.json``'s ``masked``).

    Attributes:
        hand: ``left`` or ``right``.
        first_frame, last_frame: rig-frame indices, inclusive (margin included).
        first_timestamp_ns, last_timestamp_ns: their timestamps.
        gate: the gate that flagged it.
        value: the gate's measure on the flagged frames (the largest).
    """

    hand: str
    first_frame: int
    last_frame: int
    first_timestamp_ns: int
    last_timestamp_ns: int
    gate: str
    value: float | None

    def to_dict(self) -> dict[str, Any]:
        v = None if self.value is None or not np.isfinite(self.value) else round(float(self.value), 6)
        return {"hand": self.hand, "first_timestamp_ns": int(self.first_timestamp_ns),
                "last_timestamp_ns": int(self.last_timestamp_ns), "gate": self.gate, "value": v,
                "frames": [int(self.first_frame), int(self.last_frame)]}


def _runs(mask: BoolArray) -> list[tuple[int, int]]:
    return [tuple(r["frames"]) for r in frame_ranges(mask)]  # type: ignore[misc]


def mask_hand_gates(gates: list[GateResult], present: dict[str, BoolArray], timestamps_ns: NDArray[np.int64],
                    params: QcParams = QcParams()) -> tuple[dict[str, BoolArray], list[MaskedSegment]]:
    """Mask what the hand gates flag; the gates are updated in place to count what is left.

    Args:
        gates: every gate of the episode (only :data:`MASKABLE_GATES` are touched).
        present: side -> (T,) frames where the hand is published.
        timestamps_ns: (T,) rig-frame timestamps.
        params: ``mask_margin_s`` (and the thresholds the gates ran with).

    Returns:
        (side -> (T,) masked frames, the masked segments in gate then frame order).
    """
    ts = np.asarray(timestamps_ns, dtype=np.int64)
    T = len(ts)
    period = float(np.median(np.diff(ts))) if T > 1 else 1e9 / 60.0
    margin = int(round(params.mask_margin_s * 1e9 / period))
    masks = {side: np.zeros(T, bool) for side in present}
    segments: list[MaskedSegment] = []
    for g in gates:
        if g.name not in MASKABLE_GATES or not g.frames:
            continue
        for side in sorted(g.frames):
            if side not in present:
                continue
            flags = np.asarray(g.frames[side], bool) & present[side]
            values = g.frame_values.get(side)
            for a, b in _runs(flags):
                lo, hi = max(0, a - margin), min(T - 1, b + margin)
                masks[side][lo:hi + 1] |= present[side][lo:hi + 1]
                v = values[a:b + 1] if values is not None else np.zeros(0)
                v = v[np.isfinite(v)]
                segments.append(MaskedSegment(side, lo, hi, int(ts[lo]), int(ts[hi]), g.name,
                                              float(v.max()) if len(v) else None))
    for g in gates:
        if g.name not in MASKABLE_GATES or not g.frames:
            continue
        left = {s: int((np.asarray(f, bool) & present.get(s, np.zeros(T, bool)) & ~masks.get(s, np.zeros(T, bool))).sum())
                for s, f in g.frames.items()}
        flagged = {s: int((np.asarray(f, bool) & present.get(s, np.zeros(T, bool))).sum()) for s, f in g.frames.items()}
        g.detail["masked"] = {"flagged_frames": flagged, "unmasked_frames": left}
        g.value = float(sum(left.values()))
        g.passed = g.value <= g.threshold
    return masks, segments


def masked_share_gate(masks: dict[str, BoolArray], present: dict[str, BoolArray],
                      segments: list[MaskedSegment], params: QcParams = QcParams()) -> GateResult:
    """Fails when a hand's masked share of its present frames exceeds ``max_masked_fraction``.

    Returns:
        value: the largest share over the hands; threshold: ``max_masked_fraction``.
    """
    hands: dict[str, Any] = {}
    worst = 0.0
    for side in sorted(present):
        n = int(np.sum(present[side]))
        m = int(np.sum(masks[side] & present[side]))
        share = m / n if n else 0.0
        worst = max(worst, share)
        hands[side] = {"present_frames": n, "masked_frames": m, "share": round(share, 6),
                       "segments": sum(1 for s in segments if s.hand == side)}
    return GateResult("masked_share", worst, params.max_masked_fraction, worst <= params.max_masked_fraction,
                      {"hands": hands, "margin_s": params.mask_margin_s})


def apply_masks(hands: HandsTable, masks: dict[str, BoolArray]) -> HandsTable:
    """The label table with masked frames absent (``present`` 0, confidence 0, no joints)."""
    out: HandsTable = {}
    for side, tr in hands.items():
        m = masks.get(side)
        if m is None or not m.any():
            out[side] = tr
            continue
        out[side] = HandTrack(tr.timestamps_ns, tr.present & ~m,
                              np.where(m[:, None, None], np.nan, tr.joints), np.where(m, 0.0, tr.confidence))
    return out


def mask_mano_arrays(arrays: dict[str, np.ndarray], masks: dict[str, BoolArray]) -> dict[str, np.ndarray]:
    """``hands_mano.npz``'s arrays with masked frames absent (``present`` False, NaN
    parameters, as the mano stage writes absent frames); order and dtypes kept."""
    out = dict(arrays)
    for side, m in masks.items():
        if not m.any() or f"{side}_present" not in out:
            continue
        out[f"{side}_present"] = np.asarray(out[f"{side}_present"], bool) & ~m
        for name in MANO_FRAME_ARRAYS:
            key = f"{side}_{name}"
            if key in out:
                a = np.array(out[key], copy=True)
                a[m] = np.nan
                out[key] = a
    return out
