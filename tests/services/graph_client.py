"""The service tests' small graph (:mod:`tests.services.graph_for_tests`) plus what the client
and export tests need: ``brightness`` also reads the core's uploaded ``detections`` input
(checked at commit against the recording by the detect stage's own check), and a ``labels``
stage publishes a DESIGN 4.4 label folder (head trajectory, hands in world and MID, MANO
parameters) computed from the recording's frame times, so the exports have real labels to
read. Import path ``tests.services.graph_client:GRAPH``.
"""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np

from megovista_core.detect.stage import DETECTIONS
from megovista_core.geometry.so3 import so3_exp
from megovista_core.labels.hands_table import HandTrack, write_hands_csv
from megovista_core.labels.npz import save_npz
from megovista_core.labels.trajectory import PoseTrajectory, write_tum
from megovista_core.mano.layer import builtin_hand_layer
from megovista_core.progress import Progress
from megovista_core.recording.reader import Recording
from megovista_core.stage import StageInputs, StageResult, StageSpec
from tests.services.graph_for_tests import GRAPH as BASE
from tests.services.graph_for_tests import MARKS, NoParams

LABEL_FILES = ("head_trajectory.tum", "hands_world.csv", "hands_mid.csv", "hands_mano.npz")


def labels(params: NoParams, inputs: StageInputs, workdir: Path, progress: Progress) -> StageResult:
    with Recording(inputs.recording) as rec:
        ts = np.asarray(rec.frame_timestamps_ns)
    T = len(ts)
    s = np.linspace(0.0, 1.0, T)
    R = so3_exp(np.stack([0.1 * s, 0.2 * s, 0.3 * s], 1))
    t = np.stack([0.5 * s, 0.1 * s, 1.6 + 0.0 * s], 1)
    write_tum(workdir / "head_trajectory.tum", PoseTrajectory(ts, R, t))
    world, mid, mano = {}, {}, {"timestamps_ns": ts}
    for k, side in enumerate(("left", "right")):
        go = np.stack([0.3 * s, -0.2 * s + k, 0.1 + 0.0 * s], 1)
        hp = np.tile(np.linspace(0.0, 0.3, 45), (T, 1)) * (1 + s[:, None])
        transl = np.stack([(-0.15 if side == "left" else 0.15) + 0.0 * s, 0.3 + 0.1 * s, 1.2 + 0.0 * s], 1)
        betas = np.zeros(10)
        J = builtin_hand_layer(side).joints_numpy(go, hp, betas, transl)
        present = np.ones(T, bool)
        if side == "left":
            present[: T // 4] = False
        world[side] = HandTrack(ts, present, np.where(present[:, None, None], J, np.nan), 0.9 * present)
        Jm = np.einsum("tji,tkj->tki", R, J - t[:, None])  # rig_from_world
        mid[side] = HandTrack(ts, present, np.where(present[:, None, None], Jm, np.nan), 0.9 * present)
        mano.update({f"{side}_global_orient": go, f"{side}_hand_pose": hp, f"{side}_betas": betas,
                     f"{side}_transl": transl, f"{side}_present": present})
    write_hands_csv(workdir / "hands_world.csv", world)
    write_hands_csv(workdir / "hands_mid.csv", mid)
    save_npz(workdir / "hands_mano.npz", **mano)
    progress(1.0, "labels")
    return StageResult(list(LABEL_FILES), {"frames": T})


GRAPH = {
    **BASE,
    "brightness": replace(BASE["brightness"], inputs=(MARKS, DETECTIONS)),
    "labels": StageSpec(name="labels", deps=("ingest",), run=labels, params_type=NoParams,
                        writes=LABEL_FILES, publishes=tuple((f, f) for f in LABEL_FILES)),
    "qc": replace(BASE["qc"], deps=(*BASE["qc"].deps, "labels")),
}
GRAPH_PATH = "tests.services.graph_client:GRAPH"
