"""The ``detect`` stage: hand detection, ownership and tracking over a recording's MID frames.

Reads the recording (and, for the ``replay`` backend, the user's detections file, DESIGN
4.2), runs the chosen backend on every MID frame, then ownership and tracking
(:mod:`~megovista_core.detect.frontend`), and writes ``tracks.jsonl`` (published as
``hands/tracks.jsonl``, DESIGN 4.4): one line per MID frame, every hand kept (others too,
``owner`` ``other``) with ``track``, ``owner`` and the final per-track ``handedness``; at most
one wearer-left and one wearer-right per frame; hands the tracker interpolated across a
short gap carry ``"filled": true``. ``auto`` picks ``replay`` when the user gave detections,
else ``mediapipe``.

:func:`detect_frames` takes any ``(timestamp_ns, index, image)`` frames and their camera, and
:func:`track_frames` does the rest: the stage feeds them a recording's MID frames
(:func:`recording_frames`), ``megovista detect`` (:mod:`~megovista_core.detect.run`) a
recording's or a plain video's — one code path.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Iterable, Iterator, Union

import numpy as np
from numpy.typing import NDArray

from megovista_core.camera.kannala_brandt import KannalaBrandt
from megovista_core.camera.pinhole import Pinhole
from megovista_core.detect.backends import BackendParams, make_backend, resolve_backend
from megovista_core.detect.detections import TRACKS_FILE, FrameDetections, read_detections, write_frames
from megovista_core.detect.frontend import FrontendParams, track_and_assign
from megovista_core.detect.track_finalize import TrackResult
from megovista_core.params import Params
from megovista_core.progress import Progress
from megovista_core.stage import StageInputs, StageResult, StageSpec, UserInput, register

if TYPE_CHECKING:
    from megovista_core.recording.reader import Recording

Camera = Union[KannalaBrandt, Pinhole]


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


Frame = tuple[int, int, "NDArray[np.uint8] | None"]
"""One frame for :func:`detect_frames`: ``(timestamp_ns, index, image)``; the image is None
where the backend needs none (replay)."""


def needs_images(params: DetectParams, user: dict[str, Path]) -> bool:
    """Whether the chosen backend reads images (every backend but ``replay`` does)."""
    return resolve_backend(params.backend, user) != "replay"


def recording_frames(rec: Recording, images: bool = True, stop: int | None = None) -> Iterator[Frame]:
    """A recording's MID frames in order (``images=False``: timestamps only, nothing decoded)."""
    if images:
        for fr in rec.iter_frames(stop=stop, cameras=["mid"]):
            yield fr.timestamp_ns, fr.sequence, fr.image("mid")
    else:
        for i, t in enumerate(rec.frame_timestamps_ns[:stop]):
            yield int(t), i, None


def recording_turns(rec: Recording) -> NDArray[np.float64] | None:
    """MID's rotation between consecutive frames from the recording's gyroscope (None without
    an IMU or its extrinsics)."""
    from megovista_core.detect.head_motion import camera_turns

    imu, calib = rec.imu(), rec.calibration
    if imu is None or calib.imu_from_rig is None or len(imu) < 2:
        return None
    return camera_turns(rec.frame_timestamps_ns, imu.timestamps_ns + int(calib.time_offset_ns),
                        imu.angular_velocity, calib.imu_from_rig.R)


