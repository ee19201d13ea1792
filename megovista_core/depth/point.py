"""A robust range at one fisheye pixel (the wrist) from the fused map around it.

A single pixel is fragile (a hole, an edge, a detector's keypoint off by a few pixels), a
plain median over a disc is biased on curved skin (a forearm seen from the side is a
cylinder). The estimate here:

1. takes the confident pixels in a disc around the point;
2. picks the surface at the point: the spatially weighted median (weights fall off with
   distance from the point) and the pixels within ``inlier_rel`` of it — a background seen
   past the hand's edge, or a finger in front of it, falls out;
3. fits range as a quadratic (or, with little support, linear / constant) function of the
   pixel offset by iteratively reweighted least squares (Tukey) and evaluates it at the point.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
from megovista_core.params import Params


@dataclass(frozen=True, kw_only=True)
class PointParams(Params):
    """The wrist estimate.

    Attributes:
        radius_frac: disc radius as a fraction of the hand box's diagonal.
        radius_min_px, radius_max_px: bounds of the disc radius, MID pixels.
        inlier_rel: relative band around the weighted median kept as the point's surface.
        min_support: fewest inlier pixels for an estimate.
        full_support_frac: inlier share of the disc's pixels at which support is complete.
    """

    radius_frac: float = 0.06
    radius_min_px: float = 3.0
    radius_max_px: float = 14.0
    inlier_rel: float = 0.05
    min_support: int = 6
    full_support_frac: float = 0.4


@dataclass(frozen=True)
class PointRange:
    """The range at one pixel.

    Attributes:
        range_m: metres from MID's centre along the pixel's ray (NaN: none).
        confidence: in [0, 1] (0: none).
        support: inlier pixels used.
        spread_m: robust spread (1.4826·MAD) of the inliers' residuals, metres.
    """

    range_m: float
    confidence: float
    support: int
    spread_m: float


NONE = PointRange(float("nan"), 0.0, 0, float("nan"))


def _weighted_median(x: NDArray, w: NDArray) -> float:
    o = np.argsort(x)
    cw = np.cumsum(w[o])
    return float(x[o][np.searchsorted(cw, 0.5 * cw[-1])])


def _weighted_fit(A: NDArray[np.float64], z: NDArray[np.float64], w: NDArray[np.float64]) -> NDArray[np.float64]:
    """Weighted least squares ``argmin Σ w (A x − z)²``: the normal equations (at most 6
    unknowns), SVD where they are singular."""
    Aw = A * w[:, None]
    try:
        x = np.linalg.solve(Aw.T @ A, Aw.T @ z)
        if np.all(np.isfinite(x)):
            return x
    except np.linalg.LinAlgError:
        pass
    sw = np.sqrt(w)
    return np.linalg.lstsq(A * sw[:, None], z * sw, rcond=None)[0]


def point_range(rng: NDArray[np.float32], conf: NDArray[np.float32], origin: tuple[int, int],
                point: tuple[float, float], radius_px: float, params: PointParams) -> PointRange:
    """Estimate the range at ``point`` from a window of the fused map.

    Args:
        rng: (h, w) fused range of a window, metres, NaN invalid.
        conf: (h, w) its confidence.
        origin: ``(u0, v0)`` MID pixel of the window's top-left element.
        point: ``(u, v)`` MID fisheye pixel (subpixel) of the point.
        radius_px: disc radius, MID pixels.
        params: estimator parameters.

    Returns:
        The estimate, or ``NONE`` where too little supports it.
    """
    h, w = rng.shape
    u, v = point[0] - origin[0], point[1] - origin[1]
    r = float(radius_px)
    x0, x1 = int(np.floor(u - r)), int(np.ceil(u + r)) + 1
    y0, y1 = int(np.floor(v - r)), int(np.ceil(v + r)) + 1
    x0c, x1c, y0c, y1c = max(x0, 0), min(x1, w), max(y0, 0), min(y1, h)
    if x0c >= x1c or y0c >= y1c:
        return NONE
    yy, xx = np.mgrid[y0c:y1c, x0c:x1c]
    du = xx - u
    dv = yy - v
    disc = du * du + dv * dv <= r * r
    n_disc = int(disc.sum())
    sub_r = rng[y0c:y1c, x0c:x1c]
    sub_c = conf[y0c:y1c, x0c:x1c]
    ok = disc & np.isfinite(sub_r) & (sub_c > 0)
    if ok.sum() < params.min_support:
        return NONE
    z = sub_r[ok].astype(np.float64)
    c = sub_c[ok].astype(np.float64)
    du, dv = du[ok], dv[ok]
    sw = c * np.exp(-(du * du + dv * dv) / (2 * (0.5 * r) ** 2))
    med = _weighted_median(z, sw)
    inl = np.abs(z - med) <= params.inlier_rel * med
    if inl.sum() < params.min_support:
        return NONE
    z, c, du, dv, sw = z[inl], c[inl], du[inl], dv[inl], sw[inl]
    n = len(z)
    if n >= 15:
        A = np.stack([np.ones(n), du, dv, du * du, du * dv, dv * dv], 1)
    elif n >= 8:
        A = np.stack([np.ones(n), du, dv], 1)
    else:
        A = np.ones((n, 1))
    wts = c.copy()
    coef = np.zeros(A.shape[1])
    coef[0] = med
    scale = max(0.002 * med, 1e-4)
    for _ in range(6):
        coef = _weighted_fit(A, z, wts)
        res = z - A @ coef
        mad = 1.4826 * np.median(np.abs(res))
        s = max(4.685 * max(mad, scale), 1e-6)
        t = np.clip(res / s, -1, 1)
        wts = c * (1 - t * t) ** 2
        if wts.sum() <= 0:
            break
    est = float(coef[0])
    res = z - A @ coef
    spread = float(1.4826 * np.median(np.abs(res)))
    # A fit that lands outside its own support is not trusted (a fit through one side only).
    if not (z.min() - 0.01 * med <= est <= z.max() + 0.01 * med):
        est = float(np.median(z))
    support = min(1.0, n / max(params.full_support_frac * n_disc, 1.0))
    consistency = float(np.exp(-(spread / (0.01 * est)) ** 2)) if est > 0 else 0.0
    confidence = float(np.mean(c)) * support * max(consistency, 0.25)
    return PointRange(est, confidence, n, spread)
