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
``InputError`` or a ``QualityError``; ``brightness.transient_marker`` raises a
``TransientError`` once (the marker file remembers it across processes).
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from megovista_core.errors import InputError, QualityError, TransientError
from megovista_core.ingest import SPEC as INGEST
from megovista_core.pipeline import StageInputs, StageResult, StageSpec
from megovista_core.progress import Progress
from megovista_core.recording.reader import Recording


@dataclass(frozen=True)
class BrightnessParams:
    hold_s: float = 0.0
    fail: str = ""  # "", "input" or "quality"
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
    t_end = time.monotonic() + params.hold_s
    while time.monotonic() < t_end:
        progress(0.5 + 0.5 * (1 - (t_end - time.monotonic()) / max(params.hold_s, 1e-9)), "holding")
        time.sleep(0.05)
    (workdir / "brightness.csv").write_text("timestamp,mean\n" + "".join(f"{t},{m:.4f}\n" for t, m in rows))
    return StageResult(["brightness.csv"], {"frames": len(rows), "mean": float(np.mean([m for _, m in rows]))})


@dataclass(frozen=True)
class NoParams:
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


@dataclass(frozen=True)
class QcParams:
    max_gravity_error: float = 1.0
    min_frames: int = 2


def qc(params: QcParams, inputs: StageInputs, workdir: Path, progress: Progress) -> StageResult:
    frames = (inputs.deps["brightness"] / "brightness.csv").read_text().count("\n") - 1
    g = json.loads((inputs.deps["motion"] / "motion.json").read_text())["gravity_error"]
    gates = [{"name": "coverage", "value": frames, "threshold": params.min_frames,
              "passed": frames >= params.min_frames, "detail": "frames with a brightness"},
             {"name": "fitted_scale", "value": 1.0 + g / 9.81, "threshold": params.max_gravity_error,
              "passed": g <= params.max_gravity_error, "detail": "IMU gravity magnitude / 9.81"}]
    verdict = "pass" if all(x["passed"] for x in gates) else "fail"
    (workdir / "qc.json").write_text(json.dumps({"verdict": verdict, "gates": gates}, indent=2))
    return StageResult(["qc.json"], {"verdict": verdict})


GRAPH = {
    "ingest": INGEST,
    "brightness": StageSpec("brightness", ("ingest",), brightness, BrightnessParams,
                            publishes=(("brightness.csv", "brightness.csv"),)),
    "imu": StageSpec("imu", ("ingest",), imu, NoParams, publishes=(("imu.json", "imu.json"),)),
    "motion": StageSpec("motion", ("imu",), motion, NoParams),
    "qc": StageSpec("qc", ("brightness", "motion"), qc, QcParams, publishes=(("qc.json", "qc.json"),)),
}
GRAPH_PATH = "tests.services.graph_for_tests:GRAPH"