def detect_frames(frames: Iterable[Frame], model: Camera, params: DetectParams, user: dict[str, Path],
                  progress: Progress, *, frame_timestamps_ns: NDArray[np.int64] | None = None,
                  total: int | None = None, turns: NDArray[np.float64] | None = None
                  ) -> tuple[list[FrameDetections], dict]:
    """Run the backend over a sequence of frames (a recording's MID frames, a video's frames).

    Args:
        frames: ``(timestamp_ns, index, image)`` in order, index from 0.
        model: the camera the images come from (a :class:`KannalaBrandt` or a
            :class:`~megovista_core.camera.pinhole.Pinhole`).
        params: the stage's settings (only ``backend`` is read here).
        user: user inputs (``detections``, ``hand_detector_onnx``).
        progress: progress callback (0 to 0.9 over the frames).
        frame_timestamps_ns: (F,) every frame's timestamp, for the replay backend (which
            checks its file against them); None where replay is not possible.
        total: the number of frames, for progress only.
        turns: (F, 3, 3) the camera's rotation since the previous frame, by frame index
            (:func:`~megovista_core.detect.head_motion.camera_turns`), or None without an IMU.

    Returns:
        (frames, facts): the raw detections per frame and a summary (backend, frames,
        timing: ``detect_ms_per_frame`` covers decoding and detection).
    """
    ts = np.zeros(0, np.int64) if frame_timestamps_ns is None else frame_timestamps_ns
    backend = make_backend(params.backend, model, ts, user)
    out: list[FrameDetections] = []
    t0 = time.perf_counter()
    try:
        for t, i, image in frames:
            turn = None if turns is None or i >= len(turns) else turns[i]
            out.append(FrameDetections(int(t), backend.detect(image, int(t), int(i), turn=turn)))
            if total and i % 10 == 0:
                progress(0.9 * (i + 1) / total, f"frame {i + 1}/{total}")
    finally:
        backend.close()
    wall = time.perf_counter() - t0
    facts = {"backend": backend.name, "frames": len(out),
             "detect_ms_per_frame": round(1e3 * wall / max(len(out), 1), 2)}
    if hasattr(backend, "stats"):
        facts["network_runs"] = dict(backend.stats)   # palm and landmark passes (mediapipe)
    return out, facts


def track_frames(frames: list[FrameDetections], model: Camera, fps: float, params: FrontendParams,
                 facts: dict) -> tuple[TrackResult, dict]:
    """Ownership and tracking of :func:`detect_frames`' output, and the stage's summary.

    Returns:
        (result, summary): the tracks and ``facts`` with the hand, track and side counts added.
    """
    result = track_and_assign(frames, model, fps, params)
    hands = [h for fr in result.frames for h in fr.hands]
    summary = dict(facts)
    summary.update({
        "fps": fps,
        "hands": len(hands),
        "wearer_hands": sum(h.owner == "wearer" for h in hands),
        "other_hands": sum(h.owner == "other" for h in hands),
        "filled_hands": result.n_filled, "tracks": result.n_tracks,
        "wearer_left_frames": sum(any(h.owner == "wearer" and h.handedness == "left" for h in fr.hands)
                                  for fr in result.frames),
        "wearer_right_frames": sum(any(h.owner == "wearer" and h.handedness == "right" for h in fr.hands)
                                   for fr in result.frames),
        "demoted_by_one_per_side": result.n_demoted, "side_swapped": result.n_side_swapped,
        "wearer_fragments": result.wearer_fragments,
    })
    return result, summary


def run(params: DetectParams, inputs: StageInputs, workdir: Path, progress: Progress) -> StageResult:
    from megovista_core.recording.reader import Recording

    kind = resolve_backend(params.backend, inputs.user)
    progress(0.0, f"detecting ({kind})")
    with Recording(inputs.recording) as rec:
        model = rec.calibration.mid.model
        fps = rec.fps
        images = needs_images(params, inputs.user)
        frames, facts = detect_frames(recording_frames(rec, images), model, params,
                                      inputs.user, progress, frame_timestamps_ns=rec.frame_timestamps_ns,
                                      total=rec.num_frames, turns=recording_turns(rec) if images else None)
    progress(0.9, "ownership and tracking")
    result, summary = track_frames(frames, model, fps, params.frontend, facts)
    write_frames(workdir / TRACKS_FILE, result.frames, with_tracking=True)
    summary["hand_model_for_reach"] = "built-in MANO-compatible skeleton (joints only, not official MANO)"
    progress(1.0, "done")
    return StageResult([TRACKS_FILE], summary)


SPEC = register(StageSpec(
    name="detect", deps=("ingest",), run=run, params_type=DetectParams,
    inputs=(DETECTIONS, HAND_DETECTOR_ONNX), writes=(TRACKS_FILE,),
    publishes=((TRACKS_FILE, "hands/tracks.jsonl"),),
    presets={"replay": {"backend": {"backend": "replay"}}, "mediapipe": {"backend": {"backend": "mediapipe"}},
             "onnx": {"backend": {"backend": "onnx"}}}))
