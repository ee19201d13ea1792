"""Pose trajectories and the TUM file format (``t tx ty tz qx qy qz qw``, seconds, metres)."""

from __future__ import annotations

from dataclasses import dataclass
from decimal import Decimal, InvalidOperation
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from megovista_core.errors import InputError
from megovista_core.geometry.so3 import matrix_to_quat_wxyz, quat_wxyz_to_matrix

Array = NDArray[np.float64]


@dataclass(frozen=True)
class PoseTrajectory:
    """Timestamped rigid poses ``target_from_source`` (e.g. ``world_from_rig``).

    Attributes:
        timestamps_ns: (N,) int64, nanoseconds on the recording clock, strictly increasing.
        R: (N, 3, 3) rotations.
        t: (N, 3) translations, metres.
    """

    timestamps_ns: NDArray[np.int64]
    R: Array
    t: Array

    def __post_init__(self) -> None:
        ts = np.asarray(self.timestamps_ns, dtype=np.int64).reshape(-1)
        R = np.asarray(self.R, dtype=np.float64).reshape(-1, 3, 3)
        t = np.asarray(self.t, dtype=np.float64).reshape(-1, 3)
        if not (len(ts) == len(R) == len(t)):
            raise ValueError(f"trajectory arrays disagree: {len(ts)}, {len(R)}, {len(t)}")
        object.__setattr__(self, "timestamps_ns", ts)
        object.__setattr__(self, "R", R)
        object.__setattr__(self, "t", t)

    def __len__(self) -> int:
        return len(self.timestamps_ns)

    @property
    def timestamps_s(self) -> Array:
        return self.timestamps_ns.astype(np.float64) * 1e-9

    def subset(self, mask_or_index: NDArray) -> "PoseTrajectory":
        return PoseTrajectory(self.timestamps_ns[mask_or_index], self.R[mask_or_index],
                              self.t[mask_or_index])

    def inverse(self) -> "PoseTrajectory":
        Rt = np.swapaxes(self.R, -1, -2)
        return PoseTrajectory(self.timestamps_ns, Rt, -np.einsum("nij,nj->ni", Rt, self.t))

    def matrices(self) -> Array:
        T = np.tile(np.eye(4), (len(self), 1, 1))
        T[:, :3, :3] = self.R
        T[:, :3, 3] = self.t
        return T


def _ns_from_seconds_text(text: str) -> int:
    return int((Decimal(text) * 1_000_000_000).to_integral_value())


def format_seconds(ns: int) -> str:
    """Exact decimal seconds of an integer nanosecond timestamp."""
    sign = "-" if ns < 0 else ""
    ns = abs(int(ns))
    return f"{sign}{ns // 1_000_000_000}.{ns % 1_000_000_000:09d}"


def write_tum(path: str | Path, traj: PoseTrajectory) -> None:
    """Write a TUM file; timestamps printed exactly (9 decimals), quaternions ``qx qy qz qw``."""
    q = matrix_to_quat_wxyz(traj.R)
    lines = ["# timestamp tx ty tz qx qy qz qw"]
    for ns, p, qq in zip(traj.timestamps_ns, traj.t, q):
        lines.append(f"{format_seconds(int(ns))} {p[0]:.9f} {p[1]:.9f} {p[2]:.9f} "
                     f"{qq[1]:.12f} {qq[2]:.12f} {qq[3]:.12f} {qq[0]:.12f}")
    Path(path).write_text("\n".join(lines) + "\n")


def read_tum(path: str | Path) -> PoseTrajectory:
    """Read a TUM file (comments ``#`` and blank lines skipped; commas accepted as separators).

    Raises:
        InputError: naming the file and line on a malformed row.
    """
    p = Path(path)
    ts: list[int] = []
    rows: list[list[float]] = []
    try:
        text = p.read_text()
    except OSError as e:
        raise InputError(f"cannot read trajectory {p}: {e}", topic=str(p)) from None
    for lineno, line in enumerate(text.splitlines(), 1):
        s = line.strip()
        if not s or s.startswith("#"):
            continue
        parts = s.replace(",", " ").split()
        if len(parts) != 8:
            raise InputError(f"{p}:{lineno}: expected 8 columns 't tx ty tz qx qy qz qw', "
                             f"got {len(parts)}", topic=str(p), rule="TUM format")
        try:
            ts.append(_ns_from_seconds_text(parts[0]))
            rows.append([float(v) for v in parts[1:]])
        except (InvalidOperation, ValueError):
            raise InputError(f"{p}:{lineno}: not a number", topic=str(p), rule="TUM format") from None
    if not rows:
        raise InputError(f"{p}: no poses", topic=str(p), rule="TUM format")
    a = np.asarray(rows)
    order = np.argsort(np.asarray(ts), kind="stable")
    tsa = np.asarray(ts, dtype=np.int64)[order]
    a = a[order]
    if np.any(np.diff(tsa) <= 0):
        raise InputError(f"{p}: duplicate timestamps", topic=str(p), rule="timestamps unique")
    qwxyz = np.concatenate([a[:, 6:7], a[:, 3:6]], axis=1)
    return PoseTrajectory(tsa, quat_wxyz_to_matrix(qwxyz), a[:, :3])
