"""From rectified disparities to range on the MID fisheye grid: reprojection and fusion.

Both rectified planes of a pair have their reference camera at MID's centre, so a MID
fisheye pixel and the rectified pixel of the same ray see the same 3D point: the fused map
is built by reading each pair's disparity at the exact rectified coordinates of every MID
pixel centre (the KB ray turned into the rectified frame and projected on the plane) and
turning it into range along that ray, ``range = f·B / (d · r_z)`` with ``r_z`` the ray's
component along e3. The result is pixel-aligned with the original fisheye image by
construction.

Where both pairs see a MID pixel their ranges are arbitrated: agreeing values are averaged
by confidence (and the confidence raised), a disagreement goes to a clearly more confident
pair (its confidence lowered) or becomes a hole.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import NDArray

F32 = np.float32


@dataclass(frozen=True)
class FusionParams:
    """Arbitration of the two pairs and the validity threshold.

    Attributes:
        agree_rel: relative range difference under which two pairs agree.
        win_ratio: on disagreement, the more confident pair wins only if its confidence is
            at least this many times the other's.
        disagree_penalty: a winning value's confidence is multiplied by this.
        min_confidence: below this a fused pixel is a hole (NaN).
        edge_disparity_px: the four rectified neighbours of a sample must span less than
            this for bilinear reading; otherwise (a depth edge) the nearest one is read.
    """

    agree_rel: float = 0.04
    win_ratio: float = 2.0
    disagree_penalty: float = 0.5
    min_confidence: float = 0.2
    edge_disparity_px: float = 1.0


def sample_disparity(disparity: NDArray[np.float32], confidence: NDArray[np.float32],
                     xy: NDArray[np.float32], edge_px: float) -> tuple[NDArray[np.float32], NDArray[np.float32]]:
    """Read a disparity map at subpixel positions without mixing across depth edges.

    Bilinear where the four neighbours are valid and span less than ``edge_px``; the nearest
    neighbour otherwise.

    Args:
        disparity: (h, w) float32, NaN invalid.
        confidence: (h, w) float32.
        xy: (..., 2) float32 positions in the map's pixels (outside: invalid).
        edge_px: see above.

    Returns:
        (d, c): (...) disparity (NaN invalid) and confidence (0 invalid).
    """
    shape = xy.shape[:-1]
    xy = np.ascontiguousarray(xy.reshape(-1, 1, 2) if xy.ndim != 3 else xy, dtype=F32)
    valid = ~np.isnan(disparity)
    d0 = np.where(valid, disparity, F32(0.0)).astype(F32)
    c0 = np.where(valid, confidence, F32(0.0)).astype(F32)
    # Span of each 2×2 block whose top-left is (x, y); an invalid member makes it infinite.
    hi = np.where(valid, disparity, F32(np.inf)).astype(F32)
    lo = np.where(valid, disparity, F32(-np.inf)).astype(F32)
    k = np.ones((2, 2), np.uint8)
    span = cv2.dilate(hi, k, anchor=(0, 0), borderType=cv2.BORDER_REPLICATE) - cv2.erode(
        lo, k, anchor=(0, 0), borderType=cv2.BORDER_REPLICATE)
    flo = np.floor(xy)
    lin = dict(interpolation=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
    near = dict(interpolation=cv2.INTER_NEAREST, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
    s = cv2.remap(np.nan_to_num(span, nan=np.inf, posinf=1e9, neginf=1e9), flo, None,
                  interpolation=cv2.INTER_NEAREST, borderMode=cv2.BORDER_CONSTANT, borderValue=1e9)
    smooth = s < edge_px
    bd = cv2.remap(d0, xy, None, **lin)
    bc = cv2.remap(c0, xy, None, **lin)
    nd = cv2.remap(d0, xy, None, **near)
    nc = cv2.remap(c0, xy, None, **near)
    nv = cv2.remap(valid.astype(np.uint8), xy, None, **near) > 0
    h, w = disparity.shape
    x, y = xy[..., 0], xy[..., 1]
    inside = (x >= 0) & (x <= w - 1) & (y >= 0) & (y <= h - 1)
    d = np.where(smooth, bd, nd).astype(F32)
    c = np.where(smooth, bc, nc).astype(F32)
    bad = ~inside | ~(smooth | nv)
    d[bad] = np.nan
    c[bad] = 0.0
    return d.reshape(shape), c.reshape(shape)


def disparity_to_range(d: NDArray[np.float32], fb: float, ray_z: NDArray[np.float32]) -> NDArray[np.float32]:
    """Range along MID rays from rectified disparity.

    Args:
        d: (...) disparity, pixels (NaN or <= 0: invalid).
        fb: focal length × baseline, pixel·metres.
        ray_z: (...) the unit rays' component along e3.

    Returns:
        (...) float32 metres, NaN invalid.
    """
    with np.errstate(divide="ignore", invalid="ignore"):
        r = (F32(fb) / (d * ray_z)).astype(F32)
    r[~((d > 0) & (ray_z > 0))] = np.nan
    return r


def fuse_pairs(ranges: list[NDArray[np.float32]], confs: list[NDArray[np.float32]],
               params: FusionParams) -> tuple[NDArray[np.float32], NDArray[np.float32]]:
    """Arbitrate and fuse per-pair ranges on one grid.

    Args:
        ranges: one (...) float32 map per pair, metres, NaN invalid.
        confs: matching confidences in [0, 1].
        params: the arbitration rules.

    Returns:
        (range, confidence): fused, NaN / 0 where nothing is trustworthy
        (confidence < ``min_confidence``).
    """
    if not ranges:
        raise ValueError("fuse_pairs needs at least one map")
    r = ranges[0].astype(F32).copy()
    c = np.where(np.isnan(r), 0.0, confs[0]).astype(F32)
    for r2, c2 in zip(ranges[1:], confs[1:]):
        c2 = np.where(np.isnan(r2), 0.0, c2).astype(F32)
        v1, v2 = c > 0, c2 > 0
        both = v1 & v2
        only2 = v2 & ~v1
        out_r = r.copy()
        out_c = c.copy()
        out_r[only2] = r2[only2]
        out_c[only2] = c2[only2]
        with np.errstate(invalid="ignore", divide="ignore"):
            rel = np.abs(r - r2) / np.minimum(r, r2)
        agree = both & (rel <= params.agree_rel)
        wsum = c + c2
        with np.errstate(invalid="ignore", divide="ignore"):
            out_r[agree] = ((c * r + c2 * r2) / wsum)[agree]
        out_c[agree] = (1 - (1 - c) * (1 - c2))[agree]
        dis = both & ~agree
        win1 = dis & (c >= params.win_ratio * c2)
        win2 = dis & (c2 >= params.win_ratio * c)
        out_r[win2] = r2[win2]
        out_c[win1] = c[win1] * params.disagree_penalty
        out_c[win2] = c2[win2] * params.disagree_penalty
        tie = dis & ~win1 & ~win2
        out_c[tie] = 0.0
        r, c = out_r, out_c
    hole = ~(c >= params.min_confidence) | np.isnan(r)
    r[hole] = np.nan
    c[hole] = 0.0
    return r, c


def image_defect(region: NDArray, dark_level: int = 6, bright_level: int = 250,
                 fraction: float = 0.9, step: int = 2) -> str | None:
    """Whether an image region is unusable for matching.

    Args:
        region: (h, w[, 3]) uint8 pixels.
        dark_level, bright_level: grey levels at or beyond which a pixel is black / saturated.
        fraction: share of such pixels that makes the region so.
        step: every ``step``-th pixel along each axis is looked at.

    Returns:
        ``"black"``, ``"saturated"`` or None.
    """
    sub = region[::step, ::step]
    if sub.size == 0:
        return None
    g = cv2.cvtColor(np.ascontiguousarray(sub), cv2.COLOR_BGR2GRAY) if sub.ndim == 3 else sub
    n = g.size
    if cv2.countNonZero((g <= dark_level).view(np.uint8)) >= fraction * n:
        return "black"
    if cv2.countNonZero((g >= bright_level).view(np.uint8)) >= fraction * n:
        return "saturated"
    return None
