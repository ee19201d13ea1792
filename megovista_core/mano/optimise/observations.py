"""What the sequence optimiser reads: per-frame, per-hand observations and initialisations.

The ``mano`` stage fills these from the front end (``detect/tracks.jsonl``: the wearer's
keypoints, boxes and scores after ownership and tracking, and its per-frame MANO regression in
the MID camera frame) and from the depth stage (``depth/hands.csv``: the wrist's range along
its MID ray). All arrays are on the same T rig frames (the MID frames of the recording).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from megovista_core.errors import InputError
from megovista_core.mano.layer import NUM_BETAS

Array = NDArray[np.float64]
BoolArray = NDArray[np.bool_]
HANDS = ("left", "right")


def _f64(a: object, shape: tuple[int, ...], name: str, fill: float | None = None) -> Array:
    if a is None:
        if fill is None:
            raise InputError(f"{name} is required", field=name, rule="required array")
        return np.full(shape, fill)
    out = np.asarray(a, dtype=np.float64)
    if out.shape != shape:
        raise InputError(f"{name} has shape {out.shape}, expected {shape}", field=name,
                         rule=f"shape {shape}")
    return out


@dataclass
class HandObservations:
    """One wearer hand's observations at the T rig frames.

    Attributes:
        keypoints: (T, 21, 2) MID fisheye pixels, joint order of DESIGN 4.5.
        keypoint_conf: (T, 21) per-keypoint confidence in [0, 1].
        boxes: (T, 4) ``u0, v0, u1, v1`` MID pixels.
        present: (T,) the front end observed the hand (a tracked wearer detection).
        score: (T,) detection score in [0, 1] (1 where not reported).
        wrist_range_m: (T,) wrist range from the depth stage (distance from the MID camera
            centre along the wrist's ray), metres; NaN where not measured.
        wrist_range_conf: (T,) its confidence in [0, 1] (0 where not measured).
        wrist_valid_fraction: (T,) fraction of valid depth pixels in the wrist's patch
            (1 where the depth stage does not report it).
        wrist_range_spread_m: (T,) dispersion of the depth samples around the wrist, metres
            (NaN where not reported).
        wrist_range_occluded: (T,) another hand covers the wrist's pixel, nearer (the range
            may be its surface; False where not reported).
    """

    keypoints: Array
    keypoint_conf: Array
    boxes: Array
    present: BoolArray
    score: Array | None = None
    wrist_range_m: Array | None = None
    wrist_range_conf: Array | None = None
    wrist_valid_fraction: Array | None = None
    wrist_range_spread_m: Array | None = None
    wrist_range_occluded: BoolArray | None = None

    def __post_init__(self) -> None:
        self.present = np.asarray(self.present, dtype=bool).reshape(-1)
        T = len(self.present)
        self.keypoints = _f64(self.keypoints, (T, 21, 2), "keypoints")
        self.keypoint_conf = _f64(self.keypoint_conf, (T, 21), "keypoint_conf")
        self.boxes = _f64(self.boxes, (T, 4), "boxes")
        self.score = _f64(self.score, (T,), "score", 1.0)
        self.wrist_range_m = _f64(self.wrist_range_m, (T,), "wrist_range_m", np.nan)
        self.wrist_range_conf = _f64(self.wrist_range_conf, (T,), "wrist_range_conf", 0.0)
        self.wrist_valid_fraction = _f64(self.wrist_valid_fraction, (T,), "wrist_valid_fraction", 1.0)
        self.wrist_range_spread_m = _f64(self.wrist_range_spread_m, (T,), "wrist_range_spread_m",
                                         np.nan)
        self.wrist_range_occluded = _f64(self.wrist_range_occluded, (T,), "wrist_range_occluded", 0.0) > 0

    def __len__(self) -> int:
        return len(self.present)

    @staticmethod
    def empty(num_frames: int) -> HandObservations:
        """A hand that is never observed."""
        T = int(num_frames)
        return HandObservations(np.zeros((T, 21, 2)), np.zeros((T, 21)), np.zeros((T, 4)),
                                np.zeros(T, bool))


@dataclass
class HandInit:
    """One wearer hand's per-frame MANO initialisation over the episode's T MID frames, in the
    MID camera frame: what :func:`~megovista_core.mano.frame_init.init_frames` fits, and where
    the sequence optimiser starts.

    ``layer(global_orient, hand_pose, betas, transl).joints`` are MID-frame joints. The shape
    is per frame; the optimiser uses one shape per hand and episode, :attr:`episode_betas`.

    Attributes:
        global_orient: (T, 3) axis-angle ``mid_from_hand`` (canonical -> MID), radians (0 where
            invalid).
        hand_pose: (T, 45) axis-angle of the 15 finger joints (MANO order).
        betas: (T, NUM_BETAS = 10) shape per frame; a (10,) shape given to the constructor is
            taken for every frame.
        transl: (T, 3) MANO translation in the MID frame, metres.
        valid: (T,) frames with an accepted fit; frames whose parameters are not finite are
            made invalid on construction.
        side: ``left`` / ``right`` ("" when not given).
        timestamps_ns: (T,) MID frame times, or None.
        joints: (T, 21, 3) MID-frame joints, metres, DESIGN 4.5 order (NaN where invalid), or
            None.
        residual_px: (T,) RMS keypoint residual of the fit, pixels (NaN where none), or None.
        track: (T,) the track the hand came from (-1 where none), or None.
        range_source: (T,) 0 none, 1 hand size, 2 depth stage, or None.
        filled: (T,) the hand was interpolated by the tracker, or None.
        source: the hand model used (built-in skeleton or official MANO).
        palm_range_m: (T,) the wrist's range implied by the palm keypoints alone (PnP of the
            mean hand's palm, so it scales with the hand's size; NaN where none), or None.
    """

    global_orient: Array
    hand_pose: Array
    betas: Array
    transl: Array
    valid: BoolArray
    side: str = ""
    timestamps_ns: NDArray[np.int64] | None = None
    joints: Array | None = None
    residual_px: Array | None = None
    track: NDArray[np.int64] | None = None
    range_source: NDArray[np.int8] | None = None
    filled: BoolArray | None = None
    source: str = ""
    palm_range_m: Array | None = None

    def __post_init__(self) -> None:
        self.valid = np.asarray(self.valid, dtype=bool).reshape(-1)
        T = len(self.valid)
        self.global_orient = _f64(self.global_orient, (T, 3), "global_orient")
        self.hand_pose = _f64(self.hand_pose, (T, 45), "hand_pose")
        betas = np.asarray(self.betas, dtype=np.float64)
        if betas.shape == (NUM_BETAS,):
            betas = np.tile(betas, (T, 1))
        self.betas = _f64(betas, (T, NUM_BETAS), "betas")
        self.transl = _f64(self.transl, (T, 3), "transl")
        self.palm_range_m = _f64(self.palm_range_m, (T,), "palm_range_m", fill=np.nan)
        finite = (np.isfinite(self.global_orient).all(1) & np.isfinite(self.hand_pose).all(1)
                  & np.isfinite(self.transl).all(1))
        self.valid = self.valid & finite

    def __len__(self) -> int:
        return len(self.valid)

    @property
    def episode_betas(self) -> Array:
        """(10,) the hand's one shape over the episode: the median of the valid frames' betas
        (the mean shape, zeros, where no frame is valid)."""
        if not np.any(self.valid):
            return np.zeros(NUM_BETAS)
        return np.median(self.betas[self.valid], axis=0)


@dataclass
class SequenceObservations:
    """Both wearer hands over one episode.

    Attributes:
        timestamps_ns: (T,) int64 rig-frame timestamps (strictly increasing).
        hands: ``left``/``right`` -> observations (a missing hand is never observed).
    """

    timestamps_ns: NDArray[np.int64]
    hands: dict[str, HandObservations]

    def __post_init__(self) -> None:
        self.timestamps_ns = np.asarray(self.timestamps_ns, dtype=np.int64).reshape(-1)
        T = len(self.timestamps_ns)
        if T and np.any(np.diff(self.timestamps_ns) <= 0):
            raise InputError("frame timestamps must increase strictly", field="timestamps_ns",
                             rule="strictly increasing")
        for side in self.hands:
            if side not in HANDS:
                raise InputError(f"unknown hand {side!r}", field="hands", rule="left or right")
            if len(self.hands[side]) != T:
                raise InputError(f"{side} observations have {len(self.hands[side])} frames, "
                                 f"expected {T}", field=f"hands.{side}", rule="one row per frame")
        for side in HANDS:
            self.hands.setdefault(side, HandObservations.empty(T))

    def __len__(self) -> int:
        return len(self.timestamps_ns)

    @property
    def frame_period_s(self) -> float:
        """Median frame period, seconds."""
        if len(self.timestamps_ns) < 2:
            return 1.0 / 60.0
        return float(np.median(np.diff(self.timestamps_ns))) * 1e-9
