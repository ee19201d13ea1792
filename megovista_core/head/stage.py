"""The head stage: ``head_trajectory.tum`` (DESIGN 4.4) and the facts behind it (``head.json``).

Later stages read these files through :func:`read_trajectory` and :func:`read_summary`.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path
from typing import Any

from megovista_core.head.reconstruct import HeadParams, reconstruct_head
from megovista_core.labels.trajectory import PoseTrajectory, read_tum, write_tum
from megovista_core.progress import Progress
from megovista_core.stage import StageInputs, StageResult, StageSpec, register

TRAJECTORY_FILE = "head_trajectory.tum"
SUMMARY_FILE = "head.json"
COLMAP_LOG = "colmap.log"


def read_trajectory(folder: Path) -> PoseTrajectory:
    """``world_from_rig`` at every rig frame, from a head stage folder."""
    return read_tum(Path(folder) / TRAJECTORY_FILE)


def read_summary(folder: Path) -> dict[str, Any]:
    """The head stage's facts (seed scale, interpolated frames, ...), from its folder."""
    return json.loads((Path(folder) / SUMMARY_FILE).read_text())


def run(params: HeadParams, inputs: StageInputs, workdir: Path, progress: Progress) -> StageResult:
    scratch = workdir / "colmap"
    result = reconstruct_head(inputs.recording, params, scratch, progress)
    write_tum(workdir / TRAJECTORY_FILE, result.trajectory)
    (workdir / SUMMARY_FILE).write_text(json.dumps(result.summary, indent=2) + "\n")
    files = [TRAJECTORY_FILE, SUMMARY_FILE]
    if (scratch / COLMAP_LOG).exists():
        shutil.move(scratch / COLMAP_LOG, workdir / COLMAP_LOG)
        files.append(COLMAP_LOG)
    shutil.rmtree(scratch, ignore_errors=True)
    return StageResult(files,
                       {k: v for k, v in result.summary.items() if k not in ("keyframe_indices",)})


SPEC = register(StageSpec(name="head", deps=("ingest",), run=run, params_type=HeadParams,
                          writes=(TRAJECTORY_FILE, SUMMARY_FILE),
                          publishes=((TRAJECTORY_FILE, TRAJECTORY_FILE),)))
