"""``megovista detect INPUT OUT``: the detect stage on a recording or on a plain video file.

The same code path as the detect stage (:mod:`~megovista_core.detect.stage`):
:func:`~megovista_core.detect.stage.detect_frames` over the input's frames, then
:func:`~megovista_core.detect.stage.track_frames` (ownership and tracking). Inputs:

* a recording (``.mcap``, DESIGN 4.1): its MID frames and MID camera, as the stage reads them;
  the ``replay`` backend takes a detections file (DESIGN 4.2) for it;
* a plain video (``.mp4``, ``.avi``, ``.mov``, ``.mkv``; read with OpenCV): one camera without
  calibration, image pixels; the camera model is ``pinhole:FOV_DEG`` (default ``pinhole:90``:
  :meth:`~megovista_core.camera.pinhole.Pinhole.from_fov`) or ``fisheye:FOV_DEG`` (an
  equidistant Kannala–Brandt camera without distortion, ``f = (W/2) / (FOV/2)`` in radians,
  centred on the image); frame ``i`` is stamped ``round(i · 1e9 / fps)`` ns with the video's fps.

It writes ``OUT/hands/tracks.jsonl`` (DESIGN 4.4, the stage's writer), ``OUT/overlays.jpg``
(a picture sheet of about evenly spaced frames with the tracked skeletons,
:mod:`~megovista_core.detect.overlay`) and ``OUT/detect.json`` (what was run and the
summary: frames, hands, tracks, ms per frame of wall time — decoding, detection, ownership
and tracking — and of CPU time, all threads).
"""

from __future__ import annotations

import argparse
import json
import math
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterator

import numpy as np

from megovista_core.camera.kannala_brandt import KannalaBrandt
from megovista_core.camera.pinhole import Pinhole
from megovista_core.detect.detections import FrameDetections, write_frames
from megovista_core.detect.overlay import OverlayParams, SheetCollector, write_sheet
from megovista_core.detect.stage import (Camera, DetectParams, Frame, detect_frames, needs_images, recording_frames,
                                         recording_turns, track_frames)
from megovista_core.detect.track_finalize import TrackResult
from megovista_core.errors import InputError
from megovista_core.params import Params, bad
from megovista_core.progress import Progress, silent

RECORDING_SUFFIXES = (".mcap",)
VIDEO_SUFFIXES = (".mp4", ".avi", ".mov", ".mkv")
CAMERA_RULE = "pinhole:FOV_DEG or fisheye:FOV_DEG (horizontal field of view, degrees)"
TRACKS_PATH = "hands/tracks.jsonl"
SHEET_PATH = "overlays.jpg"
SUMMARY_PATH = "detect.json"


@dataclass(frozen=True, kw_only=True)
class DetectRunParams(Params):
    """Settings of ``megovista detect``.

    Attributes:
        detect: the detect stage's parameters (backend, ownership, tracking).
        camera: a plain video's camera, ``pinhole:FOV_DEG`` or ``fisheye:FOV_DEG`` (None:
            ``pinhole:90``); a recording has its own calibration and refuses one.
        max_frames: read at most this many frames (None: all).
        sheet: the picture sheet (``sheet.frames``: how many frames it shows).
        with_sheet: write ``overlays.jpg`` at all.
    """

    detect: DetectParams = field(default_factory=DetectParams)
    camera: str | None = None
    max_frames: int | None = None
    sheet: OverlayParams = field(default_factory=OverlayParams)
    with_sheet: bool = True

    def validate(self) -> None:
        if self.max_frames is not None and self.max_frames < 1:
            raise bad("max_frames", "must be at least 1")
        if self.camera is not None:
            parse_camera_spec(self.camera)


@dataclass
class DetectRun:
    """What :func:`run_detect` produced.

    Attributes:
        raw: per frame the backend's detections (before ownership and tracking).
        result: the tracks (``result.frames`` is what ``tracks.jsonl`` holds).
        model: the camera.
        summary: what ``detect.json`` holds.
    """

    raw: list[FrameDetections]
    result: TrackResult
    model: Camera
    summary: dict[str, Any]


def parse_camera_spec(spec: str) -> tuple[str, float]:
    """``pinhole:90`` -> (``pinhole``, 90.0).

    Raises:
        InputError: another kind or a field of view out of range.
    """
    kind, sep, fov = spec.partition(":")
    try:
        deg = float(fov) if sep else float("nan")
    except ValueError:
        deg = float("nan")
    if kind not in ("pinhole", "fisheye") or not math.isfinite(deg):
        raise InputError(f"--camera must be {CAMERA_RULE}, got {spec!r}", field="camera", rule=CAMERA_RULE)
    top = 179.0 if kind == "pinhole" else 360.0
    if not 1.0 <= deg < top:
        raise InputError(f"--camera {kind} field of view must lie in [1, {top:g}) degrees, got {deg:g}",
                         field="camera", rule=CAMERA_RULE)
    return kind, deg


