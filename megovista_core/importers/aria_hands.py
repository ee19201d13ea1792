"""Project Aria's on-device hand tracking as external detections (DESIGN 4.2).

Aria reports, per hand, a confidence and 21 landmarks in the device frame (metres) in its own
order: fingertips 0–4 (thumb … pinky), wrist 5, thumb intermediate 6 and distal 7, then
proximal, intermediate and distal joints of index 8–10, middle 11–13, ring 14–16 and pinky
17–19, and the palm centre 20. The contract's order (DESIGN 4.5) is wrist, thumb CMC, MCP, IP,
tip, then MCP, PIP, DIP, tip per finger. Aria's thumb *intermediate* is the MCP (≈ 74 mm from
the wrist on the clip, like the rest hand's 76 mm) and its *distal* the IP; a finger's
proximal/intermediate/distal are MCP/PIP/DIP. Aria has **no thumb CMC** (and the contract no
palm centre): that keypoint is written with confidence 0 at 40 % of the way from the wrist to
the thumb MCP (the rest hand's proportion) — a placeholder that confidence 0 marks as missing.

Each landmark is carried into the MID camera frame and projected with the recording's MID
calibration; a keypoint's confidence is the hand's confidence where it lands inside the
image, else 0. A hand is reported when at least ``min_keypoints`` of its 20 tracked keypoints
land inside the MID image; its box is the tight box of those keypoints, its score Aria's
confidence, its handedness Aria's side.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterable

import numpy as np
from numpy.typing import NDArray

from megovista_core.camera.kannala_brandt import KannalaBrandt
from megovista_core.geometry.se3 import Rigid3

#: For each contract joint (DESIGN 4.5), the Aria landmark index (None: not tracked).
ARIA_TO_CONTRACT: tuple[int | None, ...] = (5, None, 6, 7, 0, 8, 9, 10, 1, 11, 12, 13, 2,
                                            14, 15, 16, 3, 17, 18, 19, 4)
THUMB_CMC = 1
CMC_FRACTION = 0.4


@dataclass(frozen=True)
class TrackedHand:
    """One hand of one hand-tracking sample.

    Attributes:
        side: ``left`` or ``right``.
        confidence: Aria's confidence in [0, 1].
        landmarks_device: (21, 3) Aria landmarks, device frame, metres.
    """

    side: str
    confidence: float
    landmarks_device: NDArray[np.float64]


def contract_joints(landmarks: NDArray[np.float64]) -> tuple[NDArray[np.float64], NDArray[np.bool_]]:
    """Aria's 21 landmarks in the contract's joint order.

    Args:
        landmarks: (21, 3) in Aria's order.

    Returns:
        (joints (21, 3) contract order, tracked (21,): False for the thumb CMC placeholder).
    """
    lm = np.asarray(landmarks, np.float64).reshape(21, 3)
    out = np.empty((21, 3))
    tracked = np.ones(21, bool)
    for j, a in enumerate(ARIA_TO_CONTRACT):
        if a is None:
            continue
        out[j] = lm[a]
    out[THUMB_CMC] = out[0] + CMC_FRACTION * (out[2] - out[0])
    tracked[THUMB_CMC] = False
    return out, tracked


def hand_detection(hand: TrackedHand, mid_from_device: Rigid3, mid: KannalaBrandt,
                   min_keypoints: int = 5) -> dict[str, Any] | None:
    """One DESIGN 4.2 hand from an Aria hand, or None when too little of it is in the image.

    Args:
        hand: the tracked hand.
        mid_from_device: the MID camera's pose from the device frame.
        mid: the recording's MID calibration.
        min_keypoints: tracked keypoints that must land inside the image.
    """
    joints, tracked = contract_joints(hand.landmarks_device)
    uv, ok = mid.project(mid_from_device.apply(joints))
    inside = ok & mid.in_image(uv)
    use = inside & tracked
    if int(use.sum()) < min_keypoints:
        return None
    conf = float(np.clip(hand.confidence, 0.0, 1.0))
    kp = [[float(u), float(v), conf if use[j] else 0.0] if ok[j] else [0.0, 0.0, 0.0]
          for j, (u, v) in enumerate(uv)]
    box = uv[use]
    lo = np.maximum(box.min(0), -0.5)
    hi = np.minimum(box.max(0), [mid.width - 0.5, mid.height - 0.5])
    return {"bbox": [float(lo[0]), float(lo[1]), float(hi[0]), float(hi[1])], "score": conf,
            "handedness": hand.side, "keypoints": kp}


def write_detections(path: Path, frames: Iterable[tuple[int, list[dict[str, Any]]]]) -> int:
    """Write one JSON line per MID frame; returns the number of hands written."""
    n = 0
    with open(path, "w") as f:
        for ts, hands in frames:
            n += len(hands)
            f.write(json.dumps({"timestamp_ns": int(ts), "hands": hands},
                               separators=(",", ":")) + "\n")
    return n
