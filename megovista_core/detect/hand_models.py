"""MediaPipe's two hand networks, run directly with LiteRT (``ai-edge-litert``).

The ``mediapipe`` 0.10.21 wheel ships ``palm_detection_full.tflite`` and
``hand_landmark_full.tflite`` (and their ``lite`` versions). Its ``mp.solutions.hands`` graph
decides by itself where the landmark model looks (the previous frame's landmarks, or a palm
detection on the whole image) and cannot be handed a crop. Running the ``.tflite`` files with
LiteRT's interpreter instead gives the tracker the crop: the detector warps exactly the upright
patch it predicted (a perspective view of the fisheye at the lens' own resolution) and reads
the landmarks, presence and handedness of that patch. This module is the two networks and
their decoding, nothing else:

* :class:`PalmDetector` — 192×192 RGB in, palms out (box, 7 keypoints, score): SSD anchors
  and weighted non-maximum suppression as in MediaPipe's ``palm_detection_cpu`` graph;
* :class:`HandLandmarkModel` — a 224×224 RGB crop in, 21 landmarks in crop pixels, the hand
  presence and the probability that it is a right hand (for an un-mirrored image) out.

Both take ``[0, 1]`` float input; the wheel's files are found from the installed package, or
a path may be given.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from megovista_core.errors import InputError

Array = NDArray[np.float64]
PALM_SIZE = 192
LANDMARK_SIZE = 224


def mediapipe_model(name: str) -> Path:
    """The path of one of the ``mediapipe`` wheel's hand models (``palm_detection_full``, ...).

    Raises:
        InputError: mediapipe is not installed or lacks the file.
    """
    import importlib.util

    spec = importlib.util.find_spec("mediapipe")   # its files, without importing it (slow)
    if spec is None or not spec.submodule_search_locations:  # pragma: no cover - the detect extra installs it
        raise InputError("the mediapipe backend needs the 'detect' extra (pip install megovista[detect])")
    sub = "palm_detection" if name.startswith("palm") else "hand_landmark"
    p = Path(list(spec.submodule_search_locations)[0]) / "modules" / sub / f"{name}.tflite"
    if not p.is_file():
        raise InputError(f"{p} is missing: the installed mediapipe ships no {name} model (0.10.21 does)")
    return p


def _interpreter(path: Path, threads: int):  # type: ignore[no-untyped-def]
    try:
        from ai_edge_litert.interpreter import Interpreter
    except ImportError as e:  # pragma: no cover - the detect extra installs it
        raise InputError("the mediapipe backend needs ai-edge-litert (the 'detect' extra)") from e
    if not Path(path).is_file():
        raise InputError(f"hand model {path} does not exist", topic=str(path))
    it = Interpreter(model_path=str(path), num_threads=max(1, int(threads)))
    it.allocate_tensors()
    return it


def palm_anchors(size: int = PALM_SIZE) -> Array:
    """(2016, 2) anchor centres (normalised) of the palm detector (MediaPipe's SSD options:
    strides 8, 16, 16, 16; two anchors per location and layer; fixed unit anchor size)."""
    out = []
    for stride, per_cell in ((8, 2), (16, 6)):
        n = size // stride
        yy, xx = np.meshgrid((np.arange(n) + 0.5) / n, (np.arange(n) + 0.5) / n, indexing="ij")
        c = np.stack([xx.ravel(), yy.ravel()], 1)
        out.append(np.repeat(c, per_cell, axis=0))
    return np.concatenate(out, 0)


@dataclass
class Palm:
    """One palm in the detector's image.

    Attributes:
        center: (2,) box centre, pixels of the image given to the detector.
        size: (2,) box width, height, pixels.
        keypoints: (7, 2) pixels: 0 wrist, 2 middle-finger knuckle, ...
        score: detection score.
    """

    center: Array
    size: Array
    keypoints: Array
    score: float


def _iou(a: Array, b: Array) -> Array:
    """IoU of box a (4,) against boxes b (N, 4), boxes as x0, y0, x1, y1."""
    x0 = np.maximum(a[0], b[:, 0])
    y0 = np.maximum(a[1], b[:, 1])
    x1 = np.minimum(a[2], b[:, 2])
    y1 = np.minimum(a[3], b[:, 3])
    inter = np.clip(x1 - x0, 0, None) * np.clip(y1 - y0, 0, None)
    area = lambda q: (q[..., 2] - q[..., 0]) * (q[..., 3] - q[..., 1])  # noqa: E731
    return inter / np.maximum(area(a) + area(b) - inter, 1e-12)


class PalmDetector:
    """MediaPipe's palm detector.

    Args:
        path: the ``.tflite`` file (default: the wheel's ``palm_detection_full``).
        threads: interpreter threads.
        min_score: detection threshold.
        nms_iou: boxes overlapping more than this are one palm (weighted average).
    """

    def __init__(self, path: str | Path | None = None, threads: int = 1, min_score: float = 0.5,
                 nms_iou: float = 0.3) -> None:
        self._it = _interpreter(Path(path) if path else mediapipe_model("palm_detection_full"), threads)
        self._in = self._it.get_input_details()[0]["index"]
        outs = sorted(self._it.get_output_details(), key=lambda d: int(d["shape"][-1]), reverse=True)
        self._reg, self._cls = outs[0]["index"], outs[1]["index"]
        self._anchors = palm_anchors()
        self.min_score = float(min_score)
        self.nms_iou = float(nms_iou)

    def __call__(self, image_rgb: NDArray[np.uint8]) -> list[Palm]:
        """Palms in a (192, 192, 3) RGB image, best first."""
        if image_rgb.shape != (PALM_SIZE, PALM_SIZE, 3):
            raise ValueError(f"the palm detector takes ({PALM_SIZE}, {PALM_SIZE}, 3) RGB, got {image_rgb.shape}")
        x = (image_rgb.astype(np.float32) / 255.0)[None]
        self._it.set_tensor(self._in, x)
        self._it.invoke()
        reg = self._it.get_tensor(self._reg)[0].astype(np.float64)      # (2016, 18)
        logit = self._it.get_tensor(self._cls)[0, :, 0].astype(np.float64)
        score = 1.0 / (1.0 + np.exp(-np.clip(logit, -100.0, 100.0)))
        keep = np.nonzero(score >= self.min_score)[0]
        if keep.size == 0:
            return []
        a = self._anchors[keep]
        r = reg[keep] / PALM_SIZE
        c = r[:, 0:2] + a
        wh = r[:, 2:4]
        kp = r[:, 4:18].reshape(-1, 7, 2) + a[:, None, :]
        boxes = np.concatenate([c - wh / 2, c + wh / 2], 1)
        s = score[keep]
        order = np.argsort(-s)
        palms: list[Palm] = []
        remaining = order
        while remaining.size:
            i = remaining[0]
            ov = _iou(boxes[i], boxes[remaining])
            group = remaining[ov > self.nms_iou]
            w = s[group][:, None]
            cc = (c[group] * w).sum(0) / w.sum()
            ww = (wh[group] * w).sum(0) / w.sum()
            kk = (kp[group] * w[:, :, None]).sum(0) / w.sum()
            palms.append(Palm(cc * PALM_SIZE - 0.5, ww * PALM_SIZE, kk * PALM_SIZE - 0.5, float(s[i])))
            remaining = remaining[ov <= self.nms_iou]
        return palms


@dataclass
class Landmarks:
    """The landmark model's answer for one crop.

    Attributes:
        uv: (21, 2) landmarks, crop pixels (pixel centres at integers).
        depth: (21,) relative depth, crop pixels (wrist-relative, scaled like x).
        presence: probability that the crop holds a hand.
        right: probability that it is a right hand (un-mirrored image).
    """

    uv: Array
    depth: Array
    presence: float
    right: float


class HandLandmarkModel:
    """MediaPipe's 21-landmark hand model on a 224×224 crop.

    Args:
        path: the ``.tflite`` file (default: the wheel's ``hand_landmark_full``).
        threads: interpreter threads.
    """

    def __init__(self, path: str | Path | None = None, threads: int = 1) -> None:
        self._it = _interpreter(Path(path) if path else mediapipe_model("hand_landmark_full"), threads)
        self._in = self._it.get_input_details()[0]["index"]
        by_name = {d["name"]: d["index"] for d in self._it.get_output_details()}
        # Identity: 63 image landmarks, Identity_1: presence, Identity_2: handedness, Identity_3:
        # world landmarks. Identity_2 near 1 is what the solution labels "Left" for its selfie
        # convention, i.e. a right hand in an un-mirrored image (checked against mp.solutions).
        self._lm, self._pres, self._hand = by_name["Identity"], by_name["Identity_1"], by_name["Identity_2"]

    def __call__(self, crop_rgb: NDArray[np.uint8]) -> Landmarks:
        if crop_rgb.shape != (LANDMARK_SIZE, LANDMARK_SIZE, 3):
            raise ValueError(f"the landmark model takes ({LANDMARK_SIZE}, {LANDMARK_SIZE}, 3) RGB, "
                             f"got {crop_rgb.shape}")
        self._it.set_tensor(self._in, (crop_rgb.astype(np.float32) / 255.0)[None])
        self._it.invoke()
        lm = self._it.get_tensor(self._lm)[0].astype(np.float64).reshape(21, 3)
        pres = float(self._it.get_tensor(self._pres).ravel()[0])
        right = float(self._it.get_tensor(self._hand).ravel()[0])
        return Landmarks(lm[:, :2] - 0.5, lm[:, 2], pres, right)


__all__ = ["HandLandmarkModel", "Landmarks", "LANDMARK_SIZE", "PALM_SIZE", "Palm", "PalmDetector",
           "mediapipe_model", "palm_anchors"]
