"""Rotations: exp/log maps, quaternions (w, x, y, z), chordal mean, slerp.

All functions are batch-agnostic: a leading ``(...)`` of any shape is carried through.
Angles are radians.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

Array = NDArray[np.float64]


def hat(w: Array) -> Array:
    """Skew-symmetric matrix of vectors.

    Args:
        w: (..., 3) vectors.

    Returns:
        (..., 3, 3) matrices with ``hat(w) @ v == cross(w, v)``.
    """
    w = np.asarray(w, dtype=np.float64)
    out = np.zeros(w.shape[:-1] + (3, 3))
    out[..., 0, 1], out[..., 0, 2] = -w[..., 2], w[..., 1]
    out[..., 1, 0], out[..., 1, 2] = w[..., 2], -w[..., 0]
    out[..., 2, 0], out[..., 2, 1] = -w[..., 1], w[..., 0]
    return out


def so3_exp(w: Array) -> Array:
    """Rodrigues' formula.

    Args:
        w: (..., 3) axis-angle vectors (radians).

    Returns:
        (..., 3, 3) rotation matrices.
    """
    w = np.asarray(w, dtype=np.float64)
    theta = np.linalg.norm(w, axis=-1)[..., None, None]
    K = hat(w)
    small = theta < 1e-8
    safe = np.where(small, 1.0, theta)
    a = np.where(small, 1.0 - theta**2 / 6.0, np.sin(safe) / safe)
    b = np.where(small, 0.5 - theta**2 / 24.0, (1.0 - np.cos(safe)) / safe**2)
    eye = np.broadcast_to(np.eye(3), K.shape)
    return eye + a * K + b * (K @ K)


def so3_log(R: Array) -> Array:
    """Inverse of :func:`so3_exp`, stable near 0 and near pi (via quaternions).

    Args:
        R: (..., 3, 3) rotation matrices.

    Returns:
        (..., 3) axis-angle vectors with angle in [0, pi].
    """
    q = matrix_to_quat_wxyz(R)
    w = q[..., 0:1]
    v = q[..., 1:]
    q = np.where(w < 0, -q, q)
    w = q[..., 0]
    v = q[..., 1:]
    n = np.linalg.norm(v, axis=-1)
    angle = 2.0 * np.arctan2(n, w)
    small = n < 1e-12
    scale = np.where(small, 2.0 / np.where(w == 0, 1.0, w), angle / np.where(small, 1.0, n))
    return v * scale[..., None]


def angle_between(Ra: Array, Rb: Array) -> Array:
    """Geodesic angle (radians) of ``Ra^T Rb``, computed stably.

    Args:
        Ra: (..., 3, 3) rotations.
        Rb: (..., 3, 3) rotations.

    Returns:
        (...) angles in [0, pi].
    """
    return np.linalg.norm(so3_log(np.swapaxes(Ra, -1, -2) @ Rb), axis=-1)


def quat_wxyz_to_matrix(q: Array) -> Array:
    """Unit quaternion (w, x, y, z) to rotation matrix; the input is normalised first.

    Args:
        q: (..., 4) quaternions.

    Returns:
        (..., 3, 3) rotation matrices.
    """
    q = np.asarray(q, dtype=np.float64)
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    R = np.empty(q.shape[:-1] + (3, 3))
    R[..., 0, 0] = 1 - 2 * (y * y + z * z)
    R[..., 0, 1] = 2 * (x * y - w * z)
    R[..., 0, 2] = 2 * (x * z + w * y)
    R[..., 1, 0] = 2 * (x * y + w * z)
    R[..., 1, 1] = 1 - 2 * (x * x + z * z)
    R[..., 1, 2] = 2 * (y * z - w * x)
    R[..., 2, 0] = 2 * (x * z - w * y)
    R[..., 2, 1] = 2 * (y * z + w * x)
    R[..., 2, 2] = 1 - 2 * (x * x + y * y)
    return R


def matrix_to_quat_wxyz(R: Array) -> Array:
    """Rotation matrix to unit quaternion (w, x, y, z) with w >= 0 (Shepperd's method).

    Args:
        R: (..., 3, 3) rotation matrices.

    Returns:
        (..., 4) unit quaternions.
    """
    R = np.asarray(R, dtype=np.float64)
    m00, m11, m22 = R[..., 0, 0], R[..., 1, 1], R[..., 2, 2]
    tr = m00 + m11 + m22
    # Four candidate parameterisations; choose the numerically largest per element.
    cands = np.stack([
        np.stack([1 + tr, R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0],
                  R[..., 1, 0] - R[..., 0, 1]], -1),
        np.stack([R[..., 2, 1] - R[..., 1, 2], 1 + m00 - m11 - m22, R[..., 0, 1] + R[..., 1, 0],
                  R[..., 0, 2] + R[..., 2, 0]], -1),
        np.stack([R[..., 0, 2] - R[..., 2, 0], R[..., 0, 1] + R[..., 1, 0], 1 - m00 + m11 - m22,
                  R[..., 1, 2] + R[..., 2, 1]], -1),
        np.stack([R[..., 1, 0] - R[..., 0, 1], R[..., 0, 2] + R[..., 2, 0],
                  R[..., 1, 2] + R[..., 2, 1], 1 - m00 - m11 + m22], -1),
    ], -2)  # (..., 4, 4)
    diag = np.stack([1 + tr, 1 + m00 - m11 - m22, 1 - m00 + m11 - m22, 1 - m00 - m11 + m22], -1)
    idx = np.argmax(diag, axis=-1)
    q = np.take_along_axis(cands, idx[..., None, None], axis=-2)[..., 0, :]
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    return np.where(q[..., :1] < 0, -q, q)


def project_to_so3(M: Array) -> Array:
    """Nearest rotation (Frobenius) to each matrix, via SVD.

    Args:
        M: (..., 3, 3) matrices.

    Returns:
        (..., 3, 3) rotations.
    """
    U, _, Vt = np.linalg.svd(M)
    d = np.sign(np.linalg.det(U @ Vt))
    D = np.zeros(M.shape)
    D[..., 0, 0] = 1
    D[..., 1, 1] = 1
    D[..., 2, 2] = d
    return U @ D @ Vt


def chordal_mean(R: Array, weights: Array | None = None) -> Array:
    """Chordal L2 mean of rotations: the rotation nearest to their (weighted) arithmetic mean.

    Args:
        R: (N, 3, 3) rotations.
        weights: optional (N,) non-negative weights.

    Returns:
        (3, 3) rotation.
    """
    R = np.asarray(R, dtype=np.float64)
    w = np.ones(len(R)) if weights is None else np.asarray(weights, dtype=np.float64)
    return project_to_so3(np.einsum("n,nij->ij", w, R))


def slerp(R0: Array, R1: Array, alpha: Array) -> Array:
    """Spherical linear interpolation ``R0 · exp(alpha · log(R0^T R1))``.

    Args:
        R0: (..., 3, 3) start rotations.
        R1: (..., 3, 3) end rotations.
        alpha: (...) fractions in [0, 1].

    Returns:
        (..., 3, 3) interpolated rotations.
    """
    d = so3_log(np.swapaxes(R0, -1, -2) @ R1)
    return R0 @ so3_exp(np.asarray(alpha, dtype=np.float64)[..., None] * d)
