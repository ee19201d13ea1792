"""Multi-view triangulation from bearing rays: linear (DLT) and Levenberg–Marquardt refinement.

Observations are unit bearing rays ``f`` in each camera's frame (from
:meth:`~megovista_core.camera.kannala_brandt.KannalaBrandt.unproject`), so nothing divides by
``z``: rays beyond 90° from the optical axis (a 190° fisheye) triangulate like any other.
Poses are ``cam_from_world`` (``x_cam = R x_world + t``). Everything is vectorised over points.

Shapes: ``N`` points, ``V`` views. ``rays`` (N, V, 3); ``R`` (V, 3, 3) or (N, V, 3, 3);
``t`` (V, 3) or (N, V, 3); ``mask`` (N, V) bool marks the observations that exist.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from megovista_core.geometry.so3 import hat

Array = NDArray[np.float64]
BoolArray = NDArray[np.bool_]


def _broadcast(rays: Array, R: Array, t: Array, mask: BoolArray | None,
               ) -> tuple[Array, Array, Array, BoolArray]:
    f = np.asarray(rays, dtype=np.float64)
    if f.ndim != 3 or f.shape[-1] not in (2, 3):
        raise ValueError(f"rays must be (N, V, 3) (or (N, V, 2) normalised points), got {f.shape}")
    if f.shape[-1] == 2:
        f = np.concatenate([f, np.ones(f.shape[:-1] + (1,))], axis=-1)
    n = np.linalg.norm(f, axis=-1, keepdims=True)
    f = f / np.where(n > 0, n, 1.0)
    N, V = f.shape[:2]
    R = np.broadcast_to(np.asarray(R, dtype=np.float64), (N, V, 3, 3))
    t = np.broadcast_to(np.asarray(t, dtype=np.float64), (N, V, 3))
    m = np.ones((N, V), bool) if mask is None else np.broadcast_to(np.asarray(mask, bool), (N, V))
    m = m & (n[..., 0] > 0) & np.isfinite(f).all(-1)
    m = m & np.isfinite(R).all((-1, -2)) & np.isfinite(t).all(-1)
    # Unused observations may hold anything (NaN included): zero them so that 0-weights hold.
    f = np.where(m[..., None], f, 0.0)
    R = np.where(m[..., None, None], R, 0.0)
    t = np.where(m[..., None], t, 0.0)
    return f, R, t, m


def depths(points: Array, rays: Array, R: Array, t: Array) -> Array:
    """Signed depth of each point along each observed ray, ``f · (R X + t)``, metres.

    Args:
        points: (N, 3) world points.
        rays: (N, V, 3) unit rays.
        R, t: cam_from_world poses, (V, 3, 3)/(V, 3) or per point (N, V, ...).

    Returns:
        (N, V) depths; negative means the point lies behind the ray's origin.
    """
    f, R, t, _ = _broadcast(rays, R, t, None)
    pc = np.einsum("nvij,nj->nvi", R, np.asarray(points, dtype=np.float64)) + t
    return np.einsum("nvi,nvi->nv", f, pc)


def triangulate_dlt(rays: Array, R: Array, t: Array, mask: BoolArray | None = None,
                    min_views: int = 2, cond_max: float = 1e8) -> tuple[Array, BoolArray]:
    """Linear multi-view triangulation (homogeneous DLT on ``f × (R X + t) = 0``).

    Each observation contributes the three rows ``[f]× [R | t]`` (rank 2) of a (3V, 4)
    system in the homogeneous point, solved by SVD after centring and scaling the world on the
    camera centres. Being algebraic, it weights views by distance; refine with
    :func:`refine_point_lm` for the angular optimum.

    Args:
        rays: (N, V, 3) unit bearings in each camera frame (or (N, V, 2) normalised image
            points ``(x/z, y/z)``, lifted to ``(x, y, 1)``).
        R: (V, 3, 3) or (N, V, 3, 3) cam_from_world rotations.
        t: (V, 3) or (N, V, 3) cam_from_world translations, metres.
        mask: optional (N, V) bool, True where the observation exists.
        min_views: minimum number of observations for a valid point.
        cond_max: a point is invalid when the system's third singular value is below
            ``σ1 / cond_max`` (the solution is not unique: too few rays or no parallax).

    Returns:
        (points, valid): (N, 3) world points (metres; NaN where the solution is at
        infinity) and (N,) mask of points with enough views, a well-conditioned solution,
        and positive depth along every used ray.
    """
    f, R, t, m = _broadcast(rays, R, t, mask)
    N, V = f.shape[:2]
    # Normalise the world: centre on the mean camera centre, unit mean distance.
    centers = -np.einsum("nvji,nvj->nvi", R, t)  # (N, V, 3)
    w = m.astype(np.float64)
    cnt = np.maximum(w.sum(1), 1.0)
    c0 = np.einsum("nv,nvi->ni", w, centers) / cnt[:, None]
    spread = np.einsum("nv,nv->n", w, np.linalg.norm(centers - c0[:, None], axis=-1)) / cnt
    s = np.where(spread > 1e-12, spread, 1.0)
    # x_cam = R (s X' + c0) + t  ∝  R X' + (R c0 + t) / s.
    t_n = (np.einsum("nvij,nj->nvi", R, c0) + t) / s[:, None, None]
    P = np.concatenate([R, t_n[..., None]], axis=-1)  # (N, V, 3, 4)
    A = hat(f) @ P * w[..., None, None]  # (N, V, 3, 4)
    A = A.reshape(N, 3 * V, 4)
    _, sv, Vt = np.linalg.svd(A, full_matrices=True)
    Xh = Vt[:, -1, :]  # (N, 4)
    # With fewer than 4 rows' worth of rank the SVD has fewer singular values than 4.
    sv4 = np.zeros((N, 4))
    sv4[:, : sv.shape[1]] = sv
    hw = Xh[:, 3]
    at_inf = np.abs(hw) < 1e-12 * np.linalg.norm(Xh, axis=-1)
    Xn = Xh[:, :3] / np.where(at_inf, 1.0, hw)[:, None]
    X = np.where(at_inf[:, None], np.nan, Xn * s[:, None] + c0)
    well = sv4[:, 2] > sv4[:, 0] / cond_max
    enough = m.sum(1) >= min_views
    d = depths(np.where(np.isfinite(X), X, 0.0), f, R, t)
    front = np.all((d > 0) | ~m, axis=1)
    valid = enough & well & ~at_inf & front & np.isfinite(X).all(-1)
    return X, valid


def _tangent_basis(f: Array) -> Array:
    """(..., 2, 3) orthonormal rows spanning the plane perpendicular to each unit ``f`` (zeros for
    ``f = 0``)."""
    a = np.where((np.abs(f[..., 0]) < 0.9)[..., None], np.array([1.0, 0, 0]), np.array([0, 1.0, 0]))
    b1 = np.cross(f, a)
    n = np.linalg.norm(b1, axis=-1, keepdims=True)
    b1 = b1 / np.where(n > 0, n, 1.0)  # zero rows for the zeroed (unused) observations
    b2 = np.cross(f, b1)
    return np.stack([b1, b2], axis=-2)


def _residuals(X: Array, f: Array, B: Array, R: Array, t: Array, w: Array,
               jac: bool) -> tuple[Array, Array | None]:
    """Tangent-plane residuals (N, V, 2) and optionally Jacobians (N, V, 2, 3)."""
    p = np.einsum("nvij,nj->nvi", R, X) + t
    norm = np.linalg.norm(p, axis=-1, keepdims=True)
    norm = np.where(norm > 0, norm, 1.0)
    d = p / norm
    r = np.einsum("nvkj,nvj->nvk", B, d) * w[..., None]
    if not jac:
        return r, None
    # dd/dp = (I - d dᵀ) / |p|, dp/dX = R.
    Pm = (np.eye(3) - d[..., :, None] * d[..., None, :]) / norm[..., None]
    J = B @ Pm @ R * w[..., None, None]
    return r, J


def refine_point_lm(points: Array, rays: Array, R: Array, t: Array,
                    mask: BoolArray | None = None, weights: Array | None = None,
                    iters: int = 20, lam0: float = 1e-3, tol: float = 1e-15,
                    ) -> tuple[Array, Array, BoolArray]:
    """Levenberg–Marquardt refinement of points minimising the angular ray error.

    The residual of an observation is the predicted unit bearing ``d = (R X + t) / |R X + t|``
    projected on an orthonormal basis of the tangent plane of the observed ray ``f``: its
    norm is ``sin`` of the angle between ``d`` and ``f`` (≈ the angle in radians for small
    errors), defined for rays in every direction. Each point has its own damping.

    Args:
        points: (N, 3) initial world points (e.g. from :func:`triangulate_dlt`), metres.
        rays: (N, V, 3) observed unit bearings in each camera frame.
        R: (V, 3, 3) or (N, V, 3, 3) cam_from_world rotations.
        t: (V, 3) or (N, V, 3) cam_from_world translations, metres.
        mask: optional (N, V) bool, True where the observation exists.
        weights: optional (N, V) or (V,) residual weights (e.g. 1 / angular sigma).
        iters: maximum LM iterations.
        lam0: initial damping (relative to the Gauss–Newton diagonal).
        tol: stop a point when its relative cost decrease falls below this.

    Returns:
        (points, rms, valid): (N, 3) refined points, (N,) RMS angular residual (radians,
        unweighted, over the used observations) and (N,) mask of finite points with at least
        two observations and positive depth along every used ray.
    """
    f, R, t, m = _broadcast(rays, R, t, mask)
    N, V = f.shape[:2]
    w = m.astype(np.float64)
    if weights is not None:
        w = w * np.broadcast_to(np.asarray(weights, dtype=np.float64), (N, V))
    B = _tangent_basis(f)
    X = np.array(points, dtype=np.float64, copy=True).reshape(N, 3)
    ok = np.isfinite(X).all(-1)
    X[~ok] = 0.0
    lam = np.full(N, lam0)
    r, J = _residuals(X, f, B, R, t, w, jac=True)
    cost = np.einsum("nvk,nvk->n", r, r)
    active = ok.copy()
    for _ in range(iters):
        if not active.any():
            break
        H = np.einsum("nvki,nvkj->nij", J, J)
        g = np.einsum("nvki,nvk->ni", J, r)
        diag = np.einsum("nii->ni", H)
        Hd = H + (lam[:, None] * np.maximum(diag, 1e-12))[..., None] * np.eye(3)
        try:
            dx = -np.linalg.solve(Hd, g[..., None])[..., 0]
        except np.linalg.LinAlgError:
            dx = -np.einsum("nij,nj->ni", np.linalg.pinv(Hd), g)
        dx = np.where(active[:, None] & np.isfinite(dx).all(-1, keepdims=True), dx, 0.0)
        Xn = X + dx
        rn, Jn = _residuals(Xn, f, B, R, t, w, jac=True)
        cn = np.einsum("nvk,nvk->n", rn, rn)
        better = active & (cn < cost)
        X = np.where(better[:, None], Xn, X)
        r = np.where(better[:, None, None], rn, r)
        J = np.where(better[:, None, None, None], Jn, J)
        rel = (cost - cn) / np.maximum(cost, 1e-300)
        converged = better & (rel < tol) | (active & (cost < 1e-30))
        cost = np.where(better, cn, cost)
        lam = np.where(better, lam * 0.3, lam * 10.0)
        active = active & ~converged & (lam < 1e12)
    # Unweighted RMS angle.
    r_u, _ = _residuals(X, f, B, R, t, m.astype(np.float64), jac=False)
    sin_err = np.linalg.norm(r_u, axis=-1)
    cnt = np.maximum(m.sum(1), 1)
    rms = np.sqrt((np.arcsin(np.clip(sin_err, 0.0, 1.0)) ** 2 * m).sum(1) / cnt)
    d = depths(X, f, R, t)
    valid = ok & (m.sum(1) >= 2) & np.isfinite(X).all(-1) & np.all((d > 0) | ~m, axis=1)
    X[~ok] = np.nan
    return X, rms, valid


def triangulate(rays: Array, R: Array, t: Array, mask: BoolArray | None = None,
                weights: Array | None = None, iters: int = 20,
                ) -> tuple[Array, Array, BoolArray]:
    """:func:`triangulate_dlt` followed by :func:`refine_point_lm`.

    Args:
        rays, R, t, mask, weights: as in :func:`refine_point_lm`.
        iters: LM iterations.

    Returns:
        (points (N, 3), rms angle (N,) radians, valid (N,)).
    """
    X0, v0 = triangulate_dlt(rays, R, t, mask)
    X, rms, v = refine_point_lm(np.where(np.isfinite(X0), X0, 0.0), rays, R, t, mask, weights,
                                iters)
    return X, rms, v & v0


def parallax_angle(points: Array, centers: Array, mask: BoolArray | None = None) -> Array:
    """Largest angle subtended at each point by the centres of the cameras observing it.

    Args:
        points: (N, 3) world points.
        centers: (V, 3) or (N, V, 3) camera centres in the world, metres.
        mask: optional (N, V) observation mask.

    Returns:
        (N,) angles in radians (0 with fewer than two observations).
    """
    X = np.asarray(points, dtype=np.float64)
    N = len(X)
    C = np.broadcast_to(np.asarray(centers, dtype=np.float64), (N,) + np.shape(centers)[-2:])
    V = C.shape[1]
    m = np.ones((N, V), bool) if mask is None else np.asarray(mask, bool)
    u = C - X[:, None]
    u = u / np.maximum(np.linalg.norm(u, axis=-1, keepdims=True), 1e-300)
    cos = np.einsum("nai,nbi->nab", u, u)
    sin = np.linalg.norm(np.cross(u[:, :, None], u[:, None, :]), axis=-1)
    pair = m[:, :, None] & m[:, None, :] & ~np.eye(V, dtype=bool)
    ang = np.where(pair, np.arctan2(sin, cos), 0.0)
    return ang.reshape(N, -1).max(-1, initial=0.0)
