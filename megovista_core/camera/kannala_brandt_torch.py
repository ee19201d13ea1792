"""The Kannala–Brandt model in torch: differentiable projection and unprojection.

Same conventions as :mod:`megovista_core.camera.kannala_brandt`. Functions are batch-agnostic
and differentiable with respect to both points and parameters. ``params`` is the COLMAP
``OPENCV_FISHEYE`` vector ``[fx, fy, cx, cy, k1, k2, k3, k4]``.
"""

from __future__ import annotations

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


def unproject(params: Tensor, uv: Tensor, iters: int = 20) -> Tensor:
    """Unit bearing rays of pixels, by Newton iterations on ``r(θ)``.

    The Newton solve runs without gradient; one final implicit-function step restores the
    exact derivative of θ with respect to pixels and parameters.

    Args:
        params: (8,) or (..., 8) parameters.
        uv: (..., 2) pixels.
        iters: Newton iterations.

    Returns:
        (..., 3) unit rays in the camera frame.
    """
    mx = (uv[..., 0] - params[..., 2]) / params[..., 0]
    my = (uv[..., 1] - params[..., 3]) / params[..., 1]
    r = torch.sqrt((mx * mx + my * my).clamp_min(torch.finfo(uv.dtype).tiny))
    k = params[..., 4:8]
    with torch.no_grad():
        theta = r.detach().clone()
        kd = k.detach()
        rd = r.detach()
        for _ in range(iters):
            theta = theta - (_poly(theta, kd) - rd) / _dpoly(theta, kd)
    # Implicit differentiation: θ* + (r - r(θ*)) / r'(θ*) has the right value and gradient.
    theta = theta + (r - _poly(theta, k)) / _dpoly(theta, k)
    s = torch.sin(theta)
    inv = s / r
    return torch.stack([mx * inv, my * inv, torch.cos(theta)], dim=-1)
