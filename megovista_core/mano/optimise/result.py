"""What the sequence optimiser returns: per-frame MANO parameters in the world and MID frames,
per-frame residuals, and a convergence record."""

from __future__ import annotations

from dataclasses import asdict, dataclass, field

import numpy as np
from numpy.typing import NDArray

from megovista_core.labels.hands_table import HandsTable, HandTrack
from megovista_core.mano.optimise.selection import HandSelection
from megovista_core.mano.optimise.solver import SolveRecord

Array = NDArray[np.float64]
BoolArray = NDArray[np.bool_]


@dataclass
class HandSequence:
    """One hand's optimised trajectory at the T rig frames.

    Attributes:
        side: ``left`` or ``right``.
        present: (T,) frames with a published hand (inside a track: observed frames and
            gaps of at most ``max_gap_frames`` between them, with a head pose).
        observed: (T,) frames with a confident observation (see the selection).
        confidence: (T,) in [0, 1]; 0 where absent.
        global_orient_world, transl_world: (T, 3) MANO root in the world frame.
        global_orient_mid, transl_mid: (T, 3) the same in the MID camera frame.
        hand_pose: (T, 45) finger pose (frame-independent).
        betas: (10,) shape.
        joints_world, joints_mid: (T, 21, 3) metres, OpenPose order.
        residual: (T,) per-frame RMS of the observation residuals after the solve (σ units);
            NaN where the frame has no observation.
        selection: the observation selection that fed the solve.
        Arrays hold NaN where the hand is absent.
    """

    side: str
    present: BoolArray
    observed: BoolArray
    confidence: Array
    global_orient_world: Array
    transl_world: Array
    global_orient_mid: Array
    transl_mid: Array
    hand_pose: Array
    betas: Array
    joints_world: Array
    joints_mid: Array
    residual: Array
    selection: HandSelection | None = None


@dataclass
class ChunkRecord:
    """One chunk of the solve.

    Attributes:
        index: chunk number. frames: [start, stop) frame range. owned: [start, stop) frames
            this chunk's solution was taken for.
        solve: the solver's record.
    """

    index: int
    frames: tuple[int, int]
    owned: tuple[int, int]
    solve: SolveRecord


@dataclass
class ConvergenceRecord:
    """How the whole solve went.

    Attributes:
        method: the solver.
        chunks: per-chunk records, in order.
        shape_pass: the shape pass' record (None if not run).
        wall_s: seconds for the whole call.
        skipped_tracks: tracks dropped (too short, or no initialisation anywhere in them).
        segments: inconsistent segments dropped from the solve (``side``, inclusive
            ``frames``, ``reason``: ``track_jump``/``range_jump`` before it, ``collapsed``
            after an IRLS round).
        resolves: the IRLS re-solves, one record each.
    """

    method: str
    chunks: list[ChunkRecord] = field(default_factory=list)
    shape_pass: SolveRecord | None = None
    wall_s: float = 0.0
    skipped_tracks: int = 0
    segments: list[dict] = field(default_factory=list)
    resolves: list[SolveRecord] = field(default_factory=list)

    @property
    def converged(self) -> bool:
        """Every chunk stopped on a tolerance."""
        return all(c.solve.converged for c in self.chunks)

    @property
    def iterations(self) -> int:
        return sum(c.solve.iterations for c in self.chunks)

    def timings_s(self) -> dict[str, float]:
        """Seconds of wall time per step: the shape pass, the chunks, the IRLS re-solves, and
        the rest of the call (selection, warm starts, assembling)."""
        shape = self.shape_pass.wall_s if self.shape_pass is not None else 0.0
        chunks = sum(c.solve.wall_s for c in self.chunks)
        resolves = sum(r.wall_s for r in self.resolves)
        return {"shape_pass": round(shape, 2), "chunks": round(chunks, 2), "resolves": round(resolves, 2),
                "other": round(max(self.wall_s - shape - chunks - resolves, 0.0), 2)}

    def to_dict(self) -> dict:
        """JSON-ready summary (for the stage's summary / manifest)."""
        return {"method": self.method, "converged": self.converged, "iterations": self.iterations,
                "wall_s": round(self.wall_s, 3), "skipped_tracks": self.skipped_tracks,
                "shape_pass": None if self.shape_pass is None else asdict(self.shape_pass),
                "segments": list(self.segments),
                "resolves": [asdict(r) for r in self.resolves],
                "chunks": [{"index": c.index, "frames": list(c.frames), "owned": list(c.owned),
                            **asdict(c.solve)} for c in self.chunks]}


@dataclass
class SequenceResult:
    """Both hands over the episode.

    Attributes:
        timestamps_ns: (T,) rig-frame timestamps.
        hands: side -> trajectory.
        has_head_pose: (T,) frames with a head pose (the world frame exists there).
        convergence: the solver's record.
    """

    timestamps_ns: NDArray[np.int64]
    hands: dict[str, HandSequence]
    has_head_pose: BoolArray
    convergence: ConvergenceRecord

    def hands_table(self, frame: str = "world") -> HandsTable:
        """The labels' hand table (DESIGN 4.4 ``hands_world.csv`` / ``hands_mid.csv``).

        Args:
            frame: ``world`` or ``mid``.
        """
        if frame not in ("world", "mid"):
            raise ValueError("frame must be 'world' or 'mid'")
        out: HandsTable = {}
        for side, h in self.hands.items():
            j = h.joints_world if frame == "world" else h.joints_mid
            out[side] = HandTrack(self.timestamps_ns, h.present, np.where(h.present[:, None, None], j, np.nan),
                                  np.where(h.present, h.confidence, 0.0))
        return out

    def mano_arrays(self) -> dict[str, np.ndarray]:
        """The arrays of ``hands_mano.npz`` (DESIGN 4.4): world-frame parameters per hand."""
        out: dict[str, np.ndarray] = {"timestamps_ns": self.timestamps_ns}
        for side, h in self.hands.items():
            out[f"{side}_global_orient"] = h.global_orient_world
            out[f"{side}_hand_pose"] = h.hand_pose
            out[f"{side}_betas"] = h.betas
            out[f"{side}_transl"] = h.transl_world
            out[f"{side}_present"] = h.present
        return out
