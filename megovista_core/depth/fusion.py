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
from megovista_core.params import Params

F32 = np.float32


@dataclass(frozen=True, kw_only=True)
class FusionParams(Params):
    """Arbitration of the two pairs and the validity threshold.

    Attributes:
        agree_rel: relative range difference under which two pairs agree, plus
        agree_px: the disparity noise (pixels, per pair) allowed on top (see :func:`fuse_pairs`).
        win_ratio: on disagreement, the more confident pair wins only if its confidence is
            at least this many times the other's.
        disagree_penalty: a winning value's confidence is multiplied by this.
        min_confidence: below this a fused pixel is a hole (NaN).
        edge_disparity_px: the four rectified neighbours of a sample must span less than
            this for bilinear reading; otherwise (a depth edge) the nearest one is read.
        oblique_full_deg, oblique_zero_deg: a pair's confidence is full for rays up to the
            first angle from its view axis (e3) and falls linearly in cos to zero at the
            second: far off-axis a perspective plane stretches the fisheye (1/cos² along
            rows) and matches degrade.
    """

    agree_rel: float = 0.04
    agree_px: float = 0.25
    win_ratio: float = 2.0
    disagree_penalty: float = 0.5
    min_confidence: float = 0.2
    edge_disparity_px: float = 1.0
    oblique_full_deg: float = 58.0
    oblique_zero_deg: float = 76.0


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
    # Channels: disparity (0 where invalid), confidence, validity — one remap per mode.
    stack = cv2.merge([np.where(valid, disparity, F32(0.0)).astype(F32), confidence.astype(F32),
                       valid.astype(F32)])
    # Span of each 2×2 block whose top-left is (x, y); an invalid member makes it huge.
    k = np.ones((2, 2), np.uint8)
    hi = cv2.dilate(np.where(valid, disparity, F32(1e9)).astype(F32), k, anchor=(0, 0),
                    borderType=cv2.BORDER_REPLICATE)
    lo = cv2.erode(np.where(valid, disparity, F32(-1e9)).astype(F32), k, anchor=(0, 0),
                   borderType=cv2.BORDER_REPLICATE)
    s = cv2.remap(hi - lo, np.floor(xy), None, interpolation=cv2.INTER_NEAREST,
                  borderMode=cv2.BORDER_CONSTANT, borderValue=1e9)
    smooth = s < edge_px
    bil = cv2.remap(stack, xy, None, interpolation=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT,
                    borderValue=0).reshape(-1, 3)
    nea = cv2.remap(stack, xy, None, interpolation=cv2.INTER_NEAREST, borderMode=cv2.BORDER_CONSTANT,
                    borderValue=0).reshape(-1, 3)
    sm = smooth.reshape(-1)
    h, w = disparity.shape
    x, y = xy[..., 0].reshape(-1), xy[..., 1].reshape(-1)
    inside = (x >= 0) & (x <= w - 1) & (y >= 0) & (y <= h - 1)
    d = np.where(sm, bil[:, 0], nea[:, 0]).astype(F32)
    c = np.where(sm, bil[:, 1], nea[:, 1]).astype(F32)
    bad = ~inside | ~(sm | (nea[:, 2] > 0.5))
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


def obliquity_weight(ray_z: NDArray[np.float32], params: FusionParams) -> NDArray[np.float32]:
    """Confidence factor of rays by their angle from a pair's view axis (``ray_z`` = cos)."""
    c1 = np.float32(np.cos(np.radians(params.oblique_full_deg)))
    c0 = np.float32(np.cos(np.radians(params.oblique_zero_deg)))
    return np.clip((ray_z - c0) / (c1 - c0), 0.0, 1.0).astype(F32)


def fuse_pairs(ranges: list[NDArray[np.float32]], confs: list[NDArray[np.float32]],
               params: FusionParams, disparities: list[NDArray[np.float32]] | None = None
               ) -> tuple[NDArray[np.float32], NDArray[np.float32]]:
    """Arbitrate and fuse per-pair ranges on one grid.

    Two values agree when their relative difference is at most
    ``agree_rel + agree_px · (1/d1 + 1/d2)``: the second part is what ``agree_px`` of
    matching noise in each pair's disparity ``d`` makes of range (it dominates far away,
    where disparities are a few pixels).

    Args:
        ranges: one (...) float32 map per pair, metres, NaN invalid.
        confs: matching confidences in [0, 1].
        params: the arbitration rules.
        disparities: each pair's disparity (pixels) at the same pixels, for the noise part
            of the agreement test (None: ``agree_rel`` alone).

    Returns:
        (range, confidence): fused, NaN / 0 where nothing is trustworthy
        (confidence < ``min_confidence``).
    """
    if not ranges:
        raise ValueError("fuse_pairs needs at least one map")
    r = ranges[0].astype(F32).copy()
    c = np.where(np.isnan(r), 0.0, confs[0]).astype(F32)
    inv_d = None
    if disparities is not None:
        inv_d = [np.where(d > 0, 1.0 / np.maximum(d, F32(1e-3)), 0.0).astype(F32) for d in disparities]
    noise = inv_d[0].copy() if inv_d is not None else None
    for k, (r2, c2) in enumerate(zip(ranges[1:], confs[1:]), 1):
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
        tol = F32(params.agree_rel)
        if noise is not None and inv_d is not None:
            tol = tol + F32(params.agree_px) * (noise + inv_d[k])
            noise = np.where(only2, inv_d[k], noise)
        agree = both & (rel <= tol)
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
