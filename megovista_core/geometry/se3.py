"""Rigid transforms with frame-named semantics (COLMAP style: ``b_from_a`` maps a -> b)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Mapping

import numpy as np
from numpy.typing import NDArray

from megovista_core.geometry.so3 import matrix_to_quat_wxyz, project_to_so3, quat_wxyz_to_matrix

Array = NDArray[np.float64]


@dataclass(frozen=True)
class Rigid3:
    """A rigid transform ``x_b = R x_a + t`` (named ``b_from_a`` where it is held).

    Attributes:
        R: (3, 3) rotation.
        t: (3,) translation, metres.
    """

    R: Array
    t: Array

    def __post_init__(self) -> None:
        object.__setattr__(self, "R", np.asarray(self.R, dtype=np.float64).reshape(3, 3))
        object.__setattr__(self, "t", np.asarray(self.t, dtype=np.float64).reshape(3))

    @staticmethod
    def identity() -> "Rigid3":
        return Rigid3(np.eye(3), np.zeros(3))

    @staticmethod
    def from_matrix(T: Array) -> "Rigid3":
        T = np.asarray(T, dtype=np.float64)
        return Rigid3(project_to_so3(T[:3, :3]), T[:3, 3])

    @staticmethod
    def from_qvec_tvec(qvec_wxyz: Any, tvec: Any) -> "Rigid3":
        return Rigid3(quat_wxyz_to_matrix(np.asarray(qvec_wxyz, dtype=np.float64)), tvec)

    @staticmethod
    def from_dict(d: Mapping[str, Any]) -> "Rigid3":
        """From ``{"qvec_wxyz": [w, x, y, z], "tvec": [x, y, z]}``."""
        return Rigid3.from_qvec_tvec(d["qvec_wxyz"], d["tvec"])

    def to_dict(self) -> dict[str, list[float]]:
        return {"qvec_wxyz": [float(v) for v in matrix_to_quat_wxyz(self.R)],
                "tvec": [float(v) for v in self.t]}

    @property
    def qvec_wxyz(self) -> Array:
        return matrix_to_quat_wxyz(self.R)

    def matrix(self) -> Array:
        T = np.eye(4)
        T[:3, :3] = self.R
        T[:3, 3] = self.t
        return T

    def inverse(self) -> "Rigid3":
        return Rigid3(self.R.T, -self.R.T @ self.t)

    def __matmul__(self, other: "Rigid3") -> "Rigid3":
        return Rigid3(self.R @ other.R, self.R @ other.t + self.t)

    def apply(self, x: Array) -> Array:
        """Transform points.

        Args:
            x: (..., 3) points in the source frame.

        Returns:
            (..., 3) points in the target frame.
        """
        return np.asarray(x, dtype=np.float64) @ self.R.T + self.t

    @property
    def center(self) -> Array:
        """Origin of the source frame expressed in the target frame's inverse (``-R^T t``)."""
        return -self.R.T @ self.t


def invert_poses(R: Array, t: Array) -> tuple[Array, Array]:
    """Invert a batch of rigid transforms.

    Args:
        R: (N, 3, 3) rotations.
        t: (N, 3) translations.

    Returns:
        (R^T, -R^T t) with the same shapes.
    """
    Rt = np.swapaxes(R, -1, -2)
    return Rt, -np.einsum("...ij,...j->...i", Rt, t)


def compose_poses(Ra: Array, ta: Array, Rb: Array, tb: Array) -> tuple[Array, Array]:
    """Compose batches ``a ∘ b`` (apply b first).

    Args:
        Ra, ta: (..., 3, 3), (..., 3).
        Rb, tb: (..., 3, 3), (..., 3).

    Returns:
        (Ra Rb, Ra tb + ta).
    """
    return Ra @ Rb, np.einsum("...ij,...j->...i", Ra, tb) + ta
