"""Detection backends behind one interface, and the factory the detect stage uses.

Every backend turns MID frames into :class:`~megovista_core.detect.detections.HandDetection`
lists — boxes, 21 keypoints in MID fisheye pixels with confidences, handedness — through
``detect(image, timestamp_ns, index)``, called once per MID frame in order:

* ``mediapipe`` (:mod:`~megovista_core.detect.mediapipe_backend`): MediaPipe's shipped hand
  models on virtual perspective views; the default for real footage;
* ``onnx`` (:mod:`~megovista_core.detect.onnx_backend`): a user's ego-aware detector by path;
* ``replay`` (:class:`ReplayDetector`): a detections file of DESIGN 4.2 (external detectors,
  the simulator's stand-in detector), validated against the recording's MID frames.

``needs_images`` tells the stage whether to decode the MID images at all.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal, Protocol, Sequence

import numpy as np
from numpy.typing import NDArray

from megovista_core.camera.kannala_brandt import KannalaBrandt
from megovista_core.detect.detections import FrameDetections, HandDetection, read_detections
from megovista_core.detect.mediapipe_backend import MediaPipeParams
from megovista_core.detect.onnx_backend import OnnxDetectorParams
from megovista_core.errors import InputError
from megovista_core.params import Params



class DetectionBackend(Protocol):
    """What the detect stage needs of a backend."""

    name: str
    needs_images: bool

    def detect(self, image: NDArray[np.uint8] | None, timestamp_ns: int, index: int,
               turn: NDArray[np.float64] | None = None) -> list[HandDetection]:
        """Detections of MID frame ``index`` (captured at ``timestamp_ns``); ``turn`` is the
        camera's rotation since the previous frame where the IMU gives it (a tracking backend
        predicts its crops with it; others ignore it)."""
        ...

    def close(self) -> None:
        ...


class ReplayDetector:
    """Detections read from a file (DESIGN 4.2), replayed frame by frame.

    Args:
        path: the JSON Lines file.
        frame_timestamps_ns: (F,) the recording's MID frames; the file must match them.

    Raises:
        InputError: a malformed file (line and field named) or frames that do not match.
    """

    name = "replay"
    needs_images = False

    def __init__(self, path: str | Path, frame_timestamps_ns: Sequence[int] | NDArray[np.int64]) -> None:
        self.path = Path(path)
        self.frames: list[FrameDetections] = read_detections(path, frame_timestamps_ns)

    def detect(self, image: NDArray[np.uint8] | None, timestamp_ns: int, index: int,
               turn: NDArray[np.float64] | None = None) -> list[HandDetection]:
        fr = self.frames[index]
        if fr.timestamp_ns != int(timestamp_ns):
            raise InputError(f"{self.path}: frame {index} is {fr.timestamp_ns}, the recording's is {timestamp_ns}",
                             topic=str(self.path), field="timestamp_ns")
        return [h.copy() for h in fr.hands]

    def close(self) -> None:
        pass


@dataclass(frozen=True, kw_only=True)
class BackendParams(Params):
    """Which backend and its settings.

    Attributes:
        backend: ``auto`` (replay when the user gave detections, else mediapipe), ``replay``,
            ``mediapipe`` or ``onnx`` (the model is the user input ``hand_detector_onnx``).
        mediapipe: MediaPipe settings.
        onnx: ONNX settings.
    """

    backend: Literal["auto", "replay", "mediapipe", "onnx"] = "auto"
    mediapipe: MediaPipeParams = field(default_factory=MediaPipeParams)
    onnx: OnnxDetectorParams = field(default_factory=OnnxDetectorParams)


def resolve_backend(params: BackendParams, user: dict[str, Path]) -> str:
    """The backend that ``auto`` stands for, checked against what the user supplied.

    Raises:
        InputError: replay without detections, onnx without a model.
    """
    kind = params.backend
    if kind == "auto":
        kind = "replay" if user.get("detections") is not None else "mediapipe"
    if kind == "replay" and user.get("detections") is None:
        raise InputError("the replay backend needs a detections file (--detections)", field="detections")
    if kind == "onnx" and user.get("hand_detector_onnx") is None:
        raise InputError("the onnx backend needs the detector as the user input hand_detector_onnx "
                         "(--hand-detector-onnx, or the worker plug-in setting)", field="hand_detector_onnx")
    return kind


def make_backend(params: BackendParams, model: KannalaBrandt, frame_timestamps_ns: NDArray[np.int64],
                 user: dict[str, Path]) -> DetectionBackend:
    """Build the backend for a recording.

    Args:
        params: the choice and settings.
        model: the MID camera.
        frame_timestamps_ns: (F,) MID frames.
        user: user inputs (``detections``, ``hand_detector_onnx``).
    """
    kind = resolve_backend(params, user)
    if kind == "replay":
        return ReplayDetector(user["detections"], frame_timestamps_ns)
    if kind == "onnx":
        from megovista_core.detect.onnx_backend import OnnxDetector

        path = user["hand_detector_onnx"]
        return OnnxDetector(path, model, params.onnx)
    from megovista_core.detect.mediapipe_backend import MediaPipeDetector

    return MediaPipeDetector(model, params.mediapipe)


__all__ = ["BackendParams", "DetectionBackend", "ReplayDetector", "make_backend",
           "resolve_backend"]