def video_camera(spec: str | None, width: int, height: int) -> Camera:
    """The camera model of a plain video (see the module docstring)."""
    kind, deg = parse_camera_spec(spec or "pinhole:90")
    if kind == "pinhole":
        return Pinhole.from_fov(width, height, deg)
    f = 0.5 * width / (0.5 * math.radians(deg))
    return KannalaBrandt(width, height, f, f, 0.5 * (width - 1), 0.5 * (height - 1), np.zeros(4))


def input_kind(path: Path) -> str:
    """``recording`` or ``video`` by the file's suffix.

    Raises:
        InputError: a missing file or an unknown suffix.
    """
    if not path.is_file():
        raise InputError(f"{path}: no such file", topic=str(path))
    suffix = path.suffix.lower()
    if suffix in RECORDING_SUFFIXES:
        return "recording"
    if suffix in VIDEO_SUFFIXES:
        return "video"
    raise InputError(f"{path}: unknown input kind {suffix or '(no suffix)'!r}", topic=str(path),
                     rule=f"a recording ({', '.join(RECORDING_SUFFIXES)}) or a video ({', '.join(VIDEO_SUFFIXES)})")


class VideoFile:
    """A plain video read with OpenCV, frame by frame (BGR).

    Args:
        path: the file.

    Raises:
        InputError: a file OpenCV cannot open or whose first frame does not decode.
    """

    def __init__(self, path: Path) -> None:
        import cv2

        self.path = path
        self._cap = cv2.VideoCapture(str(path))
        ok, first = self._cap.read() if self._cap.isOpened() else (False, None)
        if not ok or first is None:
            self._cap.release()
            raise InputError(f"{path}: not a video OpenCV can read", topic=str(path),
                             rule="a video file with at least one decodable frame")
        self._first = first
        self.height, self.width = first.shape[:2]
        fps = float(self._cap.get(cv2.CAP_PROP_FPS) or 0.0)
        self.fps_from_file = math.isfinite(fps) and 0.0 < fps < 1000.0
        self.fps = fps if self.fps_from_file else 30.0
        self.frame_count = int(self._cap.get(cv2.CAP_PROP_FRAME_COUNT) or 0)

    def frames(self, stop: int | None = None) -> Iterator[Frame]:
        """``(timestamp_ns, index, image)`` from the first frame, at most ``stop`` of them."""
        i = 0
        image = self._first
        while image is not None and (stop is None or i < stop):
            yield int(round(i * 1e9 / self.fps)), i, image
            i += 1
            ok, image = self._cap.read()
            if not ok:
                image = None

    def close(self) -> None:
        self._cap.release()


