"""Image boxes around keypoints."""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray


def keypoint_box(uv: NDArray[np.float64], valid: NDArray[np.bool_], width: int, height: int,
                 margin: float = 0.1, min_pad: float = 4.0) -> NDArray[np.float64]:
    """(4,) ``u0, v0, u1, v1`` around the valid keypoints (all of them if none is), grown on
    each side by ``margin`` of its size (at least ``min_pad`` pixels), clipped to the image."""
    pts = uv[valid] if valid.any() else uv
    lo, hi = pts.min(0), pts.max(0)
    pad = np.maximum(margin * (hi - lo), min_pad)
    lo = np.clip(lo - pad, 0, [width - 1, height - 1])
    hi = np.clip(hi + pad, 0, [width - 1, height - 1])
    return np.concatenate([lo, hi])
