"""``megovista detect INPUT OUT`` on a tiny video it writes itself, on the tiny simulated
recording (replay: the same output as the detect stage) and on bad input (exit code 2)."""

from __future__ import annotations

import json
import math
from pathlib import Path

import cv2
import numpy as np
import pytest

from megovista_core.cli import main
from megovista_core.detect.detections import HandDetection, read_tracks
from megovista_core.detect.overlay import COLOURS, SheetCollector, OverlayParams, draw_hands
from megovista_core.pipeline import local_plan, run_local
from megovista_core.recording.reader import Recording

FPS = 25.0


@pytest.fixture(scope="module")
def tiny_video(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """20 frames, 160×120, a disc and a box moving across a gradient."""
    path = tmp_path_factory.mktemp("video") / "clip.avi"
    w = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), FPS, (160, 120))
    assert w.isOpened()
    ramp = np.tile(np.linspace(40, 200, 160, dtype=np.uint8), (120, 1))
    for i in range(20):
        img = cv2.cvtColor(ramp, cv2.COLOR_GRAY2BGR)
        cv2.circle(img, (20 + 6 * i, 60), 14, (30, 160, 230), -1)
        cv2.rectangle(img, (120 - 4 * i, 20), (140 - 4 * i, 45), (200, 60, 60), -1)
        w.write(img)
    w.release()
    return path


def test_video_writes_tracks_sheet_and_summary(tiny_video: Path, tmp_path: Path) -> None:
    out = tmp_path / "out"
    assert main(["detect", str(tiny_video), str(out), "--sheet-frames", "6"]) == 0
    tracks = out / "hands" / "tracks.jsonl"
    lines = [json.loads(x) for x in tracks.read_text().splitlines()]
    assert len(lines) == 20
    ts = [round(i * 1e9 / FPS) for i in range(20)]
    assert [d["timestamp_ns"] for d in lines] == ts
    frames = read_tracks(tracks, ts)                       # DESIGN 4.4: track, owner, handedness
    for fr in frames:
        assert all(h.owner in ("wearer", "other") and h.track >= 0 for h in fr.hands)
    sheet = cv2.imread(str(out / "overlays.jpg"))
    assert sheet is not None and sheet.shape == (24 + 2 * 240, 3 * 320, 3)   # 3 × 2 tiles of 320 × 240
    doc = json.loads((out / "detect.json").read_text())
    assert doc["kind"] == "video" and doc["model"]["model"] == "PINHOLE"
    assert doc["model"]["fx"] == pytest.approx(80.0)       # pinhole:90 on a 160-px-wide frame
    s = doc["summary"]
    assert s["frames"] == 20 and s["backend"] == "mediapipe" and s["fps"] == pytest.approx(FPS)
    assert s["ms_per_frame"] > 0 and {"hands", "tracks", "wearer_hands"} <= set(s)
    assert s["sheet_frames"] == [0, 4, 8, 11, 15, 19]


def test_video_fisheye_camera_and_max_frames(tiny_video: Path, tmp_path: Path) -> None:
    out = tmp_path / "out"
    assert main(["detect", str(tiny_video), str(out), "--camera", "fisheye:120", "--max-frames", "5",
                 "--sheet-frames", "0"]) == 0
    doc = json.loads((out / "detect.json").read_text())
    m = doc["model"]
    assert m["model"] == "KANNALA_BRANDT4" and m["k"] == [0.0, 0.0, 0.0, 0.0]
    assert m["fx"] == pytest.approx(80.0 / math.radians(60.0)) and m["cx"] == pytest.approx(79.5)
    assert doc["summary"]["frames"] == 5 and len((out / "hands" / "tracks.jsonl").read_text().splitlines()) == 5
    assert not (out / "overlays.jpg").exists()


