"""The ``qc`` stage (DESIGN 6): the gates over the stages' outputs, ``qc.json``.

Only ``pass`` publishes (the service's QC task decides on this file). Gates: frozen fingers
and solver spikes on the hand labels, the fitted scale by its independent routes (the IMU's
acceleration against the visual trajectory's, and the stereo seed against the map), and
coverage of head poses and of confident hand observations.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from megovista_core.head.stage import SUMMARY_FILE as HEAD_SUMMARY_FILE, TRAJECTORY_FILE, read_summary, read_trajectory
from megovista_core.labels.hands_table import read_hands_csv
from megovista_core.mano.stage import HANDS_WORLD_FILE, QC_INPUTS_FILE
from megovista_core.params import Params
from megovista_core.plan import QC_FILE
from megovista_core.progress import Progress
from megovista_core.qc.gates import (QcParams, coverage_gates, fitted_scale_gate, frozen_fingers_gate,
                                     solver_spikes_gate)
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
    interpolated = np.zeros(len(ts), bool)
    interpolated[np.asarray(head.get("interpolated_frames", []), dtype=np.int64)] = True
    gates.extend(coverage_gates(ts, ~interpolated, {s: q[f"{s}_observed"] for s in hands}, params.gates))
    report = QcReport(gates)
    report.write(workdir / QC_FILE)
    return StageResult([QC_FILE], {"verdict": report.verdict, "failed": report.failed})


SPEC = register(StageSpec(
    name="qc", deps=("ingest", "head", "mano"), run=run, params_type=QcStageParams, writes=(QC_FILE,),
    reads=(("head", TRAJECTORY_FILE), ("head", HEAD_SUMMARY_FILE), ("mano", HANDS_WORLD_FILE),
           ("mano", QC_INPUTS_FILE)),
    publishes=((QC_FILE, QC_FILE),)))
