"""The ``mano`` stage: per-frame initialisation, then the full-sequence optimisation of both
wearer hands in the head stage's metric world (the paper's Hand Reconstruction A + C).

Reads ``detect/tracks.jsonl`` (wearer tracks), ``depth/hands.csv`` (wrist ranges) and the
head trajectory; writes the label files ``hands_world.csv``, ``hands_mid.csv`` and
``hands_mano.npz`` (DESIGN 4.4), the per-frame initialisation in the same formats (the
benchmark's "without sequence optimisation" row), and per-frame residuals for QC.
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Collection

import numpy as np

from megovista_core.depth.stage import HANDS_FILE as DEPTH_HANDS_FILE
from megovista_core.detect.detections import TRACKS_FILE, FrameDetections, read_tracks
from megovista_core.head.stage import TRAJECTORY_FILE, read_trajectory
from megovista_core.labels.hands_table import HandTrack, write_hands_csv
from megovista_core.labels.npz import save_npz
from megovista_core.labels.trajectory import PoseTrajectory
from megovista_core.mano.frame_init import InitParams, WristRanges, init_frames
from megovista_core.mano.layer import hand_layer
from megovista_core.mano.optimise import OptimiseConfig, optimise_sequence
from megovista_core.mano.optimise.observations import HandObservations, SequenceObservations
from megovista_core.params import Params, bad
from megovista_core.progress import Progress
from megovista_core.recording.reader import Recording
from megovista_core.stage import StageInputs, StageResult, StageSpec, UserInput, register

SIDES = ("left", "right")
HANDS_WORLD_FILE = "hands_world.csv"
HANDS_MID_FILE = "hands_mid.csv"
MANO_FILE = "hands_mano.npz"
INIT_MID_FILE = "init_hands_mid.csv"
INIT_WORLD_FILE = "init_hands_world.csv"
QC_INPUTS_FILE = "qc_inputs.npz"  # per-frame residuals, observation masks, observed keypoints
SUMMARY_FILE = "mano.json"


def check_mano_dir(path: Path, recording: Path) -> None:
    """The official MANO folder loads for both sides (``MANO_RIGHT.pkl`` / ``MANO_LEFT.pkl``)."""
    for side in SIDES:
        hand_layer(side, path)


MANO_DIR = UserInput(name="mano_dir", kind="dir", source="plugin", check=check_mano_dir,
                     help="a folder with the official MANO_RIGHT.pkl / MANO_LEFT.pkl "
                          "(default: the built-in MANO-compatible skeleton)")


@dataclass(frozen=True, kw_only=True)
class ManoParams(Params):
    """Attributes:
        init: per-frame initialisation. optimise: the sequence objective and solver.
        wrist_surface_offset_m: the depth stage measures the skin at the wrist's pixel
            (DESIGN 4.4); the wrist joint lies this much further along the ray (about half
            the wrist's thickness; measured 11–34 mm, median 22 mm, on the simulator).
        occluded_range_margin: a wearer wrist's range is covered where its pixel lies in
            another tracked hand's box (the wearer's other hand crossing in front, a
            bystander's) and the range is not at least this fraction nearer than that hand's
            own range: the surface measured there may be the other hand's (its fingers lie
            behind its wrist). The per-frame initialisation does not use a covered range; the
            sequence optimiser only where it agrees with the hand's image size
            (``SelectionConfig.occluded_size_tolerance``). None: no range is covered.
    """

    init: InitParams = field(default_factory=InitParams)
    optimise: OptimiseConfig = field(default_factory=OptimiseConfig)
    wrist_surface_offset_m: float = 0.02
    occluded_range_margin: float | None = 0.05

    def validate(self) -> None:
        if self.occluded_range_margin is not None and not 0 <= self.occluded_range_margin < 1:
            raise bad("occluded_range_margin", "must be in [0, 1) or None")


def covered_ranges(tracks: list[FrameDetections], ranges: WristRanges, margin: float) -> set[tuple[int, int]]:
    """The (timestamp, track) of wearer ranges measured where another tracked hand's box
    covers the wrist's pixel and the range is not at least ``margin`` nearer than that hand's
    own (or it has none): ``ManoParams.occluded_range_margin``."""
    out = set()
    for fr in tracks:
        for h in fr.hands:
            mine = ranges.get(fr.timestamp_ns, h.track)
            if h.owner != "wearer" or mine is None:
                continue
            u, v = float(h.keypoints[0, 0]), float(h.keypoints[0, 1])
            for g in fr.hands:
                if g is h or not (g.bbox[0] <= u <= g.bbox[2] and g.bbox[1] <= v <= g.bbox[3]):
                    continue
                theirs = ranges.get(fr.timestamp_ns, g.track)
                if theirs is None or mine[0] > (1.0 - margin) * theirs[0]:
                    out.add((int(fr.timestamp_ns), int(h.track)))
                    break
    return out


def joint_ranges(ranges: WristRanges, offset_m: float) -> WristRanges:
    """Surface ranges of the depth stage shifted to the wrist joint."""
    return WristRanges({k: (r + offset_m, c) for k, (r, c) in ranges.table.items()})


def observations_from_tracks(tracks, ranges: WristRanges, timestamps_ns: np.ndarray,
                             covered: Collection[tuple[int, int]] = ()) -> SequenceObservations:
    """Per frame and wearer hand: keypoints, confidences, box, score and the wrist range
    (flagged where ``covered`` holds its (timestamp, track))."""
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
        occluded = np.zeros(T, bool)
        for f, fr in enumerate(tracks):
            for h in fr.hands:
                if h.owner == "wearer" and h.handedness == side:
                    kp[f], conf[f], box[f] = h.keypoints[:, :2], h.keypoints[:, 2], h.bbox
                    present[f] = True
                    score[f] = h.score
                    got = ranges.get(int(timestamps_ns[f]), int(h.track))
                    if got is not None:
                        rng[f], rconf[f] = got
                        occluded[f] = (int(timestamps_ns[f]), int(h.track)) in covered
                    break
        hands[side] = HandObservations(kp, conf, box, present, score, rng, rconf,
                                       wrist_range_occluded=occluded)
    return SequenceObservations(timestamps_ns, hands)


def _observed_keypoints(h: HandObservations) -> np.ndarray:
    """(T, 21, 2) float32 MID keypoints of the frames the hand was observed in, NaN elsewhere
    (for the QC's stuck-detector check)."""
    return np.where(h.present[:, None, None], h.keypoints, np.nan).astype(np.float32)


def held_back_segments(folder: Path) -> list[dict]:
    """The observations the sequence optimiser's segment step held back, from the stage's
    ``mano.json`` (``side``, inclusive ``frames``, ``reason``)."""
    return json.loads((folder / SUMMARY_FILE).read_text())["convergence"]["segments"]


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
    measured = WristRanges.read_csv(inputs.deps["depth"] / DEPTH_HANDS_FILE)
    covered = (set() if params.occluded_range_margin is None
               else covered_ranges(tracks, measured, params.occluded_range_margin))
    ranges = joint_ranges(measured, params.wrist_surface_offset_m)
    uncovered = WristRanges({k: v for k, v in ranges.table.items() if k not in covered})
    traj = read_trajectory(inputs.deps["head"])
    mano_dir = inputs.user.get("mano_dir")
    layers = {side: hand_layer(side, mano_dir) for side in SIDES}
    progress(0.02, "per-frame initialisation")
    t0 = time.perf_counter()
    init = init_frames(tracks, uncovered, calib, layers, params.init)
    init_s = time.perf_counter() - t0
    mid0, world0 = init_tables(init, traj)
    write_hands_csv(workdir / INIT_MID_FILE, mid0)
    write_hands_csv(workdir / INIT_WORLD_FILE, world0)
    obs = observations_from_tracks(tracks, ranges, ts, covered)
    progress(0.1, "sequence optimisation")
    result = optimise_sequence(obs, init, traj, calib, layers,
                               params.optimise, progress=lambda f, m="": progress(0.1 + 0.88 * f, m))
    write_hands_csv(workdir / HANDS_WORLD_FILE, result.hands_table("world"))
    write_hands_csv(workdir / HANDS_MID_FILE, result.hands_table("mid"))
    save_npz(workdir / MANO_FILE, **result.mano_arrays())
    save_npz(workdir / QC_INPUTS_FILE, timestamps_ns=ts, has_head_pose=result.has_head_pose,
             **{f"{s}_residual": result.hands[s].residual for s in SIDES},
             **{f"{s}_observed": result.hands[s].observed for s in SIDES},
             **{f"{s}_keypoints": _observed_keypoints(obs.hands[s]) for s in SIDES})
    summary = {"model": layers["right"].source, "convergence": result.convergence.to_dict(),
               "init_valid_frames": {s: int(init[s].valid.sum()) for s in SIDES},
               "present_frames": {s: int(result.hands[s].present.sum()) for s in SIDES},
               "observed_frames": {s: int(result.hands[s].observed.sum()) for s in SIDES},
               "covered_ranges": len(covered)}
    (workdir / SUMMARY_FILE).write_text(json.dumps(summary, indent=2, default=float) + "\n")
    brief = {k: v for k, v in summary.items() if k != "convergence"}
    brief["converged"] = result.convergence.converged
    brief["iterations"] = result.convergence.iterations
    brief["timings_s"] = {"init": round(init_s, 2), **result.convergence.timings_s(),
                          "optimise": round(result.convergence.wall_s, 2)}
    return StageResult(list(OUTPUTS), brief)


OUTPUTS = (HANDS_WORLD_FILE, HANDS_MID_FILE, MANO_FILE, INIT_MID_FILE, INIT_WORLD_FILE, QC_INPUTS_FILE,
           SUMMARY_FILE)
SPEC = register(StageSpec(
    name="mano", deps=("ingest", "head", "detect", "depth"), run=run, params_type=ManoParams,
    inputs=(MANO_DIR,), writes=OUTPUTS,
    reads=(("head", TRAJECTORY_FILE), ("detect", TRACKS_FILE), ("depth", DEPTH_HANDS_FILE)),
    publishes=((HANDS_WORLD_FILE, HANDS_WORLD_FILE), (HANDS_MID_FILE, HANDS_MID_FILE), (MANO_FILE, MANO_FILE))))
