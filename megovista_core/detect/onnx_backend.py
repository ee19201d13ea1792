"""The ``onnx`` detection backend: a user-supplied ego-aware hand detector (DESIGN 8 plug-in).

The model is loaded from a path the user gives (``onnxruntime``, CPU) and must follow this
contract:

* **input** — one float32 tensor ``(1, 3, H, W)``: the MID fisheye image, RGB, values in
  [0, 1], resized to the model's ``H × W`` when those are fixed (the full image otherwise);
* **outputs**, by name:
  ``boxes`` ``(N, 4)`` ``u0, v0, u1, v1`` in input pixels; ``scores`` ``(N,)`` in [0, 1];
  ``wearer`` ``(N,)`` probability that the hand is the wearer's; ``right`` ``(N,)``
  probability of a right hand; optionally ``keypoints`` ``(N, 21, 3)`` ``u, v`` in input
  pixels and a confidence, joint order of DESIGN 4.5.

Without ``keypoints`` the 21 keypoints come from MediaPipe's landmark model run on a
perspective view centred on each box (:mod:`megovista_core.camera.views`); a box where it
finds no hand keeps keypoints of confidence 0 at the box centre. The detector's ``wearer``
output is an ownership cue (``HandDetection.wearer_prob``) that the pipeline's ownership
step combines with its own; it is never copied into the labels unexamined.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
from numpy.typing import NDArray

from megovista_core.camera.kannala_brandt import KannalaBrandt
from megovista_core.camera.views import view_towards
from megovista_core.detect.detections import NUM_KEYPOINTS, HandDetection
from megovista_core.detect.mediapipe_backend import MediaPipeParams, PerspectiveLandmarker
from megovista_core.errors import InputError
from megovista_core.geometry.boxes import keypoint_box
from megovista_core.params import Params

REQUIRED_OUTPUTS = ("boxes", "scores", "wearer", "right")
CONTRACT = ("input float32 (1,3,H,W) RGB in [0,1]; outputs boxes (N,4) u0,v0,u1,v1 input px, "
            "scores (N,), wearer (N,), right (N,), optional keypoints (N,21,3)")


@dataclass(frozen=True, kw_only=True)
class OnnxDetectorParams(Params):
    """Settings of the ONNX backend.

    Attributes:
        min_score: boxes below this score are dropped.
        crop_scale: the landmark view spans this many times the box's angular size.
        crop_size: the landmark view's pixels.
        threads: onnxruntime intra-op threads (0: its default).
    """

    min_score: float = 0.3
    crop_scale: float = 1.8
    crop_size: int = 256
    threads: int = 0


def open_session(path: str | Path, threads: int = 0):  # -> onnxruntime.InferenceSession
    """An onnxruntime CPU session for a user model.

    Raises:
        InputError: no such file or not a loadable ONNX model.
    """
    import onnxruntime as ort

    p = Path(path)
    if not p.is_file():
        raise InputError(f"ONNX model {p} does not exist", topic=str(p))
    opts = ort.SessionOptions()
    if threads:
        opts.intra_op_num_threads = threads
    try:
        return ort.InferenceSession(str(p), opts, providers=["CPUExecutionProvider"])
    except Exception as e:  # noqa: BLE001 - onnxruntime raises its own exception types
        raise InputError(f"{p} is not a loadable ONNX model: {e}", topic=str(p), rule=CONTRACT) from None


class OnnxDetector:
    """A user's ego-aware detector (see the module docstring for the contract).

    Args:
        path: the ``.onnx`` file.
        model: the MID camera.
        params: settings.
    """

    name = "onnx"
    needs_images = True

    def __init__(self, path: str | Path, model: KannalaBrandt,
                 params: OnnxDetectorParams = OnnxDetectorParams()) -> None:
        self.path = Path(path)
        self.model = model
        self.params = params
        self.session = open_session(path, params.threads)
        inputs = self.session.get_inputs()
        if len(inputs) != 1 or len(inputs[0].shape) != 4:
            raise InputError(f"{path}: expected one (1, 3, H, W) input", topic=str(path),
                             field="inputs", rule=CONTRACT)
        self.input_name = inputs[0].name
        shape = inputs[0].shape
        self.input_hw = ((int(shape[2]), int(shape[3])) if isinstance(shape[2], int) and isinstance(shape[3], int)
                         else (model.height, model.width))
        names = {o.name for o in self.session.get_outputs()}
        missing = [n for n in REQUIRED_OUTPUTS if n not in names]
        if missing:
            raise InputError(f"{path}: outputs {missing} missing", topic=str(path), field="outputs",
                             rule=CONTRACT)
        self.has_keypoints = "keypoints" in names
        self._landmarker: PerspectiveLandmarker | None = None

    def close(self) -> None:
        if self._landmarker is not None:
            self._landmarker.close()
            self._landmarker = None

    def _run(self, image: NDArray[np.uint8]) -> dict[str, np.ndarray]:
        H, W = self.input_hw
        img = image if image.ndim == 3 else cv2.cvtColor(image, cv2.COLOR_GRAY2BGR)
        if img.shape[:2] != (H, W):
            img = cv2.resize(img, (W, H), interpolation=cv2.INTER_AREA)
        x = cv2.cvtColor(img, cv2.COLOR_BGR2RGB).astype(np.float32).transpose(2, 0, 1)[None] / 255.0
        names = list(REQUIRED_OUTPUTS) + (["keypoints"] if self.has_keypoints else [])
        outs = self.session.run(names, {self.input_name: x})
        return dict(zip(names, outs))

    def _landmarks(self, image: NDArray[np.uint8], box: np.ndarray) -> np.ndarray:
        """(21, 3) keypoints from MediaPipe on a view centred on the box."""
        m = self.model
        if self._landmarker is None:
            self._landmarker = PerspectiveLandmarker(MediaPipeParams(), max_hands=2)
        corners = np.array([[box[0], box[1]], [box[2], box[3]], [box[0], box[3]], [box[2], box[1]]])
        rays, ok = m.unproject(np.vstack([0.5 * (box[:2] + box[2:]), corners]))
        if not ok[0]:
            return np.concatenate([np.tile(0.5 * (box[:2] + box[2:]), (NUM_KEYPOINTS, 1)),
                                   np.zeros((NUM_KEYPOINTS, 1))], 1)
        half = float(np.degrees(np.arccos(np.clip(rays[1:] @ rays[0], -1, 1))).max())
        fov = float(np.clip(2 * half * self.params.crop_scale, 20.0, 150.0))
        view = view_towards(rays[0], fov, self.params.crop_size)
        hands = self._landmarker(view.render(image, m))
        if not hands:
            return np.concatenate([np.tile(0.5 * (box[:2] + box[2:]), (NUM_KEYPOINTS, 1)),
                                   np.zeros((NUM_KEYPOINTS, 1))], 1)
        best = min(hands, key=lambda h: float(np.linalg.norm(h.uv.mean(0) - view.center)))
        uv, ok = view.to_fisheye(best.uv, m)
        conf = np.where(ok & m.in_image(uv), best.score, 0.0)
        return np.concatenate([uv, conf[:, None]], 1)

    def detect(self, image: NDArray[np.uint8] | None, timestamp_ns: int = 0, index: int = 0,
               turn: NDArray[np.float64] | None = None) -> list[HandDetection]:
        """Hands in one MID image (MID fisheye pixels)."""
        if image is None:
            raise ValueError("the onnx backend needs the MID image")
        out = self._run(image)
        H, W = self.input_hw
        sx, sy = self.model.width / W, self.model.height / H
        boxes = np.asarray(out["boxes"], np.float64).reshape(-1, 4)
        n = len(boxes)
        scores = np.asarray(out["scores"], np.float64).reshape(n)
        wearer = np.asarray(out["wearer"], np.float64).reshape(n)
        right = np.asarray(out["right"], np.float64).reshape(n)
        kps = np.asarray(out["keypoints"], np.float64).reshape(n, NUM_KEYPOINTS, 3) if self.has_keypoints else None
        dets: list[HandDetection] = []
        m = self.model
        for i in range(n):
            if not np.isfinite(scores[i]) or scores[i] < self.params.min_score:
                continue
            # Pixel-centre convention: input pixel centres at integers map through (c + 0.5)·s − 0.5.
            box = np.array([(boxes[i, 0] + 0.5) * sx - 0.5, (boxes[i, 1] + 0.5) * sy - 0.5,
                            (boxes[i, 2] + 0.5) * sx - 0.5, (boxes[i, 3] + 0.5) * sy - 0.5])
            box = np.clip(box, 0, [m.width - 1, m.height - 1, m.width - 1, m.height - 1])
            if kps is not None:
                kp = kps[i].copy()
                kp[:, 0] = (kp[:, 0] + 0.5) * sx - 0.5
                kp[:, 1] = (kp[:, 1] + 0.5) * sy - 0.5
                kp[:, 2] = np.clip(kp[:, 2], 0, 1)
            else:
                kp = self._landmarks(image, box)
                if (kp[:, 2] > 0).sum() >= 11:
                    box = keypoint_box(kp[:, :2], kp[:, 2] > 0, m.width, m.height, 0.1)
            dets.append(HandDetection(box, float(np.clip(scores[i], 0, 1)),
                                      "right" if right[i] >= 0.5 else "left", kp,
                                      wearer_prob=float(np.clip(wearer[i], 0, 1))))
        return dets


__all__ = ["CONTRACT", "OnnxDetector", "OnnxDetectorParams", "REQUIRED_OUTPUTS", "open_session"]
