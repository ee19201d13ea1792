"""The ``mano`` stage: per-frame initialisation, then the full-sequence optimisation of both
wearer hands in the head stage's metric world (the paper's Hand Reconstruction A + C).

Reads ``detect/tracks.jsonl`` (wearer tracks), ``depth/hands.csv`` (wrist ranges) and the
head trajectory; writes the label files ``hands_world.csv``, ``hands_mid.csv`` and
``hands_mano.npz`` (DESIGN 4.4), the per-frame initialisation in the same formats (the
benchmark's "without sequence optimisation" row), and per-frame residuals for QC.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from megovista_core.detect.detections import TRACKS_FILE, read_tracks
from megovista_core.labels.hands_table import HandTrack, write_hands_csv
from megovista_core.labels.trajectory import PoseTrajectory, read_tum
from megovista_core.mano.frame_init import InitParams, WristRanges, init_frames
from megovista_core.mano.layer import hand_layer
from megovista_core.mano.optimise import OptimiseConfig, optimise_sequence
from megovista_core.mano.optimise.observations import HandObservations, SequenceObservations
from megovista_core.pipeline import StageInputs, StageResult, StageSpec, register
from megovista_core.progress import Progress
from megovista_core.recording.reader import Recording

SIDES = ("left", "right")


@dataclass(frozen=True)
class ManoParams:
    """Attributes:
        init: per-frame initialisation. optimise: the sequence objective and solver.
        wrist_surface_offset_m: the depth stage measures the skin at the wrist's pixel
            (DESIGN 4.4); the wrist joint lies this much further along the ray (about half
            the wrist's thickness; measured 11–34 mm, median 22 mm, on the simulator).
    """

    init: InitParams = field(default_factory=InitParams)
    optimise: OptimiseConfig = field(default_factory=OptimiseConfig)
    wrist_surface_offset_m: float = 0.02


def joint_ranges(ranges: WristRanges, offset_m: float) -> WristRanges:
    """Surface ranges of the depth stage shifted to the wrist joint."""
    return WristRanges({k: (r + offset_m, c) for k, (r, c) in ranges.table.items()})


def observations_from_tracks(tracks, ranges: WristRanges, timestamps_ns: np.ndarray) -> SequenceObservations:
    """Per frame and wearer hand: keypoints, confidences, box, score and the wrist range."""
    T = len(timestamps_ns)
    hands = {}
    for side in SIDES:
        kp = np.zeros((T, 21, 2))
        conf = np.zeros((T, 21))
        box = np.zeros((T, 4))
        present = np.zeros(T, bool)
        score = np.ones(T)
        rng = np.full(T, np.nan)
        rconf = np.zeros(T)
        for f, fr in enumerate(tracks):
            for h in fr.hands:
                if h.owner == "wearer" and h.handedness == side:
                    kp[f], conf[f], box[f] = h.keypoints[:, :2], h.keypoints[:, 2], h.bbox
                    present[f] = True
                    score[f] = h.score
                    got = ranges.get(int(timestamps_ns[f]), int(h.track))
                    if got is not None:
                        rng[f], rconf[f] = got
                    break
        hands[side] = HandObservations(kp, conf, box, present, score, rng, rconf)
    return SequenceObservations(timestamps_ns, hands)


def _observed_keypoints(h: HandObservations) -> np.ndarray:
    """(T, 21, 2) float32 MID keypoints of the frames the hand was observed in, NaN elsewhere
    (for the QC's stuck-detector check)."""
    return np.where(h.present[:, None, None], h.keypoints, np.nan).astype(np.float32)


def init_tables(init: dict, traj: PoseTrajectory) -> tuple[dict, dict]:
    """The per-frame initialisation as label tables (MID frame, and world via the head)."""
    mid, world = {}, {}
    for side, fi in init.items():
        ok = fi.valid & np.isfinite(fi.joints).all(axis=(1, 2))
        j_mid = np.where(ok[:, None, None], fi.joints, 0.0)
        R, t = traj.R, traj.t
        j_world = np.einsum("nij,nkj->nki", R, j_mid) + t[:, None, :]
        conf = ok.astype(float)
        mid[side] = HandTrack(fi.timestamps_ns, ok, j_mid, conf)
        world[side] = HandTrack(fi.timestamps_ns, ok, j_world, conf)
    return mid, world


def run(params: ManoParams, inputs: StageInputs, workdir: Path, progress: Progress) -> StageResult:
    with Recording(inputs.recording) as rec:
        calib = rec.calibration
        ts = rec.frame_timestamps_ns
    tracks = read_tracks(inputs.deps["detect"] / TRACKS_FILE, ts)
    ranges = joint_ranges(WristRanges.read_csv(inputs.deps["depth"] / "hands.csv"), params.wrist_surface_offset_m)
    traj = read_tum(inputs.deps["head"] / "head_trajectory.tum")
    mano_dir = inputs.user.get("mano_dir")
    layers = {side: hand_layer(side, mano_dir) for side in SIDES}
    progress(0.02, "per-frame initialisation")
    init = init_frames(tracks, ranges, calib, layers, params.init)
    mid0, world0 = init_tables(init, traj)
    write_hands_csv(workdir / "init_hands_mid.csv", mid0)
    write_hands_csv(workdir / "init_hands_world.csv", world0)
    obs = observations_from_tracks(tracks, ranges, ts)
    progress(0.1, "sequence optimisation")
    result = optimise_sequence(obs, init, traj, calib, layers,
                               params.optimise, progress=lambda f, m="": progress(0.1 + 0.88 * f, m))
    write_hands_csv(workdir / "hands_world.csv", result.hands_table("world"))
    write_hands_csv(workdir / "hands_mid.csv", result.hands_table("mid"))
    np.savez(workdir / "hands_mano.npz", **result.mano_arrays())
    np.savez(workdir / "qc_inputs.npz", timestamps_ns=ts, has_head_pose=result.has_head_pose,
             **{f"{s}_residual": result.hands[s].residual for s in SIDES},
             **{f"{s}_observed": result.hands[s].observed for s in SIDES},
             **{f"{s}_keypoints": _observed_keypoints(obs.hands[s]) for s in SIDES})
    summary = {"model": layers["right"].source, "convergence": result.convergence.to_dict(),
               "init_valid_frames": {s: int(init[s].valid.sum()) for s in SIDES},
               "present_frames": {s: int(result.hands[s].present.sum()) for s in SIDES},
               "observed_frames": {s: int(result.hands[s].observed.sum()) for s in SIDES}}
    (workdir / "mano.json").write_text(json.dumps(summary, indent=2, default=float) + "\n")
    brief = {k: v for k, v in summary.items() if k != "convergence"}
    brief["converged"] = result.convergence.converged
    brief["iterations"] = result.convergence.iterations
    return StageResult(["hands_world.csv", "hands_mid.csv", "hands_mano.npz", "init_hands_mid.csv",
                        "init_hands_world.csv", "qc_inputs.npz", "mano.json"], brief)


SPEC = register(StageSpec("mano", ("ingest", "head", "detect", "depth"), run, ManoParams,
                          user_inputs=("mano_dir",),
                          publishes=(("hands_world.csv", "hands_world.csv"), ("hands_mid.csv", "hands_mid.csv"),
                                     ("hands_mano.npz", "hands_mano.npz"))))
