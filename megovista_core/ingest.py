"""The ingest stage: validate the recording against the contract and record its facts."""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

from megovista_core.params import Params
from megovista_core.progress import Progress
from megovista_core.recording.validate import validate_recording
from megovista_core.stage import StageInputs, StageResult, StageSpec, register

FACTS_FILE = "ingest.json"


@dataclass(frozen=True, kw_only=True)
class IngestParams(Params):
    """decode: ``all`` decodes every image; ``sample`` about 50 frames (markers always checked)."""

    decode: Literal["all", "sample"] = "all"


def run(params: IngestParams, inputs: StageInputs, workdir: Path, progress: Progress) -> StageResult:
    progress(0.0, "validating")
    summary = validate_recording(inputs.recording, decode=params.decode)
    facts = summary.to_dict()
    (workdir / FACTS_FILE).write_text(json.dumps(facts, indent=2) + "\n")
    return StageResult([FACTS_FILE], {"frames": summary.num_frames, "fps": summary.fps,
                                      "cameras": summary.cameras, "imu_rate_hz": summary.imu_rate_hz})


SPEC = register(StageSpec(name="ingest", deps=(), run=run, params_type=IngestParams, writes=(FACTS_FILE,)))
