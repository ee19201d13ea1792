"""QC over the whole pipeline (issue 6's done-when): a clean 20 s episode passes; the same
episode with its baselines scaled by 1.05 fails the fitted-scale gate; with the detector stuck
for 2 s its stuck stretch is masked and the masked share fails the episode.

20 s because the IMU route needs that much motion to be conclusive (its 1σ ≈ 0.015 on 6 s);
small images and 30 fps keep it to a few minutes, and the clean and stuck runs share their
ingest and head stages (one artifact root: the stages' input hashes are the same)."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from megovista_core.pipeline import local_plan, publish_labels, run_local
from megovista_core.recording.edit import copy_recording, scale_baselines
from megovista_core.recording.reader import Recording
from megovista_core.sim.episode import SimConfig, simulate_episode

pytestmark = pytest.mark.slow  # three full pipelines on a 20 s episode

CFG = SimConfig(seed=21, day=0, seconds=20.0, fps=30.0, width=256, height=256, bystanders=1, workers=1)
PLAN = local_plan()  # every registered stage, qc last


@pytest.fixture(scope="module")
def episode(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("qc_episode")
    simulate_episode(CFG, out)
    return out


def _qc(recording: Path, detections: Path, root: Path, work: Path | None = None) -> dict:
    runs = run_local(recording, work or root / "work", PLAN, inputs={"detections": detections})
    publish_labels(PLAN, runs, root)
    d = json.loads((root / "qc.json").read_text())
    return {"verdict": d["verdict"], **{g["name"]: g for g in d["gates"]}}


def test_clean_episode_passes(episode: Path, tmp_path_factory: pytest.TempPathFactory) -> None:
    qc = _qc(episode / "recording.mcap", episode / "detections.jsonl", tmp_path_factory.mktemp("clean"),
             episode / "work")
    assert qc["verdict"] == "pass", {k: v for k, v in qc.items() if k != "verdict" and not v["passed"]}
    assert abs(qc["fitted_scale"]["value"] - 1) < 0.02


def test_baseline_scaled_by_1_05_fails_the_fitted_scale_gate(episode: Path, tmp_path: Path) -> None:
    with Recording(episode / "recording.mcap") as rec:
        bad = scale_baselines(rec.calibration, 1.05)
    recording = copy_recording(episode / "recording.mcap", tmp_path / "bad.mcap", bad)
    qc = _qc(recording, episode / "detections.jsonl", tmp_path / "labels")
    gate = qc["fitted_scale"]
    assert qc["verdict"] == "fail" and not gate["passed"]
    assert gate["value"] > 1.02 and "imu" in gate["detail"]["failing_routes"]


def test_detector_stuck_for_2_s_fails_the_frozen_finger_gate(episode: Path, tmp_path: Path) -> None:
    lines = [json.loads(x) for x in (episode / "detections.jsonl").read_text().splitlines()]
    start = 150                                           # 5 s in; 60 frames = 2 s at 30 fps
    for line in lines[start + 1:start + 61]:
        line["hands"] = json.loads(json.dumps(lines[start]["hands"]))
    stuck = tmp_path / "stuck.jsonl"
    stuck.write_text("\n".join(json.dumps(x) for x in lines) + "\n")
    qc = _qc(episode / "recording.mcap", stuck, tmp_path / "labels", episode / "work")
    gate = qc["frozen_fingers"]
    frames = [r["frames"] for h in gate["detail"]["hands"].values() for r in h["ranges"]]
    assert any(a >= start - 3 and b <= start + 63 and b - a >= 25 for a, b in frames), frames
    # the stuck stretch is masked (DESIGN 6), and 2 s of 20 s is over the masked share: fail
    masked = json.loads((tmp_path / "labels" / "qc.json").read_text())["masked"]
    assert any(m["gate"] == "frozen_fingers" and m["frames"][0] <= start + 3 and m["frames"][1] >= start + 57
               for m in masked), masked
    assert qc["verdict"] == "fail" and not qc["masked_share"]["passed"]