def test_recording_replay_is_the_detect_stage(tiny_episode: Path, tmp_path: Path) -> None:
    rec, det = tiny_episode / "recording.mcap", tiny_episode / "detections.jsonl"
    out = tmp_path / "out"
    assert main(["detect", str(rec), str(out), "--detections", str(det)]) == 0
    runs = run_local(rec, tmp_path / "work", local_plan(["detect"]), inputs={"detections": det})
    stage_tracks = (runs["detect"].folder / "tracks.jsonl").read_text()
    assert (out / "hands" / "tracks.jsonl").read_text() == stage_tracks       # one code path
    with Recording(rec) as r:
        ts = np.asarray(r.frame_timestamps_ns).copy()
        w, h = r.calibration.mid.model.width, r.calibration.mid.model.height
    assert len(read_tracks(out / "hands" / "tracks.jsonl", ts)) == len(ts)
    sheet = cv2.imread(str(out / "overlays.jpg"))
    assert sheet is not None and sheet.shape == (24 + 3 * round(320 * h / w), 4 * 320, 3)
    doc = json.loads((out / "detect.json").read_text())
    assert doc["kind"] == "recording" and doc["summary"]["backend"] == "replay"
    assert doc["summary"]["frames"] == len(ts) and doc["summary"]["hands"] > 0


def test_bad_input_exits_2(tiny_video: Path, tiny_episode: Path, tmp_path: Path,
                           capsys: pytest.CaptureFixture[str]) -> None:
    out = str(tmp_path / "out")
    assert main(["detect", str(tmp_path / "missing.mp4"), out]) == 2
    assert "no such file" in capsys.readouterr().err
    odd = tmp_path / "clip.txt"
    odd.write_text("not a video")
    assert main(["detect", str(odd), out]) == 2
    assert "unknown input kind" in capsys.readouterr().err
    garbage = tmp_path / "garbage.mp4"
    garbage.write_bytes(b"\x00" * 1000)
    assert main(["detect", str(garbage), out]) == 2
    assert "not a video" in capsys.readouterr().err
    assert main(["detect", str(tiny_video), out, "--detections", str(tmp_path / "d.jsonl")]) == 2
    assert "for recordings" in capsys.readouterr().err
    assert main(["detect", str(tiny_video), out, "--camera", "wide:90"]) == 2
    assert main(["detect", str(tiny_episode / "recording.mcap"), out, "--camera", "pinhole:90"]) == 2
    assert not (tmp_path / "out").exists()


def test_overlay_draws_each_owner_in_its_colour() -> None:
    img = np.zeros((100, 200), np.uint8)
    kp = np.zeros((21, 3))
    kp[:, 0] = np.linspace(20, 60, 21)
    kp[:, 1] = np.linspace(30, 80, 21)
    kp[:, 2] = 0.9
    wearer = HandDetection(np.array([20, 30, 60, 80]), 0.9, "left", kp, track=3, owner="wearer")
    other = HandDetection(np.array([120, 30, 160, 80]), 0.9, "right", kp + [100, 0, 0], track=4, owner="other")
    out = draw_hands(img, [wearer, other])
    assert out.shape == (100, 200, 3)
    assert np.all(out[55, 40] == COLOURS[("wearer", "left")])          # on the wearer's skeleton
    assert np.all(out[55, 140] == COLOURS[("other", "right")])         # on the other's
    col = SheetCollector(OverlayParams(frames=3, tile_width=50), total=None)
    for i in range(40):
        col.add(i, img)
    assert len(col.chosen()) == 3 and col.chosen()[0] == 0 and len(col.kept) < 6


def test_recording_replay_without_a_sheet_decodes_nothing(tiny_episode: Path, tmp_path: Path,
                                                          monkeypatch: pytest.MonkeyPatch) -> None:
    from megovista_core.recording import reader

    def no_decoding(*a, **k):
        raise AssertionError("an image was decoded")

    monkeypatch.setattr(reader.RigFrame, "image", no_decoding)
    out = tmp_path / "out"
    assert main(["detect", str(tiny_episode / "recording.mcap"), str(out), "--detections",
                 str(tiny_episode / "detections.jsonl"), "--sheet-frames", "0", "--max-frames", "7"]) == 0
    assert len((out / "hands" / "tracks.jsonl").read_text().splitlines()) == 7
