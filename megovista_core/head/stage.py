"""The head stage: ``head_trajectory.tum`` (DESIGN 4.4) and the facts behind it."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

from megovista_core.head.reconstruct import HeadParams, reconstruct_head
from megovista_core.labels.trajectory import write_tum
from megovista_core.pipeline import StageInputs, StageResult, StageSpec, register
from megovista_core.progress import Progress


def run(params: HeadParams, inputs: StageInputs, workdir: Path, progress: Progress) -> StageResult:
    scratch = workdir / "colmap"
    result = reconstruct_head(inputs.recording, params, scratch, progress)
    write_tum(workdir / "head_trajectory.tum", result.trajectory)
    (workdir / "head.json").write_text(json.dumps(result.summary, indent=2) + "\n")
    files = ["head_trajectory.tum", "head.json"]
    if (scratch / "colmap.log").exists():
        shutil.move(scratch / "colmap.log", workdir / "colmap.log")
        files.append("colmap.log")
    shutil.rmtree(scratch, ignore_errors=True)
    return StageResult(files,
                       {k: v for k, v in result.summary.items() if k not in ("keyframe_indices",)})


SPEC = register(StageSpec("head", ("ingest",), run, HeadParams,
                          publishes=(("head_trajectory.tum", "head_trajectory.tum"),)))
