"""A small stage graph shaped like DESIGN 3, for the service's tests (import path
``tests.services.graph_for_tests:GRAPH``, given to workers as ``MEGOVISTA_GRAPH``).

```
ingest (the core's) ──┬── brightness ──────────┐
                      └── imu ── motion ────────┴── qc
```

Every stage computes something real and cheap from the recording, so the service's tests do
not depend on how long the core's head, depth or hand stages take on a tiny episode:
``brightness`` the MID image mean per frame, ``imu`` the IMU's mean acceleration norm,
``motion`` its deviation from g, ``qc`` a gate on both with a threshold parameter. Two
parameters exist for failure injection: ``brightness.hold_s`` keeps the stage running (while
reporting progress) so a test can kill or cancel it; ``brightness.fail`` raises an
``InputError`` or a ``QualityError`` (``input``, ``quality``), crashes with a bug deep in a
helper whose message names a local file (``crash``), or finds its scratch disk full
(``nospace``: ``OSError(ENOSPC)`` on a file of its work folder, as a full disk does); ``brightness.transient_marker`` raises a
``TransientError`` once (the marker file remembers it across processes). ``brightness`` also
reads an optional uploaded user input ``marks`` (JSON Lines of ``{"timestamp_ns": ..}``, each
a MID frame of the recording — checked at commit) and counts the frames it marks; ``qc``'s
thresholds are a nested group (``{"qc": {"gates": {"min_frames": 5}}}``).
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from megovista_core.errors import InputError, QualityError, TransientError
from megovista_core.ingest import SPEC as INGEST
from megovista_core.params import Params
from megovista_core.progress import Progress
from megovista_core.recording.reader import Recording
from megovista_core.stage import StageInputs, StageResult, StageSpec, UserInput


def check_marks(path: Path, recording: Path) -> None:
    with Recording(recording) as rec:
        frames = {int(t) for t in rec.frame_timestamps_ns}
    for i, line in enumerate(Path(path).read_text().splitlines(), 1):
        try:
            t = int(json.loads(line)["timestamp_ns"])
        except (ValueError, KeyError, TypeError):
            raise InputError(f"marks line {i} is not {{\"timestamp_ns\": int}}", topic="marks",
                             field=f"line {i}") from None
        if t not in frames:
            raise InputError(f"marks line {i}: {t} is no MID frame of the recording", topic="marks",
                             field=f"line {i}.timestamp_ns")


MARKS = UserInput(name="marks", kind="file", source="upload", help="frames to count", check=check_marks)


@dataclass(frozen=True, kw_only=True)
class BrightnessParams(Params):
    hold_s: float = 0.0
    fail: str = ""  # "", "input", "quality", "crash" or "nospace"
    transient_marker: str = ""  # a path: the first run creates it and raises TransientError


def brightness(params: BrightnessParams, inputs: StageInputs, workdir: Path, progress: Progress) -> StageResult:
    assert (inputs.deps["ingest"] / "ingest.json").exists()
    rows = []
    with Recording(inputs.recording) as rec:
        for f in rec.iter_frames(cameras=["mid"]):
            rows.append((f.timestamp_ns, float(f.image("mid").mean())))
            progress(0.5 * len(rows) / rec.num_frames, "frames")
    if params.transient_marker and not Path(params.transient_marker).exists():
        Path(params.transient_marker).write_text("failed once")
        raise TransientError("injected transient error")
    if params.fail == "input":
        raise InputError("injected input error", topic="/cam/mid", field="data", rule="test")
    if params.fail == "quality":
        raise QualityError("injected quality error")
    if params.fail == "crash":
        _buggy_helper(workdir)
    if params.fail == "nospace":
        import errno
        import os

        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), str(workdir / "brightness.csv"))
    t_end = time.monotonic() + params.hold_s
    while time.monotonic() < t_end:
        progress(0.5 + 0.5 * (1 - (t_end - time.monotonic()) / max(params.hold_s, 1e-9)), "holding")
        time.sleep(0.05)
    (workdir / "brightness.csv").write_text("timestamp,mean\n" + "".join(f"{t},{m:.4f}\n" for t, m in rows))
    marked = len(inputs.user["marks"].read_text().splitlines()) if "marks" in inputs.user else 0
    return StageResult(["brightness.csv"], {"frames": len(rows), "marked": marked,
                                            "mean": float(np.mean([m for _, m in rows]))})


def _buggy_helper(workdir: Path) -> None:
    table = {str(workdir / "lookup.json"): 1}
    raise KeyError(f"no entry {workdir / 'missing.json'} in {sorted(table)}")


@dataclass(frozen=True, kw_only=True)
class NoParams(Params):
    pass


def imu(params: NoParams, inputs: StageInputs, workdir: Path, progress: Progress) -> StageResult:
    with Recording(inputs.recording) as rec:
        data = rec.imu()
    norm = np.linalg.norm(data.linear_acceleration, axis=1)
    out = {"samples": int(norm.size), "mean_accel_norm": float(norm.mean())}
    (workdir / "imu.json").write_text(json.dumps(out))
    return StageResult(["imu.json"], out)


def motion(params: NoParams, inputs: StageInputs, workdir: Path, progress: Progress) -> StageResult:
    d = json.loads((inputs.deps["imu"] / "imu.json").read_text())
    out = {"gravity_error": abs(d["mean_accel_norm"] - 9.81)}
    (workdir / "motion.json").write_text(json.dumps(out))
    return StageResult(["motion.json"], out)


@dataclass(frozen=True, kw_only=True)
class GateParams(Params):
    max_gravity_error: float = 1.0
    min_frames: int = 2


@dataclass(frozen=True, kw_only=True)
class QcParams(Params):
    gates: GateParams = field(default_factory=GateParams)


def qc(params: QcParams, inputs: StageInputs, workdir: Path, progress: Progress) -> StageResult:
    frames = (inputs.deps["brightness"] / "brightness.csv").read_text().count("\n") - 1
    g = json.loads((inputs.deps["motion"] / "motion.json").read_text())["gravity_error"]
    p = params.gates
    gates = [{"name": "coverage", "value": frames, "threshold": p.min_frames,
              "passed": frames >= p.min_frames, "detail": "frames with a brightness"},
             {"name": "fitted_scale", "value": 1.0 + g / 9.81, "threshold": p.max_gravity_error,
              "passed": g <= p.max_gravity_error, "detail": "IMU gravity magnitude / 9.81"}]
    verdict = "pass" if all(x["passed"] for x in gates) else "fail"
    (workdir / "qc.json").write_text(json.dumps({"verdict": verdict, "gates": gates}, indent=2))
    return StageResult(["qc.json"], {"verdict": verdict})


GRAPH = {
    "ingest": INGEST,
    "brightness": StageSpec(name="brightness", deps=("ingest",), run=brightness, params_type=BrightnessParams,
                            inputs=(MARKS,), reads=(("ingest", "ingest.json"),), writes=("brightness.csv",),
                            publishes=(("brightness.csv", "brightness.csv"),)),
    "imu": StageSpec(name="imu", deps=("ingest",), run=imu, params_type=NoParams, writes=("imu.json",),
                     publishes=(("imu.json", "imu.json"),)),
    "motion": StageSpec(name="motion", deps=("imu",), run=motion, params_type=NoParams,
                        reads=(("imu", "imu.json"),), writes=("motion.json",)),
    "qc": StageSpec(name="qc", deps=("brightness", "motion"), run=qc, params_type=QcParams,
                    reads=(("brightness", "brightness.csv"), ("motion", "motion.json")), writes=("qc.json",),
                    publishes=(("qc.json", "qc.json"),), presets={"strict": {"gates": {"min_frames": 10 ** 6}}}),
}
GRAPH_PATH = "tests.services.graph_for_tests:GRAPH"
