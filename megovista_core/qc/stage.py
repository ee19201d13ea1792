"""The ``qc`` stage (DESIGN 6): the gates over the stages' outputs, ``qc.json``.

Only ``pass`` publishes (the service's QC task decides on this file). Gates: frozen fingers
and solver spikes on the hand labels, the fitted scale by its independent routes (the IMU's
acceleration against the visual trajectory's, and the stereo seed against the map), and
coverage of head poses and of confident hand observations, and track jumps of the
observations. The hand gates mask what they flag (:mod:`megovista_core.qc.masking`): the stage
writes the hand label files with the masked frames absent, and publishes them in place of the
mano stage's (the later stage of a plan wins a label path), and ``masked_share`` fails the
episode when too much of a hand is masked.
"""

from __future__ import annotations

import shutil
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from megovista_core.head.stage import SUMMARY_FILE as HEAD_SUMMARY_FILE, TRAJECTORY_FILE, read_summary, read_trajectory
from megovista_core.labels.hands_table import read_hands_csv, write_hands_csv
from megovista_core.labels.npz import save_npz
from megovista_core.mano.stage import (HANDS_MID_FILE, HANDS_WORLD_FILE, MANO_FILE, QC_INPUTS_FILE,
                                       SUMMARY_FILE as MANO_SUMMARY_FILE, held_back_segments)
from megovista_core.params import Params
from megovista_core.plan import QC_FILE
from megovista_core.progress import Progress
from megovista_core.qc.gates import (QcParams, coverage_gates, fitted_scale_gate, frozen_fingers_gate,
                                     solver_spikes_gate, track_jumps_gate)
from megovista_core.qc.masking import MaskedSegment, apply_masks, mask_hand_gates, mask_mano_arrays, masked_share_gate
from megovista_core.qc.imu_scale import ImuScaleParams, estimate_imu_scale
from megovista_core.qc.report import QcReport
from megovista_core.recording.reader import Recording
from megovista_core.stage import StageInputs, StageResult, StageSpec, register


@dataclass(frozen=True, kw_only=True)
class QcStageParams(Params):
    """gates: thresholds (DESIGN 6 defaults). imu_scale: the IMU route's settings."""

    gates: QcParams = field(default_factory=QcParams)
    imu_scale: ImuScaleParams = field(default_factory=ImuScaleParams)


def run(params: QcStageParams, inputs: StageInputs, workdir: Path, progress: Progress) -> StageResult:
    head_dir, mano_dir = inputs.deps["head"], inputs.deps["mano"]
    traj = read_trajectory(head_dir)
    head = read_summary(head_dir)
    with Recording(inputs.recording) as rec:
        calib = rec.calibration
        imu = rec.imu() if rec.has_imu else None
        ts = rec.frame_timestamps_ns
    progress(0.1, "fitted scale")
    imu_est = estimate_imu_scale(traj, imu, calib, params.imu_scale) if imu is not None else None
    gates = [fitted_scale_gate(imu_est, head.get("seed_scale"), params.gates, head.get("seed_scale_sigma"))]
    hands = read_hands_csv(mano_dir / HANDS_WORLD_FILE)
    q = np.load(mano_dir / QC_INPUTS_FILE)
    progress(0.5, "hand gates")
    keypoints = {s: q[f"{s}_keypoints"] for s in hands if f"{s}_keypoints" in q.files}
    gates.append(frozen_fingers_gate(hands, params.gates, keypoints))
    gates.append(solver_spikes_gate(hands, {s: q[f"{s}_residual"] for s in hands}, params.gates))
    gates.append(track_jumps_gate(hands, keypoints, params.gates))
    interpolated = np.zeros(len(ts), bool)
    interpolated[np.asarray(head.get("interpolated_frames", []), dtype=np.int64)] = True
    gates.extend(coverage_gates(ts, ~interpolated, {s: q[f"{s}_observed"] for s in hands}, params.gates,
                                held_back_segments(mano_dir)))
    masks: dict[str, np.ndarray] = {}
    segments: list[MaskedSegment] = []
    if params.gates.mask_hand_gates:
        present = {s: hands[s].present.copy() for s in hands}
        masks, segments = mask_hand_gates(gates, present, ts, params.gates)
        gates.append(masked_share_gate(masks, present, segments, params.gates))
    write_hand_labels(mano_dir, workdir, masks)
    report = QcReport(gates, [m.to_dict() for m in segments])
    report.write(workdir / QC_FILE)
    return StageResult(list(OUTPUTS), {"verdict": report.verdict, "failed": report.failed,
                                       "masked_frames": {s: int(m.sum()) for s, m in masks.items()}})


def write_hand_labels(mano_dir: Path, workdir: Path, masks: dict[str, np.ndarray]) -> None:
    """The hand label files as published: the mano stage's, with the masked frames absent
    (copied unchanged when nothing is masked)."""
    if not any(m.any() for m in masks.values()):
        for name in HAND_LABEL_FILES:
            shutil.copyfile(mano_dir / name, workdir / name)
        return
    for name in (HANDS_WORLD_FILE, HANDS_MID_FILE):
        write_hands_csv(workdir / name, apply_masks(read_hands_csv(mano_dir / name), masks))
    with np.load(mano_dir / MANO_FILE) as z:
        arrays = {k: z[k] for k in z.files}
    save_npz(workdir / MANO_FILE, **mask_mano_arrays(arrays, masks))


HAND_LABEL_FILES = (HANDS_WORLD_FILE, HANDS_MID_FILE, MANO_FILE)
OUTPUTS = (QC_FILE, *HAND_LABEL_FILES)


SPEC = register(StageSpec(
    name="qc", deps=("ingest", "head", "mano"), run=run, params_type=QcStageParams, writes=OUTPUTS,
    reads=(("head", TRAJECTORY_FILE), ("head", HEAD_SUMMARY_FILE), ("mano", HANDS_WORLD_FILE),
           ("mano", HANDS_MID_FILE), ("mano", MANO_FILE), ("mano", QC_INPUTS_FILE), ("mano", MANO_SUMMARY_FILE)),
    publishes=((QC_FILE, QC_FILE), *((f, f) for f in HAND_LABEL_FILES))))
