"""Fixtures for the geometry tests (float64 throughout)."""

from __future__ import annotations

import numpy as np
import pytest

from megovista_core.geometry.so3 import quat_wxyz_to_matrix, so3_exp


def random_rotations(rng: np.random.Generator, n: int) -> np.ndarray:
    """(n, 3, 3) rotations uniform on SO(3) (normalised Gaussian quaternions)."""
    return quat_wxyz_to_matrix(rng.normal(size=(n, 4)))


@pytest.fixture()
def rng() -> np.random.Generator:
    """A seeded generator (fresh per test)."""
    return np.random.default_rng(20240611)


@pytest.fixture()
def rand_rot():
    """:func:`random_rotations`."""
    return random_rotations


@pytest.fixture()
def ring_cameras() -> tuple[np.ndarray, np.ndarray]:
    """Six cam_from_world poses on a 1 m ring looking at the origin, some with z-axis away.

    Returns:
        (R, t): (6, 3, 3), (6, 3).
    """
    Rs, ts = [], []
    for i in range(6):
        a = 2 * np.pi * i / 6
        c = np.array([np.cos(a), np.sin(a), 0.3 * (i % 2)])
        z = -c / np.linalg.norm(c)  # optical axis towards the origin
        x = np.cross([0.0, 0.0, 1.0], z)
        x /= np.linalg.norm(x)
        y = np.cross(z, x)
        R = np.stack([x, y, z])  # rows: camera axes in world => cam_from_world rotation
        if i % 3 == 2:
            R = so3_exp(np.array([0.0, np.pi * 0.6, 0.0])) @ R  # looks away: points behind it
        Rs.append(R)
        ts.append(-R @ c)
    return np.array(Rs), np.array(ts)
