"""The detect stage end to end on the tiny simulated episode (replay and mediapipe backends)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from benchmarks.scoring import TruthHands, frontend_scores
from megovista_core.detect.backends import BackendParams
from megovista_core.detect.detections import read_tracks
from megovista_core.detect.stage import DetectParams
from megovista_core.errors import InputError
from megovista_core.pipeline import local_plan, publish_labels, run_local
from megovista_core.stage import registered_stages
from megovista_core.recording.reader import Recording


def test_stage_is_registered() -> None:
    spec = registered_stages()["detect"]
    assert spec.deps == ("ingest",) and spec.input_names == ("detections", "hand_detector_onnx")
    assert spec.publishes == (("tracks.jsonl", "hands/tracks.jsonl"),)
    assert spec.params_type is DetectParams


def test_replay_detect_stage_writes_tracks(tiny_episode: Path, tmp_path: Path) -> None:
    rec = tiny_episode / "recording.mcap"
    runs = run_local(rec, tmp_path / "work", local_plan(["detect"]),
                     inputs={"detections": tiny_episode / "detections.jsonl"})
    run = runs["detect"]
    assert run.manifest["summary"]["backend"] == "replay"
    with Recording(rec) as r:
        ts = np.asarray(r.frame_timestamps_ns).copy()
        model = r.calibration.mid.model
    tracks = read_tracks(run.folder / "tracks.jsonl", ts)     # validates the DESIGN 4.4 schema
    assert len(tracks) == len(ts)
    raw = [json.loads(x) for x in (tiny_episode / "detections.jsonl").read_text().splitlines()]
    # Every input hand is kept (bystanders' too, as "other").
    assert sum(len(fr.hands) for fr in tracks if True) >= sum(len(x["hands"]) for x in raw)
    for fr in tracks:
        wearer_sides = [h.handedness for h in fr.hands if h.owner == "wearer"]
        assert len(wearer_sides) == len(set(wearer_sides))
    s = frontend_scores(tracks, TruthHands.read(tiny_episode), model)
    assert s["bystander_as_wearer_count"] == 0
    assert s["handedness_error"] <= 0.01
    # Published where DESIGN 4.4 puts it; a re-run is reused.
    publish_labels(local_plan(["detect"]), runs, tmp_path / "labels")
    assert (tmp_path / "labels" / "hands" / "tracks.jsonl").is_file()
    again = run_local(rec, tmp_path / "work", local_plan(["detect"]),
                      inputs={"detections": tiny_episode / "detections.jsonl"})
    assert again["detect"].skipped


def test_bad_detections_are_refused_before_any_stage_with_the_line(tiny_episode: Path, tmp_path: Path) -> None:
    lines = (tiny_episode / "detections.jsonl").read_text().splitlines()
    d = json.loads(lines[4])
    d["timestamp_ns"] += 1
    lines[4] = json.dumps(d)
    bad = tmp_path / "bad.jsonl"
    bad.write_text("\n".join(lines) + "\n")
    with pytest.raises(InputError) as e:
        run_local(tiny_episode / "recording.mcap", tmp_path / "work", local_plan(["detect"]),
                  inputs={"detections": bad})
    assert "line 5" in str(e.value) and e.value.field == "timestamp_ns"
    assert not (tmp_path / "work").exists()  # refused before any stage ran, like a bad upload at commit


def test_auto_without_detections_runs_mediapipe(tiny_episode: Path, tmp_path: Path) -> None:
    runs = run_local(tiny_episode / "recording.mcap", tmp_path / "work", local_plan(["detect"]), {})
    s = runs["detect"].manifest["summary"]
    assert s["backend"] == "mediapipe" and s["frames"] == 30
    with Recording(tiny_episode / "recording.mcap") as r:
        ts = np.asarray(r.frame_timestamps_ns).copy()
    assert len(read_tracks(runs["detect"].folder / "tracks.jsonl", ts)) == 30


def test_onnx_backend_needs_its_model(tiny_episode: Path, tmp_path: Path) -> None:
    with pytest.raises(InputError, match="hand_detector_onnx"):
        run_local(tiny_episode / "recording.mcap", tmp_path / "work", local_plan(["detect"]),
                  {"detect": DetectParams(backend=BackendParams(backend="onnx"))})
