"""Readers for foreign trajectory formats, with evo 1.38.1's reading semantics.

The project's own files go through :mod:`megovista_core.labels`; these readers exist for the
peer check against evo on public benchmark files, so they keep what evo keeps: timestamps as
float seconds parsed from the text, positions and quaternions as written (quaternions are
normalised only when turned into matrices), KITTI matrices as written (not re-orthonormalised).

Formats:
    TUM: ``t tx ty tz qx qy qz qw`` (seconds, metres), ``#`` comments.
    EuRoC ground truth CSV: ``t_ns, px, py, pz, qw, qx, qy, qz, ...`` (ns, metres), ``#`` comments.
    KITTI odometry: 12 numbers per line, the first three rows of a 4x4 pose, no timestamps.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from megovista_core.errors import InputError
from megovista_core.geometry.so3 import quat_wxyz_to_matrix

Array = NDArray[np.float64]


@dataclass(frozen=True)
class ForeignTrajectory:
    """Poses as a foreign file holds them.

    Attributes:
        poses: (N, 4, 4) homogeneous ``world_from_body`` matrices (rotation part as read for
            KITTI, from the normalised quaternion otherwise).
        timestamps_s: (N,) float seconds, or ``None`` for a path without time (KITTI).
        name: the source, for messages.
    """

    poses: Array
    timestamps_s: Array | None
    name: str = ""

    def __len__(self) -> int:
        return len(self.poses)

    @property
    def positions(self) -> Array:
        """(N, 3) metres."""
        return self.poses[:, :3, 3]

    def subset(self, idx: NDArray[np.int64]) -> "ForeignTrajectory":
        ts = None if self.timestamps_s is None else self.timestamps_s[idx]
        return ForeignTrajectory(self.poses[idx], ts, self.name)


def _rows(path: str | Path, delimiter: str | None, min_cols: int, exact: bool) -> Array:
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8-sig")
    except OSError as e:
        raise InputError(f"cannot read {p}: {e}", topic=str(p)) from None
    rows: list[list[float]] = []
    for lineno, line in enumerate(text.splitlines(), 1):
        if line.startswith("#") or not line.strip():
            continue
        parts = [s for s in (line.split(delimiter) if delimiter else line.split()) if s.strip()]
        if (exact and len(parts) != min_cols) or len(parts) < min_cols:
            raise InputError(f"{p}:{lineno}: expected {'' if exact else 'at least '}{min_cols} "
                             f"columns, got {len(parts)}", topic=str(p), rule="trajectory format")
        try:
            rows.append([float(s) for s in parts])
        except ValueError:
            raise InputError(f"{p}:{lineno}: not a number", topic=str(p),
                             rule="trajectory format") from None
    if not rows:
        raise InputError(f"{p}: no poses", topic=str(p), rule="trajectory format")
    width = min(len(r) for r in rows)
    return np.asarray([r[:width] for r in rows], dtype=np.float64)


def _poses(xyz: Array, q_wxyz: Array) -> Array:
    T = np.tile(np.eye(4), (len(xyz), 1, 1))
    T[:, :3, :3] = quat_wxyz_to_matrix(q_wxyz)
    T[:, :3, 3] = xyz
    return T


def read_tum_seconds(path: str | Path) -> ForeignTrajectory:
    """A TUM file with float-second timestamps (rows kept in file order, as evo does).

    Raises:
        InputError: a row without 8 numbers.
    """
    m = _rows(path, None, 8, exact=True)
    q_wxyz = np.concatenate([m[:, 7:8], m[:, 4:7]], axis=1)
    return ForeignTrajectory(_poses(m[:, 1:4], q_wxyz), m[:, 0].copy(), str(path))


def read_euroc_csv(path: str | Path) -> ForeignTrajectory:
    """EuRoC MAV ``state_groundtruth_estimate0/data.csv`` (ns timestamps -> seconds = ns / 1e9).

    Raises:
        InputError: a row with fewer than 8 numbers.
    """
    m = _rows(path, ",", 8, exact=False)
    return ForeignTrajectory(_poses(m[:, 1:4], m[:, 4:8]), np.divide(m[:, 0], 1e9), str(path))


def read_kitti_poses(path: str | Path) -> ForeignTrajectory:
    """KITTI odometry poses (3x4 per line, matrices kept exactly as written).

    Raises:
        InputError: a row without 12 numbers.
    """
    m = _rows(path, None, 12, exact=True)
    T = np.tile(np.eye(4), (len(m), 1, 1))
    T[:, :3, :] = m.reshape(-1, 3, 4)
    return ForeignTrajectory(T, None, str(path))
