"""Exact Kannala–Brandt images from foreign cameras: targets, resampling maps, KB4 refits.

A foreign camera whose model is not Kannala–Brandt gets a new image whose calibration is
exactly KB4: every target pixel is unprojected with the target model, projected into the
source image with the source model, and sampled there. The calibration written into the
recording is then the target's, with no approximation; what remains is interpolation
(Lanczos-4 by default, on sample positions that OpenCV quantises to 1/32 px, i.e. at most
1/64 px off; measured on an analytic image: < 0.01 px of flow, 0.1–0.2 grey-level RMS).

Two targets:
* :func:`equidistant_target` — ``r = θ`` (KB4 with ``k = 0``) on an image of the chosen size,
  principal point carried over and the focal lengths scaled by one factor, the largest for
  which every ray of the source image lands inside the target: the field of view is kept.
* :func:`refit_kb4` — the KB4 model closest to a fisheye (least squares on pixel positions over
  the source's valid region), with its error over every valid pixel; images are resampled to
  it only when the error exceeds a tolerance.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Callable, Protocol

import cv2
import numpy as np
from numpy.typing import NDArray
from scipy.optimize import least_squares

from megovista_core.camera.kannala_brandt import KannalaBrandt

Array = NDArray[np.float64]
#: Maps (..., 2) pixels of a source image to a (...) mask of pixels that carry image data.
PixelRegion = Callable[[Array], NDArray[np.bool_]]

INTERPOLATIONS = {"linear": cv2.INTER_LINEAR, "cubic": cv2.INTER_CUBIC,
                  "lanczos": cv2.INTER_LANCZOS4}


class CameraModel(Protocol):
    """What a source camera offers (KannalaBrandt, PinholeRadtan, Fisheye624 all do)."""

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float

    def project(self, points: Array) -> tuple[Array, NDArray[np.bool_]]: ...

    def unproject(self, uv: Array) -> tuple[Array, NDArray[np.bool_]]: ...


def in_bounds(width: int, height: int) -> PixelRegion:
    """The region of pixels inside a ``width × height`` image (``[-0.5, W - 0.5)``)."""
    def region(uv: Array) -> NDArray[np.bool_]:
        return ((uv[..., 0] >= -0.5) & (uv[..., 0] < width - 0.5)
                & (uv[..., 1] >= -0.5) & (uv[..., 1] < height - 0.5))
    return region


def in_circle(width: int, height: int, cx: float, cy: float, radius: float) -> PixelRegion:
    """Pixels inside the image and within ``radius`` pixels of ``(cx, cy)`` (Aria's valid area)."""
    bounds = in_bounds(width, height)

    def region(uv: Array) -> NDArray[np.bool_]:
        return bounds(uv) & (np.hypot(uv[..., 0] - cx, uv[..., 1] - cy) <= radius)
    return region


def _pixel_grid(width: int, height: int) -> Array:
    u, v = np.meshgrid(np.arange(width, dtype=np.float64), np.arange(height, dtype=np.float64))
    return np.stack([u, v], axis=-1)


def _boundary(width: int, height: int, step: float = 0.5) -> Array:
    """Points along the outer edge of an image (pixel edges at -0.5 and W - 0.5), (N, 2)."""
    us = np.arange(-0.5, width - 0.5 + 1e-9, step)
    vs = np.arange(-0.5, height - 0.5 + 1e-9, step)
    top = np.stack([us, np.full_like(us, -0.5)], 1)
    bottom = np.stack([us, np.full_like(us, height - 0.5)], 1)
    left = np.stack([np.full_like(vs, -0.5), vs], 1)
    right = np.stack([np.full_like(vs, width - 0.5), vs], 1)
    return np.concatenate([top, bottom, left, right])


def equidistant_target(source: CameraModel, width: int | None = None,
                       height: int | None = None) -> KannalaBrandt:
    """The equidistant KB4 camera (``k = 0``) that holds the source's whole field of view.

    The target keeps the source's focal-length ratio and principal point (shifted by half the
    size change); its focal lengths are ``s · (fx, fy)`` with the largest ``s`` for which every
    ray through the source image's outer edge projects inside the target image. The limiting
    edge therefore touches the target's edge, the others lie inside it.

    Args:
        source: the source camera.
        width, height: target size, pixels (default: the source's).

    Returns:
        The target camera.

    Raises:
        ValueError: no ray of the source's boundary could be unprojected.
    """
    W = int(width or source.width)
    H = int(height or source.height)
    cx = source.cx + 0.5 * (W - source.width)
    cy = source.cy + 0.5 * (H - source.height)
    rays, ok = source.unproject(_boundary(source.width, source.height))
    rays = rays[ok]
    if len(rays) == 0:
        raise ValueError("no ray of the source image's boundary unprojects")
    rho = np.hypot(rays[:, 0], rays[:, 1])
    theta = np.arctan2(rho, rays[:, 2])
    with np.errstate(divide="ignore", invalid="ignore"):
        mx = np.where(rho > 0, theta * rays[:, 0] / rho, 0.0) * source.fx
        my = np.where(rho > 0, theta * rays[:, 1] / rho, 0.0) * source.fy
        limits = np.concatenate([
            np.where(mx > 0, (W - 0.5 - cx) / mx, np.inf), np.where(mx < 0, (cx + 0.5) / -mx, np.inf),
            np.where(my > 0, (H - 0.5 - cy) / my, np.inf), np.where(my < 0, (cy + 0.5) / -my, np.inf)])
    s = float(np.min(limits))
    if not np.isfinite(s) or s <= 0:
        raise ValueError("the source's field of view does not fit an equidistant image")
    return KannalaBrandt(W, H, s * source.fx, s * source.fy, cx, cy, np.zeros(4))


@dataclass(frozen=True)
class Resampler:
    """Resamples images of a source camera into a Kannala–Brandt target camera.

    Attributes:
        source: the source camera.
        target: the target camera (the calibration written for the new images).
        map_x, map_y: (H, W) float32 source pixel of every target pixel.
        valid: (H, W) target pixels that see a valid source pixel (others are black).
        interpolation: ``linear``, ``cubic`` or ``lanczos``.
    """

    source: Any
    target: KannalaBrandt
    map_x: NDArray[np.float32]
    map_y: NDArray[np.float32]
    valid: NDArray[np.bool_]
    interpolation: str = "lanczos"

    @staticmethod
    def build(source: CameraModel, target: KannalaBrandt, region: PixelRegion | None = None,
              interpolation: str = "lanczos") -> "Resampler":
        """Compute the maps.

        Args:
            source: the source camera.
            target: the target camera.
            region: source pixels that hold image data (default: the whole source image).
            interpolation: ``linear``, ``cubic`` or ``lanczos``.
        """
        if interpolation not in INTERPOLATIONS:
            raise ValueError(f"interpolation must be one of {sorted(INTERPOLATIONS)}")
        region = region or in_bounds(source.width, source.height)
        rays, ok_t = target.pixel_grid_rays()
        uv, ok_s = source.project(rays)
        valid = ok_t & ok_s & region(uv)
        mx = np.where(valid, uv[..., 0], -1e4).astype(np.float32)
        my = np.where(valid, uv[..., 1], -1e4).astype(np.float32)
        return Resampler(source, target, mx, my, valid, interpolation)

    @property
    def coverage(self) -> float:
        """Fraction of target pixels that carry image data."""
        return float(self.valid.mean())

    def apply(self, image: NDArray[np.uint8]) -> NDArray[np.uint8]:
        """Resample one image.

        Args:
            image: (h, w) or (h, w, 3) uint8 of the source's size.

        Returns:
            The target image, same channels; black where :attr:`valid` is False.
        """
        h, w = image.shape[:2]
        if (w, h) != (self.source.width, self.source.height):
            raise ValueError(f"image is {w}x{h}, the source camera is "
                             f"{self.source.width}x{self.source.height}")
        out = cv2.remap(image, self.map_x, self.map_y, INTERPOLATIONS[self.interpolation],
                        borderMode=cv2.BORDER_REPLICATE)
        out[~self.valid] = 0
        return out


@dataclass(frozen=True)
class RefitReport:
    """How far a KB4 model is from the source camera, over the source's valid pixels.

    The error of a pixel is ``|KB.project(source.unproject(uv)) − uv|``: where the KB
    calibration would put the scene point that the source image shows at ``uv``.

    Attributes:
        rms_px, max_px, p99_px: over every valid pixel, pixels.
        n_pixels: valid source pixels evaluated.
        n_unmapped: valid source pixels the KB model cannot represent (beyond its θ_max).
        theta_max_deg: largest angle from the axis among the valid pixels, degrees.
    """

    rms_px: float
    max_px: float
    p99_px: float
    n_pixels: int
    n_unmapped: int
    theta_max_deg: float

    def to_dict(self) -> dict[str, Any]:
        return {"rms_px": self.rms_px, "max_px": self.max_px, "p99_px": self.p99_px,
                "n_pixels": self.n_pixels, "n_unmapped": self.n_unmapped,
                "theta_max_deg": self.theta_max_deg}


def kb_error(source: CameraModel, kb: KannalaBrandt, region: PixelRegion | None = None,
             step: int = 1) -> RefitReport:
    """Pixel error of a KB4 model against the source camera over its valid pixels.

    Args:
        source: the source camera.
        kb: the KB4 model (same image).
        region: source pixels that hold image data (default: the whole image).
        step: evaluate every ``step``-th pixel in each direction (1: every pixel).
    """
    region = region or in_bounds(source.width, source.height)
    uv = _pixel_grid(source.width, source.height)[::step, ::step].reshape(-1, 2)
    uv = uv[region(uv)]
    rays, ok = source.unproject(uv)
    uv, rays = uv[ok], rays[ok]
    proj, ok_kb = kb.project(rays)
    err = np.linalg.norm(proj[ok_kb] - uv[ok_kb], axis=1)
    theta = np.degrees(np.arctan2(np.hypot(rays[:, 0], rays[:, 1]), rays[:, 2]))
    if len(err) == 0:
        return RefitReport(float("nan"), float("nan"), float("nan"), 0, int(len(uv)), 0.0)
    return RefitReport(float(np.sqrt(np.mean(err**2))), float(err.max()),
                       float(np.percentile(err, 99)), int(len(err)), int((~ok_kb).sum()),
                       float(theta.max()))


def refit_kb4(source: CameraModel, region: PixelRegion | None = None, step: int = 4,
              k0: Array | None = None) -> tuple[KannalaBrandt, RefitReport]:
    """Least-squares KB4 model of a fisheye camera over its valid region.

    The parameters ``fx, fy, cx, cy, k1..k4`` minimise the pixel distance between where the
    source puts each sampled pixel and where KB4 projects its ray (Levenberg–Marquardt,
    pixels on a ``step``-pixel grid of the valid region); the report is then computed over
    every valid pixel.

    Args:
        source: the fisheye camera.
        region: source pixels that hold image data (default: the whole image).
        step: sampling grid of the fit, pixels.
        k0: initial ``k1..k4`` (default: the source's first four radial coefficients when it
            has them, else zeros).

    Returns:
        (the KB4 model on the source's image size, its error report).

    Raises:
        ValueError: too few valid pixels to fit.
    """
    region = region or in_bounds(source.width, source.height)
    uv = _pixel_grid(source.width, source.height)[::step, ::step].reshape(-1, 2)
    uv = uv[region(uv)]
    rays, ok = source.unproject(uv)
    uv, rays = uv[ok], rays[ok]
    if len(uv) < 20:
        raise ValueError(f"only {len(uv)} valid pixels to fit a KB4 model")
    if k0 is None:
        k_src = getattr(source, "k", None)
        k0 = (np.asarray(k_src, dtype=np.float64).reshape(-1)[:4] if k_src is not None
              and np.size(k_src) >= 4 else np.zeros(4))
    x0 = np.array([source.fx, source.fy, source.cx, source.cy, *np.asarray(k0, np.float64)])
    W, H = source.width, source.height

    def residual(x: Array) -> Array:
        kb = KannalaBrandt(W, H, x[0], x[1], x[2], x[3], x[4:8])
        proj, _ = kb.project(rays)
        return (proj - uv).ravel()

    sol = least_squares(residual, x0, method="lm", x_scale="jac", xtol=1e-15, ftol=1e-15,
                        gtol=1e-15, max_nfev=2000)
    x = sol.x
    kb = KannalaBrandt(W, H, x[0], x[1], x[2], x[3], x[4:8])
    return kb, kb_error(source, kb, region)
