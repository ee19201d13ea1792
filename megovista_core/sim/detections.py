"""A stand-in hand detector (DESIGN 4.6): what a real detector would report for an episode.

Every visible hand, bystanders' included, with 2D keypoint noise σ = 1.5 % of the box
diagonal, 3 % of joints replaced by outliers inside the box, 5 % of visible hands missed
(more near the image edge or when occluded) and 5 % handedness flips. Ownership is not
reported: deciding it is the pipeline's job.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import IO

import numpy as np
from numpy.typing import NDArray

from megovista_core.camera.kannala_brandt import KannalaBrandt


@dataclass(frozen=True)
class DetectorModel:
    """Error rates of the stand-in detector."""

    keypoint_sigma: float = 0.015     # of the box diagonal
    outlier_rate: float = 0.03
    miss_rate: float = 0.05
    flip_rate: float = 0.05
    min_visible: float = 0.25         # fraction of joints visible for a hand to count


def joint_visibility(model: KannalaBrandt, joints_cam: NDArray, ids: NDArray, ranges: NDArray,
                     gid: int, tolerance: float = 0.03) -> tuple[NDArray, NDArray, NDArray]:
    """Which joints of one hand the camera sees.

    Args:
        model: the camera.
        joints_cam: (21, 3) joints in the camera frame, metres.
        ids: (H, W) id buffer of the render; ranges: (H, W) hit distances.
        gid: the hand's id in the buffer.
        tolerance: how far in front of a joint another surface may be, metres.

    Returns:
        (uv (21, 2), projectable (21,), visible (21,)).
    """
    uv, valid = model.project(joints_cam)
    inside = valid & model.in_image(uv)
    vis = np.zeros(len(uv), bool)
    if np.any(inside):
        px = np.clip(np.round(uv[inside]).astype(int), 0, [model.width - 1, model.height - 1])
        rng_j = np.linalg.norm(joints_cam[inside], axis=1)
        hit_id = ids[px[:, 1], px[:, 0]]
        hit_r = ranges[px[:, 1], px[:, 0]]
        vis[inside] = (hit_id == gid) | (hit_r >= rng_j - tolerance)
    return uv, inside, vis


def detect_hand(rng: np.random.Generator, uv: NDArray, inside: NDArray, visible: NDArray,
                handedness: str, model: KannalaBrandt, det: DetectorModel) -> dict | None:
    """One hand's detection (DESIGN 4.2 dict) or None if missed / not visible."""
    frac = visible.mean()
    if frac < det.min_visible:
        return None
    edge = 1.0 - inside.mean()
    p_miss = det.miss_rate + 0.35 * max(0.0, 0.8 - frac) + 0.15 * edge
    if rng.random() < min(p_miss, 0.9):
        return None
    pts = uv[inside]
    lo, hi = pts.min(0), pts.max(0)
    margin = np.maximum(0.1 * (hi - lo), 6.0)
    lo = np.clip(lo - margin, 0, [model.width - 1, model.height - 1])
    hi = np.clip(hi + margin, 0, [model.width - 1, model.height - 1])
    diag = float(np.linalg.norm(hi - lo))
    kp = np.where(inside[:, None], uv, 0.5 * (lo + hi)) + rng.normal(0, det.keypoint_sigma * diag, uv.shape)
    conf = np.where(visible, rng.uniform(0.6, 0.95, 21), rng.uniform(0.2, 0.5, 21))
    conf = np.where(inside, conf, 0.05)
    out = rng.random(21) < det.outlier_rate
    kp[out] = rng.uniform(lo, hi, (int(out.sum()), 2))
    conf[out] = rng.uniform(0.1, 0.4, int(out.sum()))
    kp = np.clip(kp, lo, hi)
    if rng.random() < det.flip_rate:
        handedness = "left" if handedness == "right" else "right"
    score = float(np.clip(0.55 + 0.4 * frac + rng.normal(0, 0.05), 0.3, 0.99))
    return {"bbox": [round(float(v), 2) for v in (*lo, *hi)], "score": round(score, 3),
            "handedness": handedness,
            "keypoints": [[round(float(u), 2), round(float(v), 2), round(float(c), 3)]
                          for (u, v), c in zip(kp, conf)]}


def write_detection_line(f: IO[str], timestamp_ns: int, hands: list[dict]) -> None:
    f.write(json.dumps({"timestamp_ns": int(timestamp_ns), "hands": hands}) + "\n")


def read_detections(path: str | Path) -> list[dict]:
    """All lines of a detections file (small: one line per frame)."""
    with open(path) as f:
        return [json.loads(line) for line in f if line.strip()]
