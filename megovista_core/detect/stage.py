"""The ``detect`` stage: hand detection, ownership and tracking over a recording's MID frames.

Reads the recording (and, for the ``replay`` backend, the user's detections file, DESIGN
4.2), runs the chosen backend on every MID frame, then ownership and tracking
(:mod:`~megovista_core.detect.frontend`), and writes ``tracks.jsonl`` (published as
``hands/tracks.jsonl``, DESIGN 4.4): one line per MID frame, every hand kept (others too,
``owner`` ``other``) with ``track``, ``owner`` and the final per-track ``handedness``; at most
one wearer-left and one wearer-right per frame; hands the tracker interpolated across a
short gap carry ``"filled": true``. ``auto`` picks ``replay`` when the user gave detections,
else ``mediapipe``.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path

from megovista_core.detect.backends import BackendParams, make_backend, resolve_backend
from megovista_core.detect.detections import TRACKS_FILE, FrameDetections, read_detections, write_frames
from megovista_core.detect.frontend import FrontendParams, track_and_assign
from megovista_core.params import Params
from megovista_core.progress import Progress
from megovista_core.stage import StageInputs, StageResult, StageSpec, UserInput, register


def check_detections(path: Path, recording: Path) -> None:
    """An external detections file (DESIGN 4.2) against the recording's MID frames.

    Raises:
        InputError: naming the line and field that is wrong.
    """
    from megovista_core.recording.reader import Recording

    with Recording(recording) as rec:
        read_detections(path, rec.frame_timestamps_ns)


DETECTIONS = UserInput(name="detections", kind="file", source="upload", check=check_detections,
                       help="external hand detections (DESIGN 4.2, JSON Lines, one line per MID frame)")
HAND_DETECTOR_ONNX = UserInput(name="hand_detector_onnx", kind="file", source="plugin",
                               help="an ego-aware hand detector (ONNX) for the onnx backend")


@dataclass(frozen=True, kw_only=True)
class DetectParams(Params):
    """Parameters of the detect stage.

    Attributes:
        backend: which detector and its settings (``backend.backend``: ``auto`` | ``replay`` |
            ``mediapipe`` | ``onnx``).
        frontend: ownership and tracking settings.
    """

    backend: BackendParams = field(default_factory=BackendParams)
    frontend: FrontendParams = field(default_factory=FrontendParams)


def detect_frames(recording_path: Path, params: DetectParams, user: dict[str, Path],
                  progress: Progress) -> tuple[list[FrameDetections], dict]:
    """Run the backend over every MID frame.

    Returns:
        (frames, facts): the raw detections per frame and a summary (backend, frames, fps,
        timing, and the MID camera as ``mid_camera``).
    """
    from megovista_core.recording.reader import Recording

    with Recording(recording_path) as rec:
        ts = rec.frame_timestamps_ns
        model = rec.calibration.mid.model
        backend = make_backend(params.backend, model, ts, user)
        frames: list[FrameDetections] = []
        t0 = time.perf_counter()
        n = len(ts)
        try:
            if backend.needs_images:
                for fr in rec.iter_frames(cameras=["mid"]):
                    frames.append(FrameDetections(fr.timestamp_ns,
                                                  backend.detect(fr.image("mid"), fr.timestamp_ns, fr.sequence)))
                    if fr.sequence % 10 == 0:
                        progress(0.9 * (fr.sequence + 1) / n, f"frame {fr.sequence + 1}/{n}")
            else:
                for i, t in enumerate(ts):
                    frames.append(FrameDetections(int(t), backend.detect(None, int(t), i)))
        finally:
            backend.close()
        wall = time.perf_counter() - t0
        fps = rec.fps
    facts = {"backend": backend.name, "frames": n, "fps": fps,
             "detect_ms_per_frame": round(1e3 * wall / max(n, 1), 2), "mid_camera": model.to_dict()}
    return frames, facts


def run(params: DetectParams, inputs: StageInputs, workdir: Path, progress: Progress) -> StageResult:
    from megovista_core.camera.kannala_brandt import KannalaBrandt

    kind = resolve_backend(params.backend, inputs.user)
    progress(0.0, f"detecting ({kind})")
    frames, facts = detect_frames(inputs.recording, params, inputs.user, progress)
    model = KannalaBrandt.from_dict(facts.pop("mid_camera"))
    progress(0.9, "ownership and tracking")
    result = track_and_assign(frames, model, facts["fps"], params.frontend)
    write_frames(workdir / TRACKS_FILE, result.frames, with_tracking=True)
    hands = [h for fr in result.frames for h in fr.hands]
    summary = dict(facts)
    summary.update({
        "hands": len(hands),
        "wearer_hands": sum(h.owner == "wearer" for h in hands),
        "other_hands": sum(h.owner == "other" for h in hands),
        "filled_hands": result.n_filled, "tracks": result.n_tracks,
        "wearer_left_frames": sum(any(h.owner == "wearer" and h.handedness == "left" for h in fr.hands)
                                  for fr in result.frames),
        "wearer_right_frames": sum(any(h.owner == "wearer" and h.handedness == "right" for h in fr.hands)
                                   for fr in result.frames),
        "demoted_by_one_per_side": result.n_demoted, "side_swapped": result.n_side_swapped,
        "hand_model_for_reach": "built-in MANO-compatible skeleton (joints only, not official MANO)",
    })
    progress(1.0, "done")
    return StageResult([TRACKS_FILE], summary)


SPEC = register(StageSpec(
    name="detect", deps=("ingest",), run=run, params_type=DetectParams,
    inputs=(DETECTIONS, HAND_DETECTOR_ONNX), writes=(TRACKS_FILE,),
    publishes=((TRACKS_FILE, "hands/tracks.jsonl"),),
    presets={"replay": {"backend": {"backend": "replay"}}, "mediapipe": {"backend": {"backend": "mediapipe"}},
             "onnx": {"backend": {"backend": "onnx"}}}))
