"""Per-pixel confidence of a disparity map, and sub-pixel refinement, for every matcher.

Confidence is the product of
    * left–right consistency: a partner-referenced disparity map, read at ``x − d``, must
      give back ``d`` (Gaussian in the residual, zero beyond ``lr_max_px``) — SGBM's own
      check on its cost volume (binary) when no second pass is run;
    * uniqueness: SGBM's ratio test between the best and second-best aggregated cost (a
      failing pixel has no disparity); an ONNX export's own confidence output when it has one;
    * texture: the local energy of the horizontal gradient against the sensor noise level
      (flat, black or saturated regions get ~0);
    * match quality: the zero-mean normalised cross-correlation of the two patches at ``d``;
    * edges: the disparity's spread around the pixel (matchers fatten foregrounds over
      the background at depth discontinuities);
and disparities at the top of the searched range are dropped (something nearer than the
range allows matched there by default).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import NDArray
from megovista_core.params import Params

F32 = np.float32


@dataclass
class MatchResult:
    """A disparity map on the reference image.

    Attributes:
        disparity: (H, W) float32 pixels, NaN where the matcher gave none.
        confidence: (H, W) float32 in [0, 1] (0 where ``disparity`` is NaN).
    """

    disparity: NDArray[np.float32]
    confidence: NDArray[np.float32]


@dataclass(frozen=True, kw_only=True)
class ConfidenceParams(Params):
    """Per-pixel confidence terms.

    Attributes:
        lr_sigma_px: left–right residual at which consistency falls to e^-1, pixels.
        lr_max_px: residual beyond which a pixel is rejected, pixels.
        texture_noise: gradient energy (grey levels) at which texture confidence is 1/2.
        texture_window: side of the window of the texture measure, pixels.
        ncc_window: side of the window of the correlation measure, pixels.
        ncc_floor: correlation at and below which match quality is 0.
        edge_window: side of the window over which the disparity's spread is measured.
        edge_rel: spread (relative to the disparity, plus half a pixel) at which the edge
            term falls to e^-1: pixels at a depth discontinuity, where matchers fatten the
            foreground over the background, are distrusted.
        band_edge_px: disparities this close to the top of the search range are dropped
            (the true match is probably beyond it: something nearer than the range allows).
    """

    lr_sigma_px: float = 0.75
    lr_max_px: float = 1.5
    texture_noise: float = 4.0
    texture_window: int = 7
    ncc_window: int = 7
    ncc_floor: float = 0.3
    edge_window: int = 5
    edge_rel: float = 0.1
    band_edge_px: float = 1.0

def to_gray(image: NDArray) -> NDArray[np.uint8]:
    """A uint8 single-channel view of a BGR or grey image."""
    if image.ndim == 3 and image.shape[2] == 3:
        return cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
    return np.ascontiguousarray(image.reshape(image.shape[:2]))


def texture_confidence(gray: NDArray, params: ConfidenceParams) -> NDArray[np.float32]:
    """Texture term: ``t² / (t² + n²)`` of the windowed RMS horizontal gradient ``t``.

    Args:
        gray: (H, W) uint8 image.
        params: confidence parameters.

    Returns:
        (H, W) float32 in [0, 1).
    """
    gx = cv2.Sobel(gray, cv2.CV_32F, 1, 0, ksize=3) * F32(0.25)
    k = params.texture_window
    e = cv2.boxFilter(gx * gx, cv2.CV_32F, (k, k))
    n2 = F32(params.texture_noise ** 2)
    return e / (e + n2)


def _nan_to(x: NDArray[np.float32], value: float) -> NDArray[np.float32]:
    """A float32 copy of ``x`` with NaN replaced by ``value`` (the maps hold no infinities)."""
    out = np.array(x, dtype=F32)
    np.copyto(out, F32(value), where=np.isnan(out))
    return out


def warp_partner(partner: NDArray, disparity: NDArray[np.float32], x0: int = 0) -> NDArray:
    """The partner image sampled at ``(x0 + x − d, y)`` for every reference pixel (bilinear).

    Args:
        partner: (H, W') partner image (or any map on the partner's grid).
        disparity: (H, W) disparities of reference columns ``x0 … x0 + W − 1``.
        x0: the reference column of ``disparity``'s first column.
    """
    H, W = disparity.shape
    xs = np.arange(x0, x0 + W, dtype=F32)[None, :] - _nan_to(disparity, -1e4)
    ys = np.broadcast_to(np.arange(H, dtype=F32)[:, None], (H, W))
    return cv2.remap(partner, xs.astype(F32), np.ascontiguousarray(ys), cv2.INTER_LINEAR,
                     borderMode=cv2.BORDER_CONSTANT)


def ncc_quality(ref: NDArray, partner: NDArray, disparity: NDArray[np.float32],
                params: ConfidenceParams, x0: int = 0) -> NDArray[np.float32]:
    """Match-quality term from the windowed ZNCC of the patches at the found disparity.

    Args:
        ref: (H, W) uint8 rectified grey reference (columns ``x0 …``).
        partner: (H, W') uint8 rectified grey partner (the whole window).
        disparity: (H, W) float32 (NaN: none).
        params: confidence parameters.
        x0: reference column of the first column of ``ref`` and ``disparity``.

    Returns:
        (H, W) float32 in [0, 1]: ``(zncc − floor) / (1 − floor)`` clipped.
    """
    a = ref.astype(F32)
    b = warp_partner(partner, disparity, x0).astype(F32)
    k = (params.ncc_window, params.ncc_window)
    ma = cv2.boxFilter(a, cv2.CV_32F, k)
    mb = cv2.boxFilter(b, cv2.CV_32F, k)
    va = cv2.boxFilter(a * a, cv2.CV_32F, k) - ma * ma
    vb = cv2.boxFilter(b * b, cv2.CV_32F, k) - mb * mb
    cab = cv2.boxFilter(a * b, cv2.CV_32F, k) - ma * mb
    zncc = cab / np.sqrt(np.maximum(va * vb, F32(1e-3)))
    q = (zncc - F32(params.ncc_floor)) / F32(1.0 - params.ncc_floor)
    return np.clip(q, 0.0, 1.0).astype(F32)


def edge_confidence(disparity: NDArray[np.float32], params: ConfidenceParams) -> NDArray[np.float32]:
    """Edge term: ``exp(-(spread / (edge_rel·d + 0.5))²)`` of the windowed disparity spread.

    Args:
        disparity: (H, W) float32 (NaN: none; ignored in the spread).
        params: confidence parameters.

    Returns:
        (H, W) float32 in (0, 1].
    """
    valid = ~np.isnan(disparity)
    k = np.ones((params.edge_window, params.edge_window), np.uint8)
    hi = cv2.dilate(np.where(valid, disparity, F32(-1e6)).astype(F32), k)
    lo = cv2.erode(np.where(valid, disparity, F32(1e6)).astype(F32), k)
    spread = np.maximum(hi - lo, F32(0.0))
    tol = F32(params.edge_rel) * _nan_to(disparity, 0.0) + F32(0.5)
    return np.exp(-(spread / tol) ** 2).astype(F32)


def finish_confidence(disparity: NDArray[np.float32], confidence: NDArray[np.float32],
                      min_disparity: int, num_disparities: int, params: ConfidenceParams) -> None:
    """Apply the edge term and the search-range rule in place (shared by every backend)."""
    top = F32(min_disparity + num_disparities - 1 - params.band_edge_px)
    with np.errstate(invalid="ignore"):
        disparity[disparity >= top] = np.nan
    confidence *= edge_confidence(disparity, params)
    confidence[np.isnan(disparity)] = 0.0


def refine_subpixel(ref: NDArray, partner: NDArray, disparity: NDArray[np.float32],
                    window: int = 7, iterations: int = 2, max_step_px: float = 1.0,
                    x0: int = 0) -> NDArray[np.float32]:
    """Sub-pixel refinement by windowed 1-D Lucas–Kanade along the rows.

    SGBM's parabola interpolation of the aggregated cost locks disparities towards integers
    (a bias of up to ~0.2 px); here each disparity is moved to minimise the zero-mean squared
    difference of the two windows under a continuous (bicubic) shift of the partner.

    Args:
        ref: (H, W) uint8 rectified grey reference (columns ``x0 …``).
        partner: (H, W') uint8 rectified grey partner (the whole window).
        disparity: (H, W) float32 initial disparities (NaN: none).
        window: side of the matching window, pixels.
        iterations: Gauss–Newton steps.
        max_step_px: a pixel moved further than this from its start keeps its start value.
        x0: reference column of the first column of ``ref`` and ``disparity``.

    Returns:
        (H, W) float32 refined disparities (NaN where the input was).
    """
    H, W = disparity.shape
    a = ref.astype(F32)
    b = partner.astype(F32)
    k = (window, window)
    ys = np.ascontiguousarray(np.broadcast_to(np.arange(H, dtype=F32)[:, None], (H, W)))
    cols = np.arange(x0, x0 + W, dtype=F32)[None, :]
    start = _nan_to(disparity, 0.0)
    d = start.copy()
    a0 = a - cv2.boxFilter(a, cv2.CV_32F, k)
    for _ in range(iterations):
        xs = (cols - d).astype(F32)
        wb = cv2.remap(b, xs, ys, cv2.INTER_CUBIC, borderMode=cv2.BORDER_REPLICATE)
        g = cv2.Sobel(wb, cv2.CV_32F, 1, 0, ksize=3) * F32(0.125)
        wb0 = wb - cv2.boxFilter(wb, cv2.CV_32F, k)
        g0 = g - cv2.boxFilter(g, cv2.CV_32F, k)
        num = cv2.boxFilter(g0 * (wb0 - a0), cv2.CV_32F, k)
        den = cv2.boxFilter(g0 * g0, cv2.CV_32F, k)
        step = num / np.maximum(den, F32(1e-3))
        d = d + np.clip(step, -0.5, 0.5)
    out = np.where(np.abs(d - start) <= max_step_px, d, start).astype(F32)
    out[np.isnan(disparity)] = np.nan
    return out


def lr_consistency(disp_ref: NDArray[np.float32], disp_partner: NDArray[np.float32],
                   params: ConfidenceParams, x0: int = 0) -> NDArray[np.float32]:
    """Left–right term from a partner-referenced disparity map.

    Args:
        disp_ref: (H, W) reference disparities (NaN: none).
        disp_partner: (H, W) partner-referenced disparities, positive, so that partner pixel
            ``x'`` matches reference pixel ``x' + d'`` (NaN: none).
        params: confidence parameters.
        x0: reference column of ``disp_ref``'s first column.

    Returns:
        (H, W) float32 in [0, 1]; 0 where the residual exceeds ``lr_max_px`` or either is NaN.
    """
    back = warp_partner(_nan_to(disp_partner, -1e3), disp_ref, x0)
    # Bilinear reads across a disparity edge mix both sides; the residual catches that too.
    res = np.abs(back - disp_ref)
    c = np.exp(-(res / F32(params.lr_sigma_px)) ** 2)
    c[~(res <= params.lr_max_px)] = 0.0
    return c.astype(F32)


def post_process(gl: NDArray, gr: NDArray, disp: NDArray[np.float32], rdisp: NDArray[np.float32] | None,
                  min_d: int, num_d: int, columns: tuple[int, int] | None, cp: ConfidenceParams,
                  subpixel: bool, subpixel_window: int) -> MatchResult:
    """Sub-pixel refinement and the confidence terms on the wanted columns (plus a margin
    for the filters), shared by the backends.

    Args:
        gl, gr: (H, W) uint8 grey reference and partner windows.
        disp: (H, W) float32 reference disparities (NaN: none).
        rdisp: (H, W) partner-referenced disparities (positive) or None.
        min_d, num_d: the searched range.
        columns: ``(c0, c1)`` reference columns wanted, or None for all.
        cp: confidence parameters.
        subpixel: refine by :func:`refine_subpixel`.
        subpixel_window: its window side.

    Returns:
        Disparity and confidence of the wanted columns.
    """
    W = disp.shape[1]
    c0, c1 = columns if columns is not None else (0, W)
    pad = max(cp.texture_window, cp.ncc_window, cp.edge_window, subpixel_window) + 2
    a0, a1 = max(c0 - pad, 0), min(c1 + pad, W)
    g = np.ascontiguousarray(gl[:, a0:a1])
    d = np.ascontiguousarray(disp[:, a0:a1])
    if subpixel:
        d = refine_subpixel(g, gr, d, window=subpixel_window, x0=a0)
    conf = texture_confidence(g, cp) * ncc_quality(g, gr, d, cp, x0=a0)
    if rdisp is not None:
        conf *= lr_consistency(d, rdisp, cp, x0=a0)
    conf = conf.astype(F32)
    finish_confidence(d, conf, min_d, num_d, cp)
    keep = slice(c0 - a0, c1 - a0)
    return MatchResult(np.ascontiguousarray(d[:, keep]), np.ascontiguousarray(conf[:, keep]))
