"""Umeyama's closed-form similarity between point sets."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

Array = NDArray[np.float64]


@dataclass(frozen=True)
class Sim3:
    """``y ≈ s R x + t``.

    Attributes:
        s: scale.
        R: (3, 3) rotation.
        t: (3,) translation.
    """

    s: float
    R: Array
    t: Array

    def apply(self, x: Array) -> Array:
        return self.s * np.asarray(x, dtype=np.float64) @ self.R.T + self.t


def umeyama(x: Array, y: Array, with_scale: bool = True) -> Sim3:
    """Least-squares similarity mapping ``x`` onto ``y`` (Umeyama 1991), as evo computes it.

    Args:
        x: (N, 3) source points.
        y: (N, 3) target points.
        with_scale: fit the scale; otherwise ``s = 1``.

    Returns:
        The transform with ``y ≈ s R x + t``.

    Raises:
        ValueError: fewer than 3 points or mismatched shapes.
    """
    x = np.asarray(x, dtype=np.float64)
    y = np.asarray(y, dtype=np.float64)
    if x.shape != y.shape or x.ndim != 2 or x.shape[1] != 3 or len(x) < 3:
        raise ValueError(f"umeyama needs two (N>=3, 3) arrays, got {x.shape} and {y.shape}")
    mx, my = x.mean(0), y.mean(0)
    xc, yc = x - mx, y - my
    var_x = (xc**2).sum() / len(x)
    cov = yc.T @ xc / len(x)
    U, d, Vt = np.linalg.svd(cov)
    S = np.eye(3)
    if np.linalg.det(U) * np.linalg.det(Vt) < 0:
        S[2, 2] = -1
    R = U @ S @ Vt
    s = float(np.trace(np.diag(d) @ S) / var_x) if with_scale else 1.0
    t = my - s * R @ mx
    return Sim3(s, R, t)
