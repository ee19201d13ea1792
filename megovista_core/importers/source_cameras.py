"""Camera models of foreign rigs, in numpy: pinhole with radial–tangential distortion and
Project Aria's FISHEYE624. Both share the Kannala–Brandt class's interface (``width``,
``height``, ``fx``, ``fy``, ``cx``, ``cy``, ``project``, ``unproject``, ``pixel_grid_rays``),
so importers resample their images into exact Kannala–Brandt images and the simulator can
render through them. Pixel centres are at integer coordinates (OpenCV, Kalibr, ASL, KITTI and
projectaria_tools agree on this), camera axes are OpenCV's (x right, y down, z forward).

``PinholeRadtan`` (OpenCV ``plumb_bob``, Kalibr ``pinhole-radtan``, ASL ``radial-tangential``),
on the normalised plane ``(a, b) = (x/z, y/z)``, ``s = a² + b²``::

    R  = 1 + k1 s + k2 s² + k3 s³
    xd = a R + 2 p1 a b + p2 (s + 2 a²),   yd = b R + p1 (s + 2 b²) + 2 p2 a b
    u  = fx xd + cx,                       v  = fy yd + cy

``Fisheye624`` (projectaria_tools ``FisheyeRadTanThinPrism<6, true, true, true>``), with
``r = |(a, b)|``, ``θ = atan r`` and ``x_r = θ (1 + k0 θ² + … + k5 θ¹²) (a, b) / r``::

    d = x_r + 2 (x_r·p) x_r + |x_r|² p + (s0 |x_r|² + s1 |x_r|⁴, s2 |x_r|² + s3 |x_r|⁴)
    u = fx d_x + cx,  v = fy d_y + cy

Aria's own parameter vector is ``[f, cx, cy, k0..k5, p0, p1, s0..s3]`` (one focal length).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

Array = NDArray[np.float64]

_NEWTON_ITERS = 30
_SCAN = 4097


def _first_fold(dpoly: Any, upper: float) -> float:
    """First zero of a derivative on (0, upper], found by a scan and bisection; ``upper`` if none."""
    grid = np.linspace(0.0, upper, _SCAN)
    neg = np.flatnonzero(dpoly(grid) <= 0.0)
    if len(neg) == 0:
        return upper
    j = int(neg[0])
    a, b = float(grid[j - 1]), float(grid[j])
    for _ in range(200):
        m = 0.5 * (a + b)
        if m <= a or m >= b:
            break
        if dpoly(np.array(m)) > 0.0:
            a = m
        else:
            b = m
    return a


def _grid(width: int, height: int) -> Array:
    u, v = np.meshgrid(np.arange(width, dtype=np.float64), np.arange(height, dtype=np.float64))
    return np.stack([u, v], axis=-1)


def _solve2(J: Array, r: Array) -> Array:
    """Solve batched 2×2 systems ``J x = r``: J (..., 2, 2), r (..., 2)."""
    a, b, c, d = J[..., 0, 0], J[..., 0, 1], J[..., 1, 0], J[..., 1, 1]
    det = a * d - b * c
    det = np.where(np.abs(det) < 1e-300, 1e-300, det)
    return np.stack([(d * r[..., 0] - b * r[..., 1]) / det,
                     (-c * r[..., 0] + a * r[..., 1]) / det], axis=-1)


@dataclass(frozen=True)
class PinholeRadtan:
    """A pinhole camera with radial–tangential distortion (OpenCV ``plumb_bob``).

    Attributes:
        width, height: image size, pixels.
        fx, fy, cx, cy: pinhole part, pixels.
        dist: (5,) ``[k1, k2, p1, p2, k3]`` (zeros: an undistorted pinhole, e.g. rectified KITTI).
    """

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float
    dist: Array = field(default_factory=lambda: np.zeros(5))

    def __post_init__(self) -> None:
        d = np.zeros(5)
        given = np.asarray(self.dist, dtype=np.float64).reshape(-1)
        if len(given) not in (0, 4, 5):
            raise ValueError(f"radtan coefficients are [k1, k2, p1, p2(, k3)], got {len(given)}")
        d[:len(given)] = given
        object.__setattr__(self, "dist", d)
        object.__setattr__(self, "width", int(self.width))
        object.__setattr__(self, "height", int(self.height))
        for name in ("fx", "fy", "cx", "cy"):
            object.__setattr__(self, name, float(getattr(self, name)))

    @property
    def model_name(self) -> str:
        return "PINHOLE_RADTAN"

    @property
    def r_max(self) -> float:
        """Largest normalised undistorted radius where the radial map ``ρ R(ρ²)`` still grows
        (``inf`` when it never folds; tangential terms are ignored for this bound)."""
        k1, k2, _, _, k3 = self.dist
        d = lambda r: 1 + 3 * k1 * r**2 + 5 * k2 * r**4 + 7 * k3 * r**6  # noqa: E731
        upper = 1e3
        fold = _first_fold(d, upper)
        return math.inf if fold >= upper else fold

    def distort(self, ab: Array) -> tuple[Array, Array]:
        """Distorted normalised coordinates and their Jacobian.

        Args:
            ab: (..., 2) undistorted normalised coordinates ``(x/z, y/z)``.

        Returns:
            (d (..., 2), J (..., 2, 2) = ∂d/∂ab).
        """
        k1, k2, p1, p2, k3 = self.dist
        a, b = ab[..., 0], ab[..., 1]
        s = a * a + b * b
        R = 1 + s * (k1 + s * (k2 + s * k3))
        dR = k1 + s * (2 * k2 + 3 * k3 * s)  # dR/ds
        xd = a * R + 2 * p1 * a * b + p2 * (s + 2 * a * a)
        yd = b * R + p1 * (s + 2 * b * b) + 2 * p2 * a * b
        J = np.empty(ab.shape[:-1] + (2, 2))
        J[..., 0, 0] = R + 2 * a * a * dR + 2 * p1 * b + 6 * p2 * a
        J[..., 0, 1] = 2 * a * b * dR + 2 * p1 * a + 2 * p2 * b
        J[..., 1, 0] = J[..., 0, 1]
        J[..., 1, 1] = R + 2 * b * b * dR + 6 * p1 * b + 2 * p2 * a
        return np.stack([xd, yd], axis=-1), J

    def project(self, points: Array) -> tuple[Array, Array]:
        """Project camera-frame points.

        Args:
            points: (..., 3) metres.

        Returns:
            (uv (..., 2) pixels, valid (...)): valid where ``z > 0`` and the radius lies
            inside :attr:`r_max`. Bounds are not checked.
        """
        p = np.asarray(points, dtype=np.float64)
        z = p[..., 2]
        front = z > 1e-12 * np.linalg.norm(p, axis=-1)
        zs = np.where(front, z, 1.0)
        ab = p[..., :2] / zs[..., None]
        d, _ = self.distort(ab)
        uv = np.stack([self.fx * d[..., 0] + self.cx, self.fy * d[..., 1] + self.cy], axis=-1)
        valid = front & (np.hypot(ab[..., 0], ab[..., 1]) < self.r_max)
        return uv, valid

    def unproject(self, uv: Array) -> tuple[Array, Array]:
        """Unit rays of pixels by Newton iterations on the distortion.

        Args:
            uv: (..., 2) pixels.

        Returns:
            (rays (..., 3) unit, camera frame; valid (...)): valid where the iteration
            converged (residual < 1e-12 of the normalised plane) inside :attr:`r_max`.
        """
        uv = np.asarray(uv, dtype=np.float64)
        target = np.stack([(uv[..., 0] - self.cx) / self.fx, (uv[..., 1] - self.cy) / self.fy],
                          axis=-1)
        ab = target.copy()
        rmax = self.r_max
        for _ in range(_NEWTON_ITERS):
            d, J = self.distort(ab)
            step = _solve2(J, target - d)
            ab = ab + step
            if rmax < math.inf:  # keep iterates inside the monotone region
                r = np.hypot(ab[..., 0], ab[..., 1])
                over = r > rmax
                ab = np.where(over[..., None], ab * (0.999 * rmax / np.where(over, r, 1.0))[..., None], ab)
            if np.all(np.abs(step) < 1e-15):
                break
        d, _ = self.distort(ab)
        res = np.abs(d - target).max(axis=-1)
        valid = (res < 1e-12) & np.isfinite(ab).all(axis=-1) & (np.hypot(ab[..., 0], ab[..., 1]) < rmax)
        rays = np.concatenate([ab, np.ones(ab.shape[:-1] + (1,))], axis=-1)
        rays /= np.linalg.norm(rays, axis=-1, keepdims=True)
        return rays, valid

    def pixel_grid_rays(self) -> tuple[Array, Array]:
        """Rays of every pixel centre: (H, W, 3) and (H, W)."""
        return self.unproject(_grid(self.width, self.height))

    def describe(self) -> dict[str, Any]:
        return {"model": self.model_name, "width": self.width, "height": self.height,
                "fx": self.fx, "fy": self.fy, "cx": self.cx, "cy": self.cy,
                "dist_k1_k2_p1_p2_k3": [float(v) for v in self.dist]}


@dataclass(frozen=True)
class Fisheye624:
    """Project Aria's FISHEYE624 (6 radial, 2 tangential, 4 thin-prism coefficients).

    Attributes:
        width, height: image size, pixels.
        fx, fy, cx, cy: pixels (Aria uses one focal length: ``fx == fy``).
        k: (6,) radial ``k0..k5``. p: (2,) tangential. s: (4,) thin prism.
    """

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float
    k: Array = field(default_factory=lambda: np.zeros(6))
    p: Array = field(default_factory=lambda: np.zeros(2))
    s: Array = field(default_factory=lambda: np.zeros(4))

    def __post_init__(self) -> None:
        for name, n in (("k", 6), ("p", 2), ("s", 4)):
            object.__setattr__(self, name, np.asarray(getattr(self, name), dtype=np.float64).reshape(n))
        object.__setattr__(self, "width", int(self.width))
        object.__setattr__(self, "height", int(self.height))
        for name in ("fx", "fy", "cx", "cy"):
            object.__setattr__(self, name, float(getattr(self, name)))

    @staticmethod
    def from_aria_params(params: Array, width: int, height: int) -> "Fisheye624":
        """From projectaria_tools' ``[f, cx, cy, k0..k5, p0, p1, s0..s3]`` (15 values)."""
        q = np.asarray(params, dtype=np.float64).reshape(-1)
        if len(q) != 15:
            raise ValueError(f"FISHEYE624 has 15 parameters, got {len(q)}")
        return Fisheye624(width, height, q[0], q[0], q[1], q[2], q[3:9], q[9:11], q[11:15])

    @property
    def model_name(self) -> str:
        return "FISHEYE624"

    def _radial(self, theta: Array) -> Array:
        t2 = theta * theta
        acc = np.zeros_like(theta)
        for c in self.k[::-1]:
            acc = (acc + c) * t2
        return theta * (1.0 + acc)

    def _dradial(self, theta: Array) -> Array:
        t2 = theta * theta
        out = np.ones_like(theta)
        pw = t2
        for i, c in enumerate(self.k):
            out = out + (2 * i + 3) * c * pw
            pw = pw * t2
        return out

    @property
    def theta_max(self) -> float:
        """Largest angle from the axis where the radial map still grows (< π/2)."""
        return _first_fold(self._dradial, 0.5 * math.pi * (1 - 1e-9))

    def _tangential(self, xr: Array) -> tuple[Array, Array]:
        p0, p1 = self.p
        s0, s1, s2, s3 = self.s
        x, y = xr[..., 0], xr[..., 1]
        q = x * x + y * y
        dot = 2 * (x * p0 + y * p1)
        d = np.stack([x + dot * x + q * p0 + s0 * q + s1 * q * q,
                      y + dot * y + q * p1 + s2 * q + s3 * q * q], axis=-1)
        g0 = s0 + 2 * s1 * q
        g1 = s2 + 2 * s3 * q
        J = np.empty(xr.shape[:-1] + (2, 2))
        J[..., 0, 0] = 1 + dot + 2 * x * p0 + 2 * p0 * x + 2 * g0 * x
        J[..., 0, 1] = 2 * x * p1 + 2 * p0 * y + 2 * g0 * y
        J[..., 1, 0] = 2 * y * p0 + 2 * p1 * x + 2 * g1 * x
        J[..., 1, 1] = 1 + dot + 2 * y * p1 + 2 * p1 * y + 2 * g1 * y
        return d, J

    def project(self, points: Array) -> tuple[Array, Array]:
        """Project camera-frame points.

        Args:
            points: (..., 3) metres.

        Returns:
            (uv (..., 2), valid (...)): valid in front of the camera (``z > 0``) and within
            :attr:`theta_max`. Bounds and Aria's valid radius are not checked.
        """
        pt = np.asarray(points, dtype=np.float64)
        z = pt[..., 2]
        front = z > 1e-12 * np.linalg.norm(pt, axis=-1)
        ab = pt[..., :2] / np.where(front, z, 1.0)[..., None]
        r = np.hypot(ab[..., 0], ab[..., 1])
        theta = np.arctan(r)
        small = r < np.finfo(np.float64).eps
        # x_r = θ_d(θ) (a, b) / r, with its limit (a, b) at the axis.
        xr = np.where(small[..., None], ab,
                      (self._radial(theta) / np.where(small, 1.0, r))[..., None] * ab)
        d, _ = self._tangential(xr)
        uv = np.stack([self.fx * d[..., 0] + self.cx, self.fy * d[..., 1] + self.cy], axis=-1)
        return uv, front & (theta <= self.theta_max)

    def unproject(self, uv: Array) -> tuple[Array, Array]:
        """Unit rays of pixels (Newton on the tangential/prism part, then on the radial map).

        Args:
            uv: (..., 2) pixels.

        Returns:
            (rays (..., 3) unit, valid (...)): valid where both iterations converged within
            :attr:`theta_max`.
        """
        uv = np.asarray(uv, dtype=np.float64)
        target = np.stack([(uv[..., 0] - self.cx) / self.fx, (uv[..., 1] - self.cy) / self.fy],
                          axis=-1)
        xr = target.copy()
        for _ in range(_NEWTON_ITERS):
            d, J = self._tangential(xr)
            step = _solve2(J, target - d)
            xr = xr + step
            if np.all(np.abs(step) < 1e-15):
                break
        d, _ = self._tangential(xr)
        ok = np.abs(d - target).max(axis=-1) < 1e-12
        rd = np.hypot(xr[..., 0], xr[..., 1])
        tmax = self.theta_max
        rd_max = float(self._radial(np.array(tmax)))
        ok &= rd <= rd_max * (1 + 1e-12)
        rc = np.clip(rd, 0.0, rd_max)
        theta = np.clip(rc, 0.0, tmax)
        for _ in range(_NEWTON_ITERS):
            f = self._radial(theta) - rc
            step = f / np.maximum(self._dradial(theta), 1e-12)
            theta = np.clip(theta - step, 0.0, tmax)
            if np.all(np.abs(step) < 1e-15):
                break
        ok &= np.abs(self._radial(theta) - rc) < 1e-12
        small = rd < 1e-15
        inv = np.where(small, 0.0, 1.0 / np.where(small, 1.0, rd))
        st = np.sin(theta)
        rays = np.stack([st * xr[..., 0] * inv, st * xr[..., 1] * inv, np.cos(theta)], axis=-1)
        return rays, ok & np.isfinite(rays).all(axis=-1)

    def pixel_grid_rays(self) -> tuple[Array, Array]:
        """Rays of every pixel centre: (H, W, 3) and (H, W)."""
        return self.unproject(_grid(self.width, self.height))

    def describe(self) -> dict[str, Any]:
        return {"model": self.model_name, "width": self.width, "height": self.height,
                "fx": self.fx, "fy": self.fy, "cx": self.cx, "cy": self.cy,
                "k": [float(v) for v in self.k], "p": [float(v) for v in self.p],
                "s": [float(v) for v in self.s]}
