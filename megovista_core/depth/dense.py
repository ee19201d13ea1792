"""Dense depth of a keyframe on the whole MID fisheye grid (for the map and for viewing).

Each pair's full rectified planes are matched (at the dense focal scale), the disparities
read back at every MID pixel centre, turned into range along MID's rays and fused
(:mod:`~megovista_core.depth.fusion`). MID pixels outside every pair's common view, or with
nothing confident, are holes.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Mapping

import numpy as np
from numpy.typing import NDArray

from megovista_core.depth.config import DepthRig
from megovista_core.depth.fusion import (disparity_to_range, fuse_pairs, image_defect, obliquity_weight,
                                          sample_disparity)

F32 = np.float32


@dataclass
class DenseDepth:
    """Fused depth on the MID fisheye grid.

    Attributes:
        range: (H, W) float32 metres from MID's centre along each pixel's ray, NaN holes.
        confidence: (H, W) float32 in [0, 1].
        status: ``ok``, ``black``, ``saturated`` or ``no_valid_depth``.
        pairs: the side cameras whose pair contributed.
    """

    range: NDArray[np.float32]
    confidence: NDArray[np.float32]
    status: str
    pairs: tuple[str, ...]

    def confidence_u8(self) -> NDArray[np.uint8]:
        """Confidence as (H, W) uint8, 0–255."""
        return np.clip(np.rint(self.confidence * 255.0), 0, 255).astype(np.uint8)


def dense_depth(images: Mapping[str, NDArray], rig: DepthRig) -> DenseDepth:
    """Dense fused depth of one rig frame.

    Args:
        images: camera name -> (H, W[, 3]) uint8 BGR or grey fisheye image (``mid`` and the sides).
        rig: the rig's depth state.

    Returns:
        The fused map on MID's pixel grid; a black or saturated MID image, or no confident
        pixel at all, gives an all-NaN map with that status.
    """
    mid = rig.calibration.mid.model
    shape = (mid.height, mid.width)
    empty = np.full(shape, np.nan, F32)
    defect = image_defect(images["mid"])
    if defect is not None:
        return DenseDepth(empty, np.zeros(shape, F32), defect, ())
    dp = rig.params.dense
    rect = rig.rectification(dp.focal_scale)
    ranges, confs, disps, used = [], [], [], []
    for name, pair in rect.pairs.items():
        if image_defect(images[name]) is not None:
            continue
        ref, part = pair.rectify(images["mid"], images[name])
        n = int(math.ceil(pair.fb / dp.range_min_m / 16.0) * 16)
        res = rig.matcher.match(ref, part, 0, n)
        grid = pair.mid_grid
        d, c = sample_disparity(res.disparity, res.confidence, grid.xy, rig.params.fusion.edge_disparity_px)
        d[~grid.inside] = np.nan
        c[~grid.inside] = 0.0
        c *= obliquity_weight(grid.ray_z, rig.params.fusion)
        ranges.append(disparity_to_range(d, pair.fb, grid.ray_z))
        confs.append(c)
        disps.append(d)
        used.append(name)
    if not ranges:
        return DenseDepth(empty, np.zeros(shape, F32), "no_valid_depth", ())
    rng, conf = fuse_pairs(ranges, confs, rig.params.fusion, disps)
    status = "ok" if np.isfinite(rng).any() else "no_valid_depth"
    return DenseDepth(rng, conf, status, tuple(used))
