"""Region-of-interest depth: metric range on the MID fisheye pixels of given boxes (hands).

Per box and per pair that sees it, only a window of the cached rectified planes is sampled:
the rows and columns the box maps to, plus the disparity margin. A request with a point (the
wrist) matches by default only a square around it, what the point's estimate reads plus the
matcher's context (``RoiParams.window``): on the benchmark's 800² hands half the time of the
whole box, the wrist's median error a little lower and its 95th percentile a little higher.
The partner's window is shifted by the smallest disparity of the range searched, so the
matcher searches a narrow band (``[d_lo, d_lo + n)``) at the cost of ``n`` extra columns only. The disparities are read
back on the box's MID pixels (:mod:`~megovista_core.depth.fusion`), the two pairs fused, and
a robust range taken at the box's point (the wrist; :mod:`~megovista_core.depth.point`).

Degenerate input gives a flagged, empty result, never an exception: a box outside the image
or outside every pair's common view, a black or saturated image, nothing confident.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Mapping, Sequence

import numpy as np
from numpy.typing import NDArray

from megovista_core.depth.config import DepthRig
from megovista_core.depth.fusion import (disparity_to_range, fuse_pairs, image_defect, obliquity_weight,
                                          sample_disparity)
from megovista_core.depth.point import NONE, PointRange, point_range
from megovista_core.depth.rectify import RectifiedPair

F32 = np.float32

OK = "ok"
OUTSIDE_IMAGE = "outside_image"
OUTSIDE_COMMON_VIEW = "outside_common_view"
NO_VALID_DEPTH = "no_valid_depth"
MAX_DISPARITIES = 256


@dataclass(frozen=True)
class RoiRequest:
    """One region to measure.

    Attributes:
        bbox: ``(u0, v0, u1, v1)`` MID fisheye pixels (inclusive corners, as detectors give).
        point: ``(u, v)`` MID pixel at which a robust range is wanted (the wrist), or None.
        key: the caller's tag (a track id), returned untouched.
    """

    bbox: tuple[float, float, float, float]
    point: tuple[float, float] | None = None
    key: Any = None


@dataclass
class RoiDepth:
    """Depth of one region on the MID fisheye grid.

    Attributes:
        request: what was asked.
        status: ``ok``, ``outside_image``, ``outside_common_view``, ``black``, ``saturated``
            or ``no_valid_depth`` (the last four with empty maps / NaN point).
        origin: ``(u0, v0)`` MID pixel of the maps' top-left element.
        range: (h, w) float32 metres from MID's centre along each pixel's ray, NaN holes.
        confidence: (h, w) float32 in [0, 1].
        valid_fraction: share of the window's pixels with a confident range.
        point: the robust range at ``request.point`` (``NONE`` when not asked or not found).
        pairs: the side cameras whose pair contributed.
    """

    request: RoiRequest
    status: str
    origin: tuple[int, int] = (0, 0)
    range: NDArray[np.float32] = field(default_factory=lambda: np.zeros((0, 0), F32))
    confidence: NDArray[np.float32] = field(default_factory=lambda: np.zeros((0, 0), F32))
    valid_fraction: float = 0.0
    point: PointRange = NONE
    pairs: tuple[str, ...] = ()


@dataclass
class _PairPlan:
    pair: RectifiedPair
    xy: NDArray[np.float32]      # (h, w, 2) rectified coordinates of the MID window pixels
    inside: NDArray[np.bool_]
    ray_z: NDArray[np.float32]
    window: tuple[int, int, int, int]
    d_lo: int
    n_disp: int


def _mid_window(bbox: Sequence[float], margin: int, width: int, height: int) -> tuple[int, int, int, int] | None:
    if len(bbox) != 4 or not all(math.isfinite(float(b)) for b in bbox):
        return None
    u0 = max(int(math.floor(min(bbox[0], bbox[2]))) - margin, 0)
    v0 = max(int(math.floor(min(bbox[1], bbox[3]))) - margin, 0)
    u1 = min(int(math.ceil(max(bbox[0], bbox[2]))) + margin + 1, width)
    v1 = min(int(math.ceil(max(bbox[1], bbox[3]))) + margin + 1, height)
    if u0 >= u1 or v0 >= v1:
        return None
    return u0, v0, u1, v1


def _bounds(xy: NDArray[np.float32], inside: NDArray[np.bool_], pad: int) -> tuple[int, int, int, int]:
    """Integer bounding window (half-open) of the rectified points of the inside pixels."""
    x = np.where(inside, xy[..., 0], np.float32(np.nan))
    y = np.where(inside, xy[..., 1], np.float32(np.nan))
    return (int(math.floor(np.nanmin(x))) - pad, int(math.floor(np.nanmin(y))) - pad,
            int(math.ceil(np.nanmax(x))) + pad + 1, int(math.ceil(np.nanmax(y))) + pad + 1)


def _band(pair: RectifiedPair, rz: NDArray[np.float32], near: float, far: float) -> tuple[int, int]:
    """Disparity band ``(d_lo, n)`` of ranges ``[near, far]`` over rays with these ``r_z``."""
    d_lo = int(math.floor(pair.fb / (far * float(rz.max()))))
    d_hi = pair.fb / (near * float(rz.min()))
    return d_lo, int(min(MAX_DISPARITIES, math.ceil((d_hi - d_lo + 1) / 16.0) * 16))


def _plan(rig: DepthRig, partner: str, win: tuple[int, int, int, int],
          band: tuple[float, float]) -> _PairPlan | None:
    """Choose the focal scale, the rectified window and the disparity band of one pair.

    The scale is the largest whose window samples the box at most ``max_density`` times as
    densely as MID and fits ``max_window_px`` (window areas scale with the focal squared).
    """
    p = rig.params.roi
    u0, v0, u1, v1 = win
    pad = rig.params.sgbm.block_size + 2
    scales = p.focal_scales
    top = rig.rectification(scales[0]).pairs[partner].mid_grid
    inside = top.inside[v0:v1, u0:u1]
    n_in = int(inside.sum())
    if n_in == 0 or n_in < p.min_common_frac * inside.size:
        return None
    x0, y0, x1, y1 = _bounds(top.xy[v0:v1, u0:u1], inside, 0)
    rz = top.ray_z[v0:v1, u0:u1][inside]
    top_pair = rig.rectification(scales[0]).pairs[partner]
    _, n_top = _band(top_pair, rz, *band)
    chosen = scales[-1]
    for s in scales:
        k = s / scales[0]
        w, h, n = (x1 - x0) * k, (y1 - y0) * k, n_top * k
        pixels = (w + 2 * pad + sum(rig.matcher.margins(int(n)))) * (h + 2 * pad)
        if w * h <= p.max_density * n_in and pixels <= p.max_window_px:
            chosen = s
            break
    pair = rig.rectification(chosen).pairs[partner]
    grid = pair.mid_grid
    xy = grid.xy[v0:v1, u0:u1]
    inside = grid.inside[v0:v1, u0:u1]
    if not inside.any():
        return None
    rzw = grid.ray_z[v0:v1, u0:u1]
    d_lo, n = _band(pair, rzw[inside], *band)
    return _PairPlan(pair, xy, inside, rzw, _bounds(xy, inside, pad), d_lo, n)


def _match_window(rig: DepthRig, images: Mapping[str, NDArray], pair: RectifiedPair,
                  window: tuple[int, int, int, int], d_lo: int, n: int
                  ) -> tuple[NDArray[np.float32], NDArray[np.float32]] | str:
    """Match one rectified window over disparities ``[d_lo, d_lo + n)``.

    Returns:
        (disparity, confidence) on the window, or the partner's image defect.
    """
    x0, y0, x1, y1 = window
    ml, mr = rig.matcher.margins(n)
    ref = pair.rectify_window(images["mid"], "ref", (x0 - ml, y0, x1 + mr, y1))
    part = pair.rectify_window(images[pair.partner], "partner", (x0 - ml - d_lo, y0, x1 + mr - d_lo, y1))
    defect = image_defect(part[:, ml:ml + x1 - x0])
    if defect is not None:
        return defect
    res = rig.matcher.match(ref, part, 0, n, columns=(ml, ml + x1 - x0))
    return res.disparity + F32(d_lo), res.confidence


def _pair_depth(rig: DepthRig, images: Mapping[str, NDArray], plan: _PairPlan
                ) -> tuple[NDArray[np.float32], NDArray[np.float32], NDArray[np.float32] | str]:
    """Range, confidence and disparity of one pair on the MID window (NaN / 0 where none),
    or the partner image's defect in place of the disparity."""
    pair = plan.pair
    got = _match_window(rig, images, pair, plan.window, plan.d_lo, plan.n_disp)
    if isinstance(got, str):
        empty = np.full(plan.inside.shape, np.nan, F32)
        return empty, np.zeros_like(empty), got
    disp, conf = got
    x0, y0 = plan.window[:2]
    local = plan.xy - np.array([x0, y0], F32)
    d, c = sample_disparity(disp, conf, local, rig.params.fusion.edge_disparity_px)
    d[~plan.inside] = np.nan
    c[~plan.inside] = 0.0
    c *= obliquity_weight(plan.ray_z, rig.params.fusion)
    return disparity_to_range(d, pair.fb, plan.ray_z), c, d


