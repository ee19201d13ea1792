"""A label folder (DESIGN 4.4) read once and aligned on one frame timeline, for the exports.

Every export reads the same :class:`LabelSet`: the head trajectory (``head_trajectory.tum``),
the hands in the world and MID frames (``hands_world.csv``, ``hands_mid.csv``), the MANO
parameters (``hands_mano.npz``), ``qc.json`` and ``manifest.json``. Any of them may be missing
except that a folder needs the head trajectory or the world hands; the frame timeline is the
sorted union of their timestamps (normally they are all "every rig frame" and equal), and each
stream carries a mask of the frames it has.

An optional recording (:class:`RecordingInfo`) adds the MID camera's calibration and images.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterator

import numpy as np
from numpy.typing import NDArray

from megovista_core.camera.kannala_brandt import KannalaBrandt
from megovista_core.errors import InputError
from megovista_core.labels.hands_table import NUM_JOINTS, read_hands_csv
from megovista_core.labels.trajectory import read_tum

HEAD_FILE = "head_trajectory.tum"
HANDS_WORLD_FILE = "hands_world.csv"
HANDS_MID_FILE = "hands_mid.csv"
MANO_FILE = "hands_mano.npz"
QC_FILE = "qc.json"
MANIFEST_FILE = "manifest.json"
SIDES = ("left", "right")
MANO_KEYS = ("global_orient", "hand_pose", "betas", "transl", "present")


@dataclass
class HandLabels:
    """One wearer hand on the label set's timeline (T frames).

    Attributes:
        valid: (T,) the hands CSV has a row at this frame.
        present: (T,) the labels say the hand is there (``present`` = 1).
        confidence: (T,) in [0, 1] (0 where absent or without a row).
        joints_world: (T, 21, 3) metres, world frame (NaN where not present).
        joints_mid: (T, 21, 3) metres, MID camera frame, or None without ``hands_mid.csv``.
    """

    valid: NDArray[np.bool_]
    present: NDArray[np.bool_]
    confidence: NDArray[np.float64]
    joints_world: NDArray[np.float64]
    joints_mid: NDArray[np.float64] | None = None


@dataclass
class ManoLabels:
    """One hand's MANO parameters on the timeline (world frame, DESIGN 4.4).

    Attributes:
        valid: (T,) the npz has this frame.
        global_orient: (T, 3) axis-angle, radians. hand_pose: (T, 45). transl: (T, 3) metres.
        betas: (10,). present: (T,) bool.
    """

    valid: NDArray[np.bool_]
    global_orient: NDArray[np.float64]
    hand_pose: NDArray[np.float64]
    betas: NDArray[np.float64]
    transl: NDArray[np.float64]
    present: NDArray[np.bool_]


@dataclass
class LabelSet:
    """A label folder on one timeline.

    Attributes:
        folder: where it was read from.
        timestamps_ns: (T,) int64, strictly increasing.
        head_valid: (T,) the trajectory has a pose at this frame.
        world_from_rig: (T, 4, 4) (identity where not valid).
        hands: side -> :class:`HandLabels` (empty without ``hands_world.csv``).
        mano: side -> :class:`ManoLabels` (empty without ``hands_mano.npz``).
        qc: ``qc.json`` or None. manifest: ``manifest.json`` or None.
        files: the label files that were read.
    """

    folder: Path
    timestamps_ns: NDArray[np.int64]
    head_valid: NDArray[np.bool_]
    world_from_rig: NDArray[np.float64]
    hands: dict[str, HandLabels] = field(default_factory=dict)
    mano: dict[str, ManoLabels] = field(default_factory=dict)
    qc: dict[str, Any] | None = None
    manifest: dict[str, Any] | None = None
    files: list[str] = field(default_factory=list)

    def __len__(self) -> int:
        return len(self.timestamps_ns)

    @property
    def fps(self) -> float:
        """Frame rate from the median frame interval (0 for a single frame)."""
        if len(self) < 2:
            return 0.0
        return float(1e9 / np.median(np.diff(self.timestamps_ns)))

    @property
    def has_head(self) -> bool:
        return bool(self.head_valid.any())


def _index(timeline: NDArray[np.int64], ts: NDArray[np.int64]) -> NDArray[np.int64]:
    return np.searchsorted(timeline, ts)


def _json(path: Path) -> dict[str, Any] | None:
    if not path.is_file():
        return None
    try:
        value = json.loads(path.read_text())
    except ValueError as e:
        raise InputError(f"{path} is not JSON: {e}", topic=str(path), rule="label JSON") from None
    return value if isinstance(value, dict) else None


def load_labels(folder: str | Path) -> LabelSet:
    """Read a label folder (DESIGN 4.4) onto one timeline.

    Raises:
        InputError: not a folder, neither ``head_trajectory.tum`` nor ``hands_world.csv``, a
            malformed file (named), or MANO arrays whose shapes do not fit their timestamps.
    """
    root = Path(folder)
    if not root.is_dir():
        raise InputError(f"{root} is not a label folder", topic=str(root),
                         rule="a label folder (DESIGN 4.4)")
    files: list[str] = []
    head = read_tum(root / HEAD_FILE) if (root / HEAD_FILE).is_file() else None
    hands_w = read_hands_csv(root / HANDS_WORLD_FILE) if (root / HANDS_WORLD_FILE).is_file() else None
    hands_m = read_hands_csv(root / HANDS_MID_FILE) if (root / HANDS_MID_FILE).is_file() else None
    if head is None and hands_w is None:
        raise InputError(f"{root} has neither {HEAD_FILE} nor {HANDS_WORLD_FILE}", topic=str(root),
                         field=HEAD_FILE, rule="a label folder (DESIGN 4.4)")
    mano_raw = _read_mano(root / MANO_FILE) if (root / MANO_FILE).is_file() else None
    stamps = []
    if head is not None:
        files.append(HEAD_FILE)
        stamps.append(head.timestamps_ns)
    for name, table in ((HANDS_WORLD_FILE, hands_w), (HANDS_MID_FILE, hands_m)):
        if table is not None:
            files.append(name)
            stamps += [table[s].timestamps_ns for s in SIDES if s in table]
    if mano_raw is not None:
        files.append(MANO_FILE)
        stamps.append(mano_raw["timestamps_ns"])
    timeline = np.unique(np.concatenate(stamps)).astype(np.int64)
    T = len(timeline)
    head_valid = np.zeros(T, bool)
    world_from_rig = np.tile(np.eye(4), (T, 1, 1))
    if head is not None:
        i = _index(timeline, head.timestamps_ns)
        head_valid[i] = True
        world_from_rig[i] = head.matrices()
    hands: dict[str, HandLabels] = {}
    for side in SIDES:
        if hands_w is None or side not in hands_w:
            continue
        h = hands_w[side]
        i = _index(timeline, h.timestamps_ns)
        lab = HandLabels(np.zeros(T, bool), np.zeros(T, bool), np.zeros(T),
                         np.full((T, NUM_JOINTS, 3), np.nan))
        lab.valid[i] = True
        lab.present[i] = h.present
        lab.confidence[i] = np.where(h.present, h.confidence, 0.0)
        lab.joints_world[i] = np.where(h.present[:, None, None], h.joints, np.nan)
        if hands_m is not None and side in hands_m:
            m = hands_m[side]
            lab.joints_mid = np.full((T, NUM_JOINTS, 3), np.nan)
            lab.joints_mid[_index(timeline, m.timestamps_ns)] = np.where(
                m.present[:, None, None], m.joints, np.nan)
        hands[side] = lab
    mano: dict[str, ManoLabels] = {}
    if mano_raw is not None:
        i = _index(timeline, mano_raw["timestamps_ns"])
        for side in SIDES:
            if f"{side}_global_orient" not in mano_raw:
                continue
            m = ManoLabels(np.zeros(T, bool), np.zeros((T, 3)), np.zeros((T, 45)),
                           np.asarray(mano_raw[f"{side}_betas"], np.float64).reshape(10),
                           np.zeros((T, 3)), np.zeros(T, bool))
            m.valid[i] = True
            m.global_orient[i] = mano_raw[f"{side}_global_orient"]
            m.hand_pose[i] = mano_raw[f"{side}_hand_pose"]
            m.transl[i] = mano_raw[f"{side}_transl"]
            m.present[i] = mano_raw[f"{side}_present"]
            mano[side] = m
    qc = _json(root / QC_FILE)
    manifest = _json(root / MANIFEST_FILE)
    files += [n for n, v in ((QC_FILE, qc), (MANIFEST_FILE, manifest)) if v is not None]
    return LabelSet(root, timeline, head_valid, world_from_rig, hands, mano, qc, manifest, files)


def _read_mano(path: Path) -> dict[str, np.ndarray]:
    try:
        with np.load(path, allow_pickle=False) as z:
            raw = {k: np.asarray(z[k]) for k in z.files}
    except (OSError, ValueError) as e:
        raise InputError(f"cannot read {path}: {e}", topic=str(path), rule="npz of DESIGN 4.4") from None
    if "timestamps_ns" not in raw:
        raise InputError(f"{path} has no timestamps_ns", topic=str(path), field="timestamps_ns",
                         rule="hands_mano.npz keys (DESIGN 4.4)")
    ts = raw["timestamps_ns"].astype(np.int64).reshape(-1)
    raw["timestamps_ns"] = ts
    if len(ts) > 1 and np.any(np.diff(ts) <= 0):
        raise InputError(f"{path}: timestamps_ns do not increase", topic=str(path),
                         field="timestamps_ns", rule="strictly increasing")
    shapes = {"global_orient": (len(ts), 3), "hand_pose": (len(ts), 45), "betas": (10,),
              "transl": (len(ts), 3), "present": (len(ts),)}
    for side in SIDES:
        if f"{side}_global_orient" not in raw:
            continue
        for key, shape in shapes.items():
            name = f"{side}_{key}"
            if name not in raw or raw[name].shape != shape:
                got = "missing" if name not in raw else str(raw[name].shape)
                raise InputError(f"{path}: {name} is {got}, expected {shape}", topic=str(path),
                                 field=name, rule="hands_mano.npz shapes (DESIGN 4.4)")
        raw[f"{side}_present"] = raw[f"{side}_present"].astype(bool)
    return raw


@dataclass
class RecordingInfo:
    """What an export takes from the recording: the MID calibration and, on demand, images.

    Attributes:
        path: the recording. mid: the MID camera's KB4 model.
        frame_timestamps_ns: (N,) the recording's rig frames.
    """

    path: Path
    mid: KannalaBrandt
    frame_timestamps_ns: NDArray[np.int64]

    @classmethod
    def open(cls, path: str | Path) -> "RecordingInfo":
        from megovista_core.recording.reader import Recording

        with Recording(Path(path)) as rec:
            return cls(Path(path), rec.calibration.mid.model, np.asarray(rec.frame_timestamps_ns))

    def intrinsic(self) -> NDArray[np.float64]:
        """(3, 3) the pinhole part of the MID KB4 model (pixels)."""
        m = self.mid
        return np.array([[m.fx, 0.0, m.cx], [0.0, m.fy, m.cy], [0.0, 0.0, 1.0]])

    def mid_images(self, every: int = 1) -> Iterator[tuple[int, int, str, bytes]]:
        """``(sequence, timestamp_ns, format, encoded bytes)`` of every ``every``-th MID image."""
        from megovista_core.recording.reader import Recording

        with Recording(self.path) as rec:
            for f in rec.iter_frames(cameras=["mid"]):
                if f.sequence % every == 0:
                    yield f.sequence, f.timestamp_ns, f.image_format("mid"), f.encoded("mid")
