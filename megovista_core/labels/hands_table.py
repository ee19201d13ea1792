"""Per-hand joint tables and their CSV files (DESIGN 4.3 ``hands.csv`` and 4.4 labels).

Label files: ``timestamp,hand,present,confidence,j0x,j0y,j0z,…,j20z``; the reference
``hands.csv`` has no ``confidence`` column. ``timestamp`` is an integer, nanoseconds.
"""

from __future__ import annotations

import csv
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from megovista_core.errors import InputError

NUM_JOINTS = 21
JOINT_COLUMNS = [f"j{j}{a}" for j in range(NUM_JOINTS) for a in "xyz"]
LABEL_HEADER = ["timestamp", "hand", "present", "confidence", *JOINT_COLUMNS]
REFERENCE_HEADER = ["timestamp", "hand", "present", *JOINT_COLUMNS]
WEARER_HANDS = ("left", "right")


@dataclass
class HandTrack:
    """One hand over time.

    Attributes:
        timestamps_ns: (T,) int64.
        present: (T,) bool.
        joints: (T, 21, 3) metres (NaN where absent is allowed).
        confidence: (T,) in [0, 1].
    """

    timestamps_ns: NDArray[np.int64]
    present: NDArray[np.bool_]
    joints: NDArray[np.float64]
    confidence: NDArray[np.float64] = field(default=None)  # type: ignore[assignment]

    def __post_init__(self) -> None:
        self.timestamps_ns = np.asarray(self.timestamps_ns, dtype=np.int64).reshape(-1)
        T = len(self.timestamps_ns)
        self.present = np.asarray(self.present, dtype=bool).reshape(T)
        self.joints = np.asarray(self.joints, dtype=np.float64).reshape(T, NUM_JOINTS, 3)
        if self.confidence is None:
            self.confidence = self.present.astype(np.float64)
        self.confidence = np.asarray(self.confidence, dtype=np.float64).reshape(T)

    def __len__(self) -> int:
        return len(self.timestamps_ns)


HandsTable = dict[str, HandTrack]


def write_hands_csv(path: str | Path, hands: HandsTable, with_confidence: bool = True) -> None:
    """Write hands, rows ordered by timestamp then hand name. Absent rows keep their joints
    if finite, else are written as zeros (``present`` = 0 says they mean nothing)."""
    names = sorted(hands)
    rows: list[tuple[int, str, list[str]]] = []
    for name in names:
        h = hands[name]
        for i in range(len(h)):
            j = h.joints[i].reshape(-1)
            j = np.where(np.isfinite(j), j, 0.0)
            vals = [str(int(h.present[i]))]
            if with_confidence:
                vals.append(f"{h.confidence[i]:.4f}")
            vals.extend(f"{v:.6f}" for v in j)
            rows.append((int(h.timestamps_ns[i]), name, vals))
    rows.sort(key=lambda r: (r[0], r[1]))
    header = LABEL_HEADER if with_confidence else REFERENCE_HEADER
    with open(path, "w", newline="") as f:
        f.write(",".join(header) + "\n")
        for ts, name, vals in rows:
            f.write(f"{ts},{name}," + ",".join(vals) + "\n")


def read_hands_csv(path: str | Path) -> HandsTable:
    """Read a label or reference hands CSV (``confidence`` column optional).

    Raises:
        InputError: naming the file, line and column on a malformed row.
    """
    p = Path(path)
    per: dict[str, tuple[list[int], list[bool], list[float], list[list[float]]]] = {}
    try:
        f = open(p, newline="")
    except OSError as e:
        raise InputError(f"cannot read {p}: {e}", topic=str(p)) from None
    with f:
        reader = csv.reader(f)
        try:
            header = [h.strip() for h in next(reader)]
        except StopIteration:
            raise InputError(f"{p}: empty file", topic=str(p), rule="hands CSV header") from None
        has_conf = "confidence" in header
        expected = LABEL_HEADER if has_conf else REFERENCE_HEADER
        if header != expected:
            raise InputError(f"{p}: header must be {','.join(expected[:5])},…,j20z",
                             topic=str(p), field="header", rule="hands CSV header")
        for lineno, row in enumerate(reader, 2):
            if not row:
                continue
            if len(row) != len(expected):
                raise InputError(f"{p}:{lineno}: {len(row)} columns, expected {len(expected)}",
                                 topic=str(p), rule="hands CSV columns")
            try:
                ts = int(row[0])
                name = row[1].strip()
                present = bool(int(row[2]))
                k = 3
                conf = float(row[3]) if has_conf else float(present)
                k = 4 if has_conf else 3
                joints = [float(v) for v in row[k:]]
            except ValueError:
                raise InputError(f"{p}:{lineno}: not a number (timestamp must be an integer, ns)",
                                 topic=str(p), rule="hands CSV values") from None
            lst = per.setdefault(name, ([], [], [], []))
            lst[0].append(ts)
            lst[1].append(present)
            lst[2].append(conf)
            lst[3].append(joints)
    out: HandsTable = {}
    for name, (ts, pr, cf, js) in per.items():
        tsa = np.asarray(ts, dtype=np.int64)
        order = np.argsort(tsa, kind="stable")
        if np.any(np.diff(tsa[order]) <= 0):
            raise InputError(f"{p}: duplicate timestamps for hand {name}", topic=str(p),
                             rule="one row per hand and timestamp")
        out[name] = HandTrack(tsa[order], np.asarray(pr)[order],
                              np.asarray(js, dtype=np.float64)[order].reshape(-1, NUM_JOINTS, 3),
                              np.asarray(cf)[order])
    return out