def run_detect(input_path: str | Path, out: str | Path, params: DetectRunParams = DetectRunParams(),
               user: dict[str, Path] | None = None, progress: Progress = silent) -> DetectRun:
    """Detect, own and track the hands of a recording's MID frames or of a video; write the outputs.

    Args:
        input_path: a recording (``.mcap``) or a video file.
        out: the output folder (made if needed).
        params: settings.
        user: the stage's user inputs (``detections`` for replay, ``hand_detector_onnx``).
        progress: progress callback.

    Returns:
        The :class:`DetectRun`.

    Raises:
        InputError: a missing or unreadable input, an unknown suffix, replay on a video, a
            camera for a recording.
    """
    path = Path(input_path)
    out = Path(out)
    user = {k: Path(v) for k, v in (user or {}).items() if v is not None}
    kind = input_kind(path)
    t0, c0 = time.perf_counter(), time.process_time()
    if kind == "recording":
        from megovista_core.recording.reader import Recording

        if params.camera is not None:
            raise InputError("--camera is for plain video; a recording carries its calibration", field="camera")
        with Recording(path) as rec:
            model: Camera = rec.calibration.mid.model
            fps = rec.fps
            n = rec.num_frames if params.max_frames is None else min(rec.num_frames, params.max_frames)
            frames = recording_frames(rec, params.with_sheet or needs_images(params.detect, user), n)
            sheet = SheetCollector(params.sheet, n)
            if params.with_sheet:
                frames = sheet.watch(frames)
            raw, facts = detect_frames(frames, model, params.detect, user, progress,
                                       frame_timestamps_ns=rec.frame_timestamps_ns, total=n,
                                       turns=recording_turns(rec) if needs_images(params.detect, user) else None)
        source: dict[str, Any] = {"kind": "recording", "camera": "mid"}
    else:
        if params.detect.backend.backend == "replay" or (params.detect.backend.backend == "auto"
                                                          and "detections" in user):
            raise InputError("the replay backend (--detections) is for recordings: a detections file is "
                             "matched to a recording's MID timestamps", field="detections")
        video = VideoFile(path)
        try:
            model = video_camera(params.camera, video.width, video.height)
            fps = video.fps
            frames = video.frames(params.max_frames)
            total = video.frame_count if params.max_frames is None else min(video.frame_count or params.max_frames,
                                                                             params.max_frames)
            sheet = SheetCollector(params.sheet, total or None)
            if params.with_sheet:
                frames = sheet.watch(frames)
            raw, facts = detect_frames(frames, model, params.detect, user, progress, total=total)
        finally:
            video.close()
        source = {"kind": "video", "camera_spec": params.camera or "pinhole:90", "fps_from_file": video.fps_from_file}
    if not raw:
        raise InputError(f"{path}: no frames to detect in", topic=str(path))
    progress(0.9, "ownership and tracking")
    result, summary = track_frames(raw, model, fps, params.detect.frontend, facts)
    wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    (out / TRACKS_PATH).parent.mkdir(parents=True, exist_ok=True)
    write_frames(out / TRACKS_PATH, result.frames, with_tracking=True)
    summary.update({"ms_per_frame": round(1e3 * wall / len(raw), 2), "wall_s": round(wall, 3),
                    "cpu_ms_per_frame": round(1e3 * cpu / len(raw), 2)})
    files = [TRACKS_PATH, SUMMARY_PATH]
    if params.with_sheet:
        img = sheet.sheet(result.frames)
        if img is not None:
            write_sheet(str(out / SHEET_PATH), img, params.sheet.jpeg_quality)
            files.append(SHEET_PATH)
            summary["sheet_frames"] = sheet.chosen()
    doc = {"input": str(path), **source, "model": model.to_dict(), "summary": summary, "files": sorted(files)}
    (out / SUMMARY_PATH).write_text(json.dumps(doc, indent=2, default=float) + "\n")
    progress(1.0, "done")
    return DetectRun(raw, result, model, summary)


# --------------------------------------------------------------------------- command line
def cmd_detect(a: argparse.Namespace) -> int:
    from megovista_core.progress import progress_printer

    try:
        stage = json.loads(a.params) if a.params else {}
    except ValueError as e:
        raise InputError(f"--params must be a JSON object of the detect stage's parameters: {e}",
                         field="params") from None
    if not isinstance(stage, dict):
        raise InputError("--params must be a JSON object of the detect stage's parameters", field="params")
    chosen = stage.setdefault("backend", {})
    if a.backend or "backend" not in chosen:
        chosen["backend"] = a.backend or ("replay" if a.detections else "mediapipe")
    params = DetectRunParams(detect=DetectParams.from_dict(stage, "detect"), camera=a.camera,
                             max_frames=a.max_frames, sheet=OverlayParams(frames=max(1, a.sheet_frames)),
                             with_sheet=a.sheet_frames > 0)
    run = run_detect(a.input, a.out, params, {"detections": a.detections,
                                              "hand_detector_onnx": a.hand_detector_onnx},
                     progress_printer("detect"))
    s = run.summary
    print(f"{s['frames']} frames, {s['hands']} hands ({s['wearer_hands']} wearer), {s['tracks']} tracks, "
          f"{s['ms_per_frame']:.1f} ms per frame -> {a.out}")
    return 0


def add_detect_command(sub: argparse._SubParsersAction) -> None:
    """Add ``detect`` to the ``megovista`` parser."""
    d = sub.add_parser("detect", help="hands, owners and tracks of a recording or a plain video, with an overlay sheet")
    d.add_argument("input", help="a recording (.mcap) or a video (.mp4, .avi, .mov, .mkv)")
    d.add_argument("out", help="writes hands/tracks.jsonl, overlays.jpg and detect.json here")
    d.add_argument("--backend", choices=["mediapipe", "replay", "onnx"],
                   help="the detector (default: replay with --detections, else mediapipe)")
    d.add_argument("--detections", help="replay: external detections of a recording (DESIGN 4.2)")
    d.add_argument("--hand-detector-onnx", help="onnx: an ego-aware hand detector")
    d.add_argument("--camera", help=f"a video's camera: {CAMERA_RULE}; default pinhole:90")
    d.add_argument("--max-frames", type=int, help="at most this many frames")
    d.add_argument("--sheet-frames", type=int, default=12, help="frames on the overlay sheet (0: no sheet)")
    d.add_argument("--params", help='the detect stage\'s parameters, nested JSON: \'{"frontend": {"min_score": 0.3}}\'')
    d.set_defaults(func=cmd_detect)


__all__ = ["DetectRun", "DetectRunParams", "VideoFile", "add_detect_command", "input_kind", "parse_camera_spec",
           "run_detect", "video_camera"]
