"""The ingest stage: validate the recording against the contract and record its facts."""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

from megovista_core.pipeline import StageInputs, StageResult, StageSpec, register
from megovista_core.progress import Progress
from megovista_core.recording.validate import validate_recording


@dataclass(frozen=True)
class IngestParams:
    """decode: ``all`` decodes every image; ``sample`` about 50 frames (markers always checked)."""

    decode: str = "all"


def run(params: IngestParams, inputs: StageInputs, workdir: Path, progress: Progress) -> StageResult:
    progress(0.0, "validating")
    summary = validate_recording(inputs.recording, decode=params.decode)
    facts = summary.to_dict()
    (workdir / "ingest.json").write_text(json.dumps(facts, indent=2) + "\n")
    return StageResult(["ingest.json"], {"frames": summary.num_frames, "fps": summary.fps,
                                         "cameras": summary.cameras, "imu_rate_hz": summary.imu_rate_hz})


SPEC = register(StageSpec("ingest", (), run, IngestParams))
