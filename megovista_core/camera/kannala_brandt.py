"""The Kannala–Brandt fisheye model (OpenCV ``fisheye`` / COLMAP ``OPENCV_FISHEYE``), numpy.

A camera-frame point ``X = (x, y, z)`` (OpenCV axes: x right, y down, z forward) at angle
``θ = atan2(ρ, z)`` from the optical axis, ``ρ = sqrt(x² + y²)``, lands at distorted radius
``r(θ) = θ (1 + k1 θ² + k2 θ⁴ + k3 θ⁶ + k4 θ⁸)`` on the normalised plane, then

    u = fx · r(θ) · x / ρ + cx,      v = fy · r(θ) · y / ρ + cy.

``θ`` is taken with ``atan2`` so points beyond 90° (a 190° lens) project too. The model is
valid on ``0 <= θ <= θ_max``, where ``θ_max`` is the first stationary point of ``r`` (or π):
past it the mapping folds back and cannot be inverted; those points and pixels are masked.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass, field
from typing import Any, Mapping

import numpy as np
from numpy.typing import NDArray

Array = NDArray[np.float64]

MODEL_NAME = "KANNALA_BRANDT4"
_TABLE_SIZE = 1025  # nodes of the r(θ) table that brackets the inverse
_SCAN_SIZE = 4097  # nodes of the scan of dr/dθ on [0, π] for θ_max


def _poly(theta: Array, k: Array) -> Array:
    t2 = theta * theta
    return theta * (1.0 + t2 * (k[0] + t2 * (k[1] + t2 * (k[2] + t2 * k[3]))))


def _dpoly(theta: Array, k: Array) -> Array:
    t2 = theta * theta
    return 1.0 + t2 * (3 * k[0] + t2 * (5 * k[1] + t2 * (7 * k[2] + t2 * 9 * k[3])))


def max_valid_angle(k: Array) -> float:
    """First θ in (0, π] where ``dr/dθ`` reaches zero, or π if it never does.

    ``dr/dθ`` is scanned on a fine grid of [0, π] for its first sign change, which is then
    bisected to machine precision (``np.roots`` on the polynomial is unreliable when the
    leading coefficients are tiny).

    Args:
        k: (4,) distortion coefficients.

    Returns:
        The largest angle (radians) for which the model is a bijection from 0; ``dr/dθ > 0``
        on ``[0, θ_max)``.
    """
    k = np.asarray(k, dtype=np.float64).reshape(4)
    grid = np.linspace(0.0, math.pi, _SCAN_SIZE)
    neg = np.flatnonzero(_dpoly(grid, k) <= 0.0)
    if len(neg) == 0:
        return math.pi
    j = int(neg[0])  # >= 1 since dr/dθ(0) = 1
    a, b = float(grid[j - 1]), float(grid[j])
    for _ in range(200):
        m = 0.5 * (a + b)
        if m <= a or m >= b:
            break
        if _dpoly(np.array(m), k) > 0.0:
            a = m
        else:
            b = m
    return a


def image_mask(uv: Array, width: int, height: int, margin: float = 0.0) -> NDArray[np.bool_]:
    """Mask of pixels ``(..., 2)`` inside ``[margin, W - margin) × [margin, H - margin)`` of an
    image whose pixel centres are at integers (it spans [-0.5, W - 0.5))."""
    uv = np.asarray(uv, dtype=np.float64)
    return ((uv[..., 0] >= -0.5 + margin) & (uv[..., 0] < width - 0.5 - margin)
            & (uv[..., 1] >= -0.5 + margin) & (uv[..., 1] < height - 0.5 - margin))


def pixel_grid(width: int, height: int) -> Array:
    """(H, W, 2) every pixel centre ``(u, v)``."""
    u, v = np.meshgrid(np.arange(width, dtype=np.float64), np.arange(height, dtype=np.float64))
    return np.stack([u, v], axis=-1)


@dataclass(frozen=True)
class KannalaBrandt:
    """One Kannala–Brandt camera.

    Attributes:
        width: image width, pixels.
        height: image height, pixels.
        fx, fy, cx, cy: pinhole part, pixels.
        k: (4,) distortion coefficients k1..k4.
    """

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float
    k: Array = field(default_factory=lambda: np.zeros(4))

    def __post_init__(self) -> None:
        object.__setattr__(self, "k", np.asarray(self.k, dtype=np.float64).reshape(4))
        object.__setattr__(self, "width", int(self.width))
        object.__setattr__(self, "height", int(self.height))
        for name in ("fx", "fy", "cx", "cy"):
            object.__setattr__(self, name, float(getattr(self, name)))

    # ------------------------------------------------------------------ helpers
    @property
    def params(self) -> Array:
        """COLMAP ``OPENCV_FISHEYE`` parameter vector ``[fx, fy, cx, cy, k1, k2, k3, k4]``."""
        return np.array([self.fx, self.fy, self.cx, self.cy, *self.k])

    @functools.cached_property
    def theta_max(self) -> float:
        """Largest valid angle from the optical axis, radians (computed once per model)."""
        return max_valid_angle(self.k)

    @functools.cached_property
    def _radius_table(self) -> tuple[Array, Array]:
        """``(θ grid, r(θ))`` on ``[0, θ_max]``, where r increases monotonically."""
        grid = np.linspace(0.0, self.theta_max, _TABLE_SIZE)
        return grid, _poly(grid, self.k)

    def radius(self, theta: Array) -> Array:
        """Distorted normalised radius ``r(θ)``."""
        return _poly(np.asarray(theta, dtype=np.float64), self.k)

    def theta_from_radius(self, r: Array, iters: int = 30) -> tuple[Array, Array]:
        """Invert ``r(θ)`` by safeguarded Newton iterations.

        The root is first bracketed in a table of ``r`` on ``[0, θ_max]`` (where ``r`` is
        monotone); Newton steps are kept inside that shrinking bracket, and a step that leaves
        it, meets ``r' = 0`` or fails to halve the step before the last is replaced by
        bisection (Numerical Recipes' ``rtsafe``).

        Args:
            r: (...) distorted normalised radii (>= 0).
            iters: maximum Newton iterations.

        Returns:
            (θ, valid): (...) angles in [0, θ_max], radians, and a mask that is False where
            ``r`` exceeds ``r(θ_max)`` (or is negative or not finite).
        """
        r = np.asarray(r, dtype=np.float64)
        tmax = self.theta_max
        rmax = float(_poly(np.array(tmax), self.k))
        # A relative 1e-12 slack keeps the pixel of a ray at exactly θ_max valid despite the
        # rounding of (u - cx) / fx.
        valid = (r >= 0) & (r <= rmax * (1.0 + 1e-12)) & np.isfinite(r)
        rc = np.clip(np.where(valid, r, 0.0), 0.0, rmax)
        # Bracket and start from a table of r on [0, θ_max], where r increases monotonically:
        # Newton then starts within one cell of the root (θ = r is far off for steep lenses).
        grid, rg = self._radius_table
        i = np.clip(np.searchsorted(rg, rc, side="right") - 1, 0, _TABLE_SIZE - 2)
        lo, hi = grid[i], grid[i + 1]
        span = rg[i + 1] - rg[i]
        frac = np.clip((rc - rg[i]) / np.where(span > 0, span, 1.0), 0.0, 1.0)
        theta = lo + frac * (hi - lo)
        dx = hi - lo  # last step
        dx_old = dx.copy()  # the step before it
        active = np.ones(theta.shape, dtype=bool)
        for _ in range(iters):
            f = _poly(theta, self.k) - rc
            # Bracket update keeps Newton inside [lo, hi] where r is monotone.
            hi = np.where(f > 0, theta, hi)
            lo = np.where(f <= 0, theta, lo)
            d = _dpoly(theta, self.k)
            flat = d <= 1e-12
            new = theta - f / np.where(flat, 1.0, d)
            # Bisect where r' vanishes (θ_max), Newton leaves the bracket or converges slower
            # than bisection would (it can otherwise ping-pong across a concave r).
            bad = (flat | (new < lo) | (new > hi) | ~np.isfinite(new)
                   | (np.abs(2.0 * f) > np.abs(dx_old * d)))
            # Converged elements are frozen: the step test would otherwise bisect them away
            # while others in the batch still iterate.
            new = np.where(active & (f != 0), np.where(bad, 0.5 * (lo + hi), new), theta)
            dx_old, dx = dx, np.abs(new - theta)
            theta = new
            active &= dx >= 1e-15
            if not active.any():
                break
        return theta, valid

    # ------------------------------------------------------------------ model
    def project(self, points: Array) -> tuple[Array, Array]:
        """Project camera-frame points.

        Args:
            points: (..., 3) points in the camera frame, metres.

        Returns:
            (uv, valid): (..., 2) pixels and (...) mask of points with θ <= θ_max and not at
            the camera centre. Pixels outside the image bounds are still returned as valid
            projections; use :meth:`in_image` for bounds.
        """
        p = np.asarray(points, dtype=np.float64)
        x, y, z = p[..., 0], p[..., 1], p[..., 2]
        rho = np.hypot(x, y)
        theta = np.arctan2(rho, z)
        r = _poly(theta, self.k)
        small = rho < 1e-12 * np.maximum(np.abs(z), 1e-300)
        # r/ρ, with its limit 1/z (1 + k1θ²...) ≈ 1/z as ρ -> 0 in front of the camera.
        scale = np.where(small, 1.0 / np.where(z == 0, 1.0, z), r / np.where(small, 1.0, rho))
        u = self.fx * scale * x + self.cx
        v = self.fy * scale * y + self.cy
        norm = np.sqrt(rho * rho + z * z)
        valid = (theta <= self.theta_max) & (norm > 0) & ~(small & (z <= 0))
        return np.stack([u, v], axis=-1), valid

    def unproject(self, uv: Array) -> tuple[Array, Array]:
        """Unit bearing rays of pixels.

        Args:
            uv: (..., 2) pixels.

        Returns:
            (rays, valid): (..., 3) unit vectors in the camera frame and (...) mask of pixels
            whose radius lies within ``r(θ_max)``.
        """
        uv = np.asarray(uv, dtype=np.float64)
        mx = (uv[..., 0] - self.cx) / self.fx
        my = (uv[..., 1] - self.cy) / self.fy
        r = np.hypot(mx, my)
        theta, valid = self.theta_from_radius(r)
        s = np.sin(theta)
        small = r < 1e-15
        inv = np.where(small, 0.0, 1.0 / np.where(small, 1.0, r))
        rays = np.stack([s * mx * inv, s * my * inv, np.cos(theta)], axis=-1)
        return rays, valid

    def project_jacobian(self, points: Array) -> Array:
        """Jacobian of :meth:`project` with respect to the point.

        Args:
            points: (..., 3) camera-frame points (not at the optical axis' origin).

        Returns:
            (..., 2, 3) ``d(u, v) / d(x, y, z)``.
        """
        p = np.asarray(points, dtype=np.float64)
        x, y, z = p[..., 0], p[..., 1], p[..., 2]
        rho2 = x * x + y * y
        rho = np.sqrt(rho2)
        n2 = rho2 + z * z
        theta = np.arctan2(rho, z)
        r = _poly(theta, self.k)
        dr = _dpoly(theta, self.k)
        near = rho < 1e-9 * np.maximum(np.abs(z), 1e-300)
        rho_s = np.where(near, 1.0, rho)
        # s = r(θ)/ρ ; ds/dρ and ds/dz through θ(ρ, z).
        s = np.where(near, 1.0 / z, r / rho_s)
        dtheta_drho = z / n2
        dtheta_dz = -rho / n2
        ds_drho = np.where(near, 0.0, (dr * dtheta_drho * rho_s - r) / rho_s**2)
        ds_dz = np.where(near, -1.0 / (z * z), dr * dtheta_dz / rho_s)
        drho_dx = np.where(near, 0.0, x / rho_s)
        drho_dy = np.where(near, 0.0, y / rho_s)
        J = np.empty(p.shape[:-1] + (2, 3))
        J[..., 0, 0] = self.fx * (s + x * ds_drho * drho_dx)
        J[..., 0, 1] = self.fx * (x * ds_drho * drho_dy)
        J[..., 0, 2] = self.fx * (x * ds_dz)
        J[..., 1, 0] = self.fy * (y * ds_drho * drho_dx)
        J[..., 1, 1] = self.fy * (s + y * ds_drho * drho_dy)
        J[..., 1, 2] = self.fy * (y * ds_dz)
        return J

    def in_image(self, uv: Array, margin: float = 0.0) -> Array:
        """Mask of pixels inside ``[margin, W - margin) × [margin, H - margin)``.

        Pixel centres are at integer coordinates; the image spans [-0.5, W - 0.5).
        """
        return image_mask(uv, self.width, self.height, margin)

    def pixel_grid_rays(self) -> tuple[Array, Array]:
        """Rays of every pixel centre.

        Returns:
            (rays, valid): (H, W, 3) and (H, W).
        """
        return self.unproject(pixel_grid(self.width, self.height))

    # ------------------------------------------------------------------ I/O
    def to_dict(self) -> dict[str, Any]:
        return {"model": MODEL_NAME, "width": self.width, "height": self.height,
                "fx": self.fx, "fy": self.fy, "cx": self.cx, "cy": self.cy,
                "k": [float(v) for v in self.k]}

    @staticmethod
    def from_dict(d: Mapping[str, Any]) -> "KannalaBrandt":
        return KannalaBrandt(int(d["width"]), int(d["height"]), float(d["fx"]), float(d["fy"]),
                             float(d["cx"]), float(d["cy"]), np.asarray(d["k"], dtype=np.float64))

    def scaled(self, factor: float) -> "KannalaBrandt":
        """The same lens on an image resized by ``factor`` (pixel centres at integers)."""
        w = int(round(self.width * factor))
        h = int(round(self.height * factor))
        sx, sy = w / self.width, h / self.height
        return KannalaBrandt(w, h, self.fx * sx, self.fy * sy, (self.cx + 0.5) * sx - 0.5,
                             (self.cy + 0.5) * sy - 0.5, self.k)
