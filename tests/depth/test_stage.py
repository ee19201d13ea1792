"""The depth stage on a tiny simulated episode: files, contract, errors, the command."""

from __future__ import annotations

import csv
import importlib.util
import json
import math
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from megovista_core.depth.config import DepthParams
from megovista_core.depth.stage import HANDS_HEADER, keyframe_indices, run
from megovista_core.detect.detections import read_tracks, tracks_by_timestamp
from megovista_core.errors import InputError, QualityError
from megovista_core.labels.hands_table import read_hands_csv
from megovista_core.labels.trajectory import read_tum
from megovista_core.stage import StageInputs, registered_stages
from megovista_core.progress import silent


def _run(episode: Path, detect: Path, work: Path, params: DepthParams | None = None):
    work.mkdir(parents=True, exist_ok=True)
    inputs = StageInputs(episode / "recording.mcap", {"ingest": work, "detect": detect})
    return run(params or DepthParams(keyframe_interval_s=0.5), inputs, work, silent)


@pytest.fixture(scope="module")
def stage_out(tiny_episode: Path, tiny_tracks: Path, tmp_path_factory: pytest.TempPathFactory):
    work = tmp_path_factory.mktemp("depth_stage")
    return _run(tiny_episode, tiny_tracks, work), work


def test_stage_is_registered_as_specified() -> None:
    spec = registered_stages()["depth"]
    assert spec.deps == ("ingest", "detect")
    assert spec.input_names == ("stereo_onnx",)
    assert spec.params_type is DepthParams
    assert dict(spec.publishes) == {"hands.csv": "depth/hands.csv", "keyframes": "depth/keyframes"}


def test_hands_csv_follows_the_contract(stage_out, tiny_tracks: Path, tiny_episode: Path) -> None:
    result, work = stage_out
    with open(work / "hands.csv", newline="") as f:
        rows = list(csv.reader(f))
    assert rows[0] == HANDS_HEADER
    tracks = tracks_by_timestamp(read_tracks(tiny_tracks / "tracks.jsonl"))
    expected = [(ts, h) for ts, hs in sorted(tracks.items()) for h in hs]
    assert len(rows) - 1 == len(expected) == result.summary["hand_rows"] > 0
    truth = read_tum(tiny_episode / "truth" / "world_from_rig.tum")
    wearer = read_hands_csv(tiny_episode / "truth" / "hands_world.csv")
    rel = []
    for row, (ts, h) in zip(rows[1:], expected):
        assert int(row[0]) == ts and int(row[1]) == h.track
        assert float(row[2]) == pytest.approx(h.wrist[0], abs=0.006)
        assert float(row[3]) == pytest.approx(h.wrist[1], abs=0.006)
        r, c, vf = float(row[4]), float(row[5]), float(row[6])
        assert 0.0 <= c <= 1.0 and 0.0 <= vf <= 1.0
        if math.isnan(r):
            assert c == 0.0
            continue
        assert 0.15 <= r <= 2.5 and c > 0
        if h.owner == "wearer":
            side = "left" if h.track == 0 else "right"
            k = int(np.argmin(np.abs(truth.timestamps_ns - ts)))
            j = int(np.argmin(np.abs(wearer[side].timestamps_ns - ts)))
            wrist_rig = (wearer[side].joints[j, 0] - truth.t[k]) @ truth.R[k]
            rel.append(abs(r - np.linalg.norm(wrist_rig)) / np.linalg.norm(wrist_rig))
    # 160 px images: coarse, but the wrist surface is within ~2 cm of the joint.
    assert len(rel) >= 10
    assert np.median(rel) < 0.1
    assert result.summary["hand_rows_with_range"] >= 10


