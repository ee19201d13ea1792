"""Cameras help each other: a hand found in one camera seeds a crop in another.

A hand's keypoints in camera A fix its rays, not its range. Placed at a few ranges within a
wearer's reach (or at the one range the depth stage measured), the keypoints project into
camera B through the calibrated ``b_from_a``; the box around each projection is a seed for B's
detector (:meth:`~megovista_core.detect.mediapipe_backend.MediaPipeDetector.detect`'s
``seeds``), which tries the landmark model there before its palm detector — so a hand too dim
or too small for B's palm detector is still found when A sees it.
"""

from __future__ import annotations

from typing import Any, Sequence

import numpy as np
from numpy.typing import NDArray

Array = NDArray[np.float64]
REACH_RANGES_M = (0.3, 0.45, 0.65)


def carry_box(uv_a: Array, ok_a: NDArray[np.bool_], model_a: Any, model_b: Any, b_from_a: Array,
              ranges_m: Sequence[float] = REACH_RANGES_M, min_inside: float = 0.6) -> list[Array]:
    """Boxes in camera B where a hand seen in camera A would lie, one per range.

    Args:
        uv_a: (21, 2) the hand's keypoints in A's pixels.
        ok_a: (21,) which of them are valid.
        model_a, model_b: the two cameras (KB interface).
        b_from_a: (4, 4) rigid transform, A's frame -> B's frame (metres).
        ranges_m: ranges from A's centre at which to place the keypoints.
        min_inside: a projection with fewer than this share of keypoints inside B's image
            (and lens) gives no box.

    Returns:
        Boxes ``(u0, v0, u1, v1)`` in B's pixels (possibly none).
    """
    T = np.asarray(b_from_a, dtype=np.float64)
    if T.shape != (4, 4):
        raise ValueError(f"b_from_a must be (4, 4), got {T.shape}")
    rays, valid = model_a.unproject(np.asarray(uv_a, dtype=np.float64)[np.asarray(ok_a, bool)])
    rays = rays[valid]
    if len(rays) < 5:
        return []
    out = []
    for d in ranges_m:
        X = rays * float(d) @ T[:3, :3].T + T[:3, 3]
        uv, ok = model_b.project(X)
        ok = ok & model_b.in_image(uv)
        if ok.mean() < min_inside:
            continue
        out.append(np.concatenate([uv[ok].min(0), uv[ok].max(0)]))
    return out


__all__ = ["REACH_RANGES_M", "carry_box"]
