"""External detections (DESIGN 4.2): validation names the line and field; tracks round trip."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from megovista_core.detect.backends import BackendParams, ReplayDetector, resolve_backend
from megovista_core.detect.detections import FrameDetections, HandDetection, read_detections, read_tracks, write_frames
from megovista_core.errors import InputError

TS = [1_000, 2_000, 3_000]


def _hand(**over) -> dict:
    h = {"bbox": [10.0, 20.0, 50.0, 70.0], "score": 0.9, "handedness": "left",
         "keypoints": [[20.0 + j, 30.0 + j, 0.8] for j in range(21)]}
    h.update(over)
    return h


def _write(path: Path, lines: list) -> Path:
    path.write_text("".join((x if isinstance(x, str) else json.dumps(x)) + "\n" for x in lines))
    return path


def test_valid_file_reads(tmp_path: Path) -> None:
    p = _write(tmp_path / "d.jsonl", [{"timestamp_ns": t, "hands": [_hand()] if t == 2_000 else []} for t in TS])
    frames = read_detections(p, TS)
    assert [f.timestamp_ns for f in frames] == TS
    assert len(frames[1].hands) == 1 and frames[1].hands[0].keypoints.shape == (21, 3)


@pytest.mark.parametrize("bad, line, field", [
    ({"hands": [_hand(bbox=[1, 2, 3])]}, 2, "hands[0].bbox"),
    ({"hands": [_hand(score=1.5)]}, 2, "hands[0].score"),
    ({"hands": [_hand(handedness="both")]}, 2, "hands[0].handedness"),
    ({"hands": [_hand(keypoints=[[0, 0, 1]] * 20)]}, 2, "hands[0].keypoints"),
    ({"hands": [_hand(), _hand(keypoints=[[0, 0, 1]] * 20 + [[0, "x", 1]])]}, 2, "hands[1].keypoints[20]"),
    ({"hands": [_hand(keypoints=[[0, 0, 2.0]] * 21)]}, 2, "hands[0].keypoints[0]"),
    ({"hands": {}}, 2, "hands"),
])
def test_errors_name_line_and_field(tmp_path: Path, bad: dict, line: int, field: str) -> None:
    rows = [{"timestamp_ns": t, "hands": []} for t in TS]
    rows[1].update(bad)
    p = _write(tmp_path / "d.jsonl", rows)
    with pytest.raises(InputError) as e:
        read_detections(p, TS)
    assert e.value.field == field
    assert f"line {line}" in str(e.value)


def test_frames_must_match_the_recording(tmp_path: Path) -> None:
    p = _write(tmp_path / "a.jsonl", [{"timestamp_ns": t, "hands": []} for t in TS[:2]])
    with pytest.raises(InputError, match="2 lines for 3 MID frames"):
        read_detections(p, TS)
    p = _write(tmp_path / "b.jsonl", [{"timestamp_ns": t, "hands": []} for t in (1_000, 3_000, 2_000)])
    with pytest.raises(InputError, match="is MID frame 2, expected frame 1") as e:
        read_detections(p, TS)
    assert e.value.field == "timestamp_ns"
    p = _write(tmp_path / "c.jsonl", [{"timestamp_ns": t, "hands": []} for t in (1_000, 2_001, 3_000)])
    with pytest.raises(InputError, match="matches no MID frame"):
        read_detections(p, TS)
    p = _write(tmp_path / "d.jsonl", [{"timestamp_ns": t, "hands": []} for t in TS + [4_000]])
    with pytest.raises(InputError, match="more lines"):
        read_detections(p, TS)
    p = _write(tmp_path / "e.jsonl", ["not json"])
    with pytest.raises(InputError, match="line 1: not JSON"):
        read_detections(p, TS)


def test_ownership_in_the_input_is_ignored(tmp_path: Path) -> None:
    p = _write(tmp_path / "d.jsonl", [{"timestamp_ns": t, "hands": [_hand(owner="wearer", wearer_prob=1.0)]} for t in TS])
    h = read_detections(p, TS)[0].hands[0]
    assert h.owner is None and h.wearer_prob is None


def test_tracks_round_trip(tmp_path: Path) -> None:
    rng = np.random.default_rng(0)
    frames = [FrameDetections(t, [HandDetection(np.array([1.0, 2, 30, 40]), 0.8, "right",
                                                np.c_[rng.uniform(0, 100, (21, 2)), rng.uniform(0, 1, 21)],
                                                track=3, owner="wearer", filled=(t == 2_000))]) for t in TS]
    write_frames(tmp_path / "tracks.jsonl", frames, with_tracking=True)
    back = read_tracks(tmp_path / "tracks.jsonl")
    for a, b in zip(frames, back):
        h, g = a.hands[0], b.hands[0]
        assert (g.track, g.owner, g.handedness, g.filled) == (h.track, h.owner, h.handedness, h.filled)
        np.testing.assert_allclose(g.keypoints, h.keypoints, atol=6e-3)
    rows = [json.loads(x) for x in (tmp_path / "tracks.jsonl").read_text().splitlines()]
    rows[0]["hands"][0]["owner"] = "bystander"
    _write(tmp_path / "bad.jsonl", rows)
    with pytest.raises(InputError) as e:
        read_tracks(tmp_path / "bad.jsonl")
    assert e.value.field == "hands[0].owner"


def test_backend_choice(tmp_path: Path) -> None:
    assert resolve_backend(BackendParams(), {}) == "mediapipe"
    assert resolve_backend(BackendParams(), {"detections": tmp_path / "x"}) == "replay"
    with pytest.raises(InputError, match="needs a detections file"):
        resolve_backend(BackendParams(backend="replay"), {})
    with pytest.raises(InputError, match="needs the detector"):
        resolve_backend(BackendParams(backend="onnx"), {})
    with pytest.raises(InputError, match="backend must be"):  # checked when the params are built
        BackendParams(backend="yolo")
    p = _write(tmp_path / "d.jsonl", [{"timestamp_ns": t, "hands": [_hand()]} for t in TS])
    r = ReplayDetector(p, TS)
    assert not r.needs_images and len(r.detect(None, 2_000, 1)) == 1
    with pytest.raises(InputError):
        r.detect(None, 2_500, 1)