def test_keyframes_follow_the_contract(stage_out, tiny_episode: Path) -> None:
    result, work = stage_out
    files = sorted((work / "keyframes").glob("*.npz"), key=lambda p: int(p.stem))
    assert [int(p.stem) for p in files] == [0, 15]
    assert result.summary["keyframes"] == 2
    for p in files:
        z = np.load(p)
        assert z["range"].dtype == np.float16 and z["range"].shape == (160, 160)
        assert z["confidence"].dtype == np.uint8 and z["confidence"].shape == (160, 160)
        r = z["range"].astype(np.float32)
        assert np.isfinite(r).any() and np.isnan(r).any()
        assert np.all(z["confidence"][np.isnan(r)] == 0)
        assert np.nanmin(r) > 0.1 and np.nanmax(r) < 20
    assert set(result.files) == {"hands.csv", *(f"keyframes/{p.name}" for p in files)}


def test_keyframe_indices() -> None:
    ts = 1_000 + np.arange(0, 90) * 33_333_333  # 30 fps, 3 s
    assert keyframe_indices(ts, 1.0) == [0, 30, 60]
    assert keyframe_indices(ts[:1], 1.0) == [0]
    assert keyframe_indices(np.zeros(0, np.int64), 1.0) == []


def test_tracks_are_checked(tmp_path: Path, tiny_episode: Path) -> None:
    bad = tmp_path / "detect"
    bad.mkdir()
    (bad / "tracks.jsonl").write_text(json.dumps({"timestamp_ns": 5, "hands": [{"bbox": [1, 2, 3]}]}) + "\n")
    with pytest.raises(InputError) as e:
        read_tracks(bad / "tracks.jsonl")
    assert "bbox" in (e.value.field or "")
    (bad / "tracks.jsonl").write_text("{not json\n")
    with pytest.raises(InputError):
        _run(tiny_episode, bad, tmp_path / "w1")
    empty = tmp_path / "nodetect"
    empty.mkdir()
    with pytest.raises(QualityError):
        _run(tiny_episode, empty, tmp_path / "w2")


def test_bad_onnx_plugin_is_an_input_error(tmp_path: Path, tiny_episode: Path, tiny_tracks: Path) -> None:
    junk = tmp_path / "fs.onnx"
    junk.write_bytes(b"garbage")
    work = tmp_path / "w"
    work.mkdir()
    inputs = StageInputs(tiny_episode / "recording.mcap", {"ingest": work, "detect": tiny_tracks},
                         {"stereo_onnx": junk})
    with pytest.raises(InputError):
        run(DepthParams(), inputs, work, silent)
    with pytest.raises(InputError):
        run(replace(DepthParams(), matcher="onnx"),
            StageInputs(tiny_episode / "recording.mcap", {"ingest": work, "detect": tiny_tracks}), work, silent)


@pytest.mark.skipif(importlib.util.find_spec("megovista_core.detect.stage") is None,
                    reason="the detect stage (megovista_core.detect.stage) is not in this tree")
def test_process_command_runs_the_depth_stage(tiny_episode: Path, tmp_path: Path) -> None:
    from megovista_core.cli import main

    out = tmp_path / "labels"
    code = main(["process", str(tiny_episode / "recording.mcap"), str(out), "--stages", "depth",
                 "--detections", str(tiny_episode / "detections.jsonl")])
    assert code == 0
    with open(out / "depth" / "hands.csv", newline="") as f:
        rows = list(csv.reader(f))
    assert rows[0] == HANDS_HEADER and len(rows) > 1
    assert (out / "depth" / "keyframes" / "0.npz").is_file()
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["stages"]["depth"]["summary"]["matcher"] == "sgbm"


def test_stage_with_the_onnx_plugin(tiny_episode: Path, tiny_tracks: Path, bm_onnx: Path, tmp_path: Path) -> None:
    work = tmp_path / "w"
    work.mkdir()
    inputs = StageInputs(tiny_episode / "recording.mcap", {"ingest": work, "detect": tiny_tracks},
                         {"stereo_onnx": bm_onnx})
    result = run(DepthParams(keyframe_interval_s=1.0), inputs, work, silent)
    assert result.summary["matcher"] == "onnx"
    assert result.summary["hand_rows"] > 0 and result.summary["keyframes"] == 1
    z = np.load(work / "keyframes" / "0.npz")
    assert np.isfinite(z["range"].astype(np.float32)).any()