def _one(images: Mapping[str, NDArray], req: RoiRequest, rig: DepthRig,
         band: tuple[float, float]) -> RoiDepth:
    mid = rig.calibration.mid.model
    roi, pp = rig.params.roi, rig.params.point
    point = None
    if req.point is not None and all(math.isfinite(float(x)) for x in req.point):
        point = (float(req.point[0]), float(req.point[1]))
    radius = 0.0
    if point is not None:
        diag = math.hypot(req.bbox[2] - req.bbox[0], req.bbox[3] - req.bbox[1])
        radius = min(max(pp.radius_frac * diag, pp.radius_min_px), pp.radius_max_px)
    if point is not None and roi.window == "point":
        # Only what the point's estimate reads, with context for the matcher.
        half = max(roi.point_context * radius, roi.point_half_min_px)
        win = _mid_window((point[0] - half, point[1] - half, point[0] + half, point[1] + half), 0,
                          mid.width, mid.height)
    else:
        win = _mid_window(req.bbox, roi.margin_px, mid.width, mid.height)
    if win is None:
        return RoiDepth(req, OUTSIDE_IMAGE)
    u0, v0, u1, v1 = win
    plans = [pl for pl in (_plan(rig, s, win, band) for s in rig.partners) if pl is not None]
    if roi.pairs == "best" and len(plans) > 1:
        # The pair that sees most of the box, nearest its view's centre (least stretched).
        plans = [max(plans, key=lambda pl: float(pl.inside.mean() * pl.ray_z[pl.inside].mean()))]
    if not plans:
        return RoiDepth(req, OUTSIDE_COMMON_VIEW, (u0, v0))
    defect = image_defect(images["mid"][v0:v1, u0:u1])
    if defect is not None:
        return RoiDepth(req, defect, (u0, v0))
    ranges, confs, disps, used, defects = [], [], [], [], []
    for pl in plans:
        r, c, d = _pair_depth(rig, images, pl)
        if isinstance(d, str):
            defects.append(d)
            continue
        ranges.append(r)
        confs.append(c)
        disps.append(d)
        used.append(pl.pair.partner)
    if not ranges:
        return RoiDepth(req, defects[0], (u0, v0))
    rng, conf = fuse_pairs(ranges, confs, rig.params.fusion, disps)
    valid = float(np.isfinite(rng).mean())
    pt = NONE if point is None else point_range(rng, conf, (u0, v0), point, radius, pp)
    status = OK if valid > 0 else NO_VALID_DEPTH
    return RoiDepth(req, status, (u0, v0), rng, conf, valid, pt, tuple(used))


def roi_depth(images: Mapping[str, NDArray], requests: Sequence[RoiRequest], rig: DepthRig) -> list[RoiDepth]:
    """Metric depth around boxes in one rig frame.

    Args:
        images: camera name -> (H, W[, 3]) uint8 BGR or grey fisheye image of one rig frame
            (``mid`` and the side cameras of ``rig``).
        requests: the boxes (MID fisheye pixels), each with an optional point.
        rig: the rig's depth state (rectifications, matcher, parameters).

    Returns:
        One :class:`RoiDepth` per request, in order; degenerate requests come back flagged
        and empty.
    """
    band = (rig.params.roi.range_min_m, rig.params.roi.range_max_m)
    return [_one(images, req, rig, band) for req in requests]
