"""The Kannala–Brandt model in torch: differentiable projection and unprojection.

Same conventions as :mod:`megovista_core.camera.kannala_brandt`. Functions are batch-agnostic
and differentiable with respect to both points and parameters. ``params`` is the COLMAP
``OPENCV_FISHEYE`` vector ``[fx, fy, cx, cy, k1, k2, k3, k4]``.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor


def _poly(theta: Tensor, k: Tensor) -> Tensor:
    t2 = theta * theta
    return theta * (1 + t2 * (k[..., 0] + t2 * (k[..., 1] + t2 * (k[..., 2] + t2 * k[..., 3]))))


def _dpoly(theta: Tensor, k: Tensor) -> Tensor:
    t2 = theta * theta
    return 1 + t2 * (3 * k[..., 0] + t2 * (5 * k[..., 1] + t2 * (7 * k[..., 2] + t2 * 9 * k[..., 3])))


def project(params: Tensor, points: Tensor) -> Tensor:
    """Project camera-frame points to pixels.

    Args:
        params: (8,) or (..., 8) parameters, broadcast against ``points[..., 0]``.
        points: (..., 3) camera-frame points, metres.

    Returns:
        (..., 2) pixels. Validity (θ <= θ_max) is not checked here; see the numpy model.

    Example:
        >>> uv = project(torch.tensor([300., 300, 400, 400, 0, 0, 0, 0]), torch.tensor([0., 0, 1]))
    """
    x, y, z = points[..., 0], points[..., 1], points[..., 2]
    rho2 = x * x + y * y
    near = rho2 < 1e-24 * (z * z).clamp_min(1e-300)
    rho = torch.sqrt(torch.where(near, torch.ones_like(rho2), rho2))
    theta = torch.atan2(rho, z)
    k = params[..., 4:8]
    r = _poly(theta, k)
    # Near the axis r(θ)/ρ -> 1/z; the where keeps gradients finite there.
    z_safe = torch.where(z == 0, torch.ones_like(z), z)
    scale = torch.where(near, 1.0 / z_safe, r / rho)
    u = params[..., 0] * scale * x + params[..., 2]
    v = params[..., 1] * scale * y + params[..., 3]
    return torch.stack([u, v], dim=-1)


def theta_max(k: Tensor, scan: int = 1025, bisect: int = 60) -> Tensor:
    """First θ in (0, π] where ``dr/dθ`` reaches zero, or π (as the numpy model).

    Args:
        k: (..., 4) distortion coefficients (no gradient is taken).
        scan: grid nodes on [0, π] scanned for the first sign change of ``dr/dθ``.
        bisect: bisection steps refining it.

    Returns:
        (...) angles, radians, with ``dr/dθ > 0`` on ``[0, θ_max)``.
    """
    with torch.no_grad():
        kd = k.detach()[..., None, :]  # (..., 1, 4) against the grid (S,)
        grid = torch.linspace(0.0, math.pi, scan, dtype=k.dtype, device=k.device)
        neg = _dpoly(grid, kd) <= 0  # (..., S)
        idx = torch.arange(scan, device=k.device).expand(neg.shape)
        j = torch.where(neg, idx, torch.full_like(idx, scan)).amin(-1)  # (...)
        none = j >= scan
        j = j.clamp(1, scan - 1)
        a, b = grid[j - 1], grid[j]
        kk = k.detach()
        for _ in range(bisect):
            m = 0.5 * (a + b)
            pos = _dpoly(m, kk) > 0
            a = torch.where(pos, m, a)
            b = torch.where(pos, b, m)
        return torch.where(none, torch.full_like(a, math.pi), a)


def _solve_theta(r: Tensor, k: Tensor, iters: int, table: int = 257) -> Tensor:
    """θ in [0, θ_max] with r(θ) = r (clamped to r(θ_max) beyond), without gradient.

    The root is bracketed in a table of r on [0, θ_max]; Newton steps stay inside the
    shrinking bracket and fall back to bisection as in the numpy model (``rtsafe``).
    """
    with torch.no_grad():
        kd = k.detach()
        tmax = theta_max(kd)  # (P...)
        u = torch.linspace(0.0, 1.0, table, dtype=r.dtype, device=r.device)
        grid = tmax[..., None] * u  # (P..., T)
        rg = _poly(grid, kd[..., None, :])
        batch = torch.broadcast_shapes(r.shape, tmax.shape)
        rb = r.detach().expand(batch).contiguous()
        rmax = rg[..., -1].expand(batch)
        rc = torch.minimum(rb.clamp_min(0.0), rmax)
        if rg.dim() == 1:
            i = (torch.searchsorted(rg, rc, right=True) - 1).clamp(0, table - 2)
            lo, hi, r_lo, r_hi = grid[i], grid[i + 1], rg[i], rg[i + 1]
        else:
            rgb = rg.expand(batch + (table,)).contiguous()
            g = grid.expand(batch + (table,))
            i = (torch.searchsorted(rgb, rc[..., None], right=True) - 1).clamp(0, table - 2)
            lo, hi = g.gather(-1, i)[..., 0], g.gather(-1, i + 1)[..., 0]
            r_lo, r_hi = rgb.gather(-1, i)[..., 0], rgb.gather(-1, i + 1)[..., 0]
        span = r_hi - r_lo
        frac = ((rc - r_lo) / torch.where(span > 0, span, torch.ones_like(span))).clamp(0.0, 1.0)
        theta = lo + frac * (hi - lo)
        dx = hi - lo
        dx_old = dx.clone()
        active = torch.ones_like(theta, dtype=torch.bool)
        for _ in range(iters):
            f = _poly(theta, kd) - rc
            hi = torch.where(f > 0, theta, hi)
            lo = torch.where(f <= 0, theta, lo)
            d = _dpoly(theta, kd)
            flat = d <= 1e-12
            new = theta - f / torch.where(flat, torch.ones_like(d), d)
            bad = (flat | (new < lo) | (new > hi) | ~torch.isfinite(new)
                   | ((2.0 * f).abs() > (dx_old * d).abs()))
            # Converged elements are frozen (see the numpy model).
            new = torch.where(active & (f != 0), torch.where(bad, 0.5 * (lo + hi), new), theta)
            dx_old, dx = dx, (new - theta).abs()
            theta = new
            active = active & (dx >= 1e-15)
            if not bool(active.any()):
                break
        return theta


def unproject(params: Tensor, uv: Tensor, iters: int = 20) -> Tensor:
    """Unit bearing rays of pixels, by safeguarded Newton iterations on ``r(θ)``.

    The solve runs without gradient (bracketed Newton on ``[0, θ_max]``, as the numpy model);
    one implicit-function step then restores the exact derivative of θ with respect to pixels
    and parameters without changing its value.

    Args:
        params: (8,) or (..., 8) parameters.
        uv: (..., 2) pixels.
        iters: maximum Newton iterations.

    Returns:
        (..., 3) unit rays in the camera frame. Validity is not checked here: pixels beyond
        ``r(θ_max)`` get the ray at ``θ_max`` (see the numpy model for the mask).
    """
    mx = (uv[..., 0] - params[..., 2]) / params[..., 0]
    my = (uv[..., 1] - params[..., 3]) / params[..., 1]
    r = torch.sqrt((mx * mx + my * my).clamp_min(torch.finfo(uv.dtype).tiny))
    k = params[..., 4:8]
    theta = _solve_theta(r, k, iters)
    # Implicit differentiation: dθ = (dr - ∂r/∂k dk) / r'(θ*); the value stays θ*.
    res = r - _poly(theta, k)
    d = _dpoly(theta, k.detach()).detach()
    d = torch.where(d > 1e-12, d, torch.full_like(d, 1e-12))
    theta = theta + (res - res.detach()) / d
    s = torch.sin(theta)
    inv = s / r
    return torch.stack([mx * inv, my * inv, torch.cos(theta)], dim=-1)
