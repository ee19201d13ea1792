"""The ``mediapipe`` detection backend: MediaPipe Hands on virtual perspective views.

MediaPipe's hand models as shipped in the ``mediapipe`` 0.10.21 wheel (palm detector +
21-landmark model, ``mp.solutions.hands``) were trained on ordinary photographs, so the MID
fisheye image is first cut into pinhole views (:mod:`megovista_core.camera.views`) covering
the central and lower field; the landmarks found in each view are carried back to fisheye
pixels through the same rays (KB model), and a hand seen in two overlapping views is kept
once (the copy nearer its view's centre). Facts of the model that shape this code:

* its handedness label assumes a mirrored (selfie) image; our views are not mirrored, so the
  label is swapped;
* it reports no per-landmark confidence and no presence score through this API: a hand's
  ``score`` is its handedness-classification score and every keypoint gets that confidence,
  lowered where the landmark leaves its view or the lens;
* ``static_image_mode=False`` (tracking, one MediaPipe graph per view) runs the palm
  detector only when a view has lost its hands — the mode for video; ``True`` runs it on
  every frame (photographs).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray

from megovista_core.camera.kannala_brandt import KannalaBrandt
from megovista_core.camera.views import PerspectiveView, ViewLayout, lower_field_views
from megovista_core.detect.detections import HandDetection
from megovista_core.geometry.boxes import keypoint_box
from megovista_core.params import Params

Array = NDArray[np.float64]


@dataclass(frozen=True, kw_only=True)
class MediaPipeParams(Params):
    """Settings of the MediaPipe backend.

    Attributes:
        layout: the virtual views.
        model_complexity: 0 (lite) or 1 (full) landmark model.
        static_image_mode: detect palms on every frame (True) or track (False).
        min_detection_confidence: palm-detector threshold.
        min_tracking_confidence: landmark-presence threshold for keeping a track.
        max_hands_per_view: hands MediaPipe may return per view.
        duplicate_radius: two hands whose mean keypoint distance is below this fraction of
            the larger box diagonal are one hand.
        box_margin: the box around the keypoints grows by this fraction of its size.
        clahe: equalise each view's contrast (CLAHE on luminance) before detection — for dim
            footage such as headset SLAM cameras.
    """

    layout: ViewLayout = field(default_factory=ViewLayout)
    model_complexity: int = 1
    static_image_mode: bool = False
    min_detection_confidence: float = 0.5
    min_tracking_confidence: float = 0.5
    max_hands_per_view: int = 4
    duplicate_radius: float = 0.25
    box_margin: float = 0.1
    clahe: bool = False


def _solution(params: MediaPipeParams, static: bool, max_hands: int) -> Any:
    import mediapipe as mp

    return mp.solutions.hands.Hands(static_image_mode=static, max_num_hands=max_hands,
                                    model_complexity=params.model_complexity,
                                    min_detection_confidence=params.min_detection_confidence,
                                    min_tracking_confidence=params.min_tracking_confidence)


@dataclass
class ViewHand:
    """One hand as MediaPipe reports it in one (perspective) image.

    Attributes:
        uv: (21, 2) pixels of that image (pixel centres at integers).
        handedness: ``left``/``right`` for the un-mirrored image.
        score: handedness-classification score.
    """

    uv: Array
    handedness: str
    score: float


def run_solution(solution: Any, image_bgr: NDArray[np.uint8]) -> list[ViewHand]:
    """Run a MediaPipe Hands solution on one ordinary (perspective, un-mirrored) image.

    Args:
        solution: an ``mp.solutions.hands.Hands``.
        image_bgr: (H, W, 3) uint8 BGR, or (H, W) gray.

    Returns:
        The hands found, handedness corrected for the selfie convention.
    """
    img = image_bgr if image_bgr.ndim == 3 else cv2.cvtColor(image_bgr, cv2.COLOR_GRAY2BGR)
    rgb = np.ascontiguousarray(cv2.cvtColor(img, cv2.COLOR_BGR2RGB))
    res = solution.process(rgb)
    H, W = rgb.shape[:2]
    out: list[ViewHand] = []
    if not res.multi_hand_landmarks:
        return out
    for lm, hd in zip(res.multi_hand_landmarks, res.multi_handedness):
        uv = np.array([[p.x * W - 0.5, p.y * H - 0.5] for p in lm.landmark], dtype=np.float64)
        c = hd.classification[0]
        # The label is for a mirrored image: "Left" is the right hand of an un-mirrored one.
        side = "right" if c.label.lower() == "left" else "left"
        out.append(ViewHand(uv, side, float(c.score)))
    return out


_CLAHE = cv2.createCLAHE(clipLimit=2.0, tileGridSize=(4, 4))


def equalize(img: NDArray[np.uint8]) -> NDArray[np.uint8]:
    """Contrast-limited histogram equalisation of the luminance (gray or BGR in, same out)."""
    if img.ndim == 2:
        return _CLAHE.apply(img)
    lab = cv2.cvtColor(img, cv2.COLOR_BGR2LAB)
    lab[..., 0] = _CLAHE.apply(lab[..., 0])
    return cv2.cvtColor(lab, cv2.COLOR_LAB2BGR)


def merge_duplicates(cands: list[tuple[HandDetection, float]], radius: float) -> list[HandDetection]:
    """Keep one detection per hand among candidates from overlapping views.

    Args:
        cands: (detection, centrality) pairs; centrality is the keypoints' mean distance from
            their view's centre in units of the view size (smaller is better).
        radius: duplicate threshold, fraction of the larger box diagonal.

    Returns:
        The kept detections, best first.
    """
    order = sorted(range(len(cands)), key=lambda i: (cands[i][1], -cands[i][0].score))
    kept: list[HandDetection] = []
    for i in order:
        d = cands[i][0]
        dup = False
        for k in kept:
            dist = np.linalg.norm(d.keypoints[:, :2] - k.keypoints[:, :2], axis=1).mean()
            if dist < radius * max(d.diagonal, k.diagonal, 1.0):
                dup = True
                break
        if not dup:
            kept.append(d)
    return kept


class MediaPipeDetector:
    """MediaPipe Hands over virtual perspective views of the MID fisheye image.

    Args:
        model: the MID camera.
        params: settings.
    """

    name = "mediapipe"
    needs_images = True

    def __init__(self, model: KannalaBrandt, params: MediaPipeParams = MediaPipeParams()) -> None:
        self.model = model
        self.params = params
        self.views: list[PerspectiveView] = lower_field_views(params.layout)
        for v in self.views:
            v.maps(model)
        self._solutions = [_solution(params, params.static_image_mode, params.max_hands_per_view)
                           for _ in self.views]

    def close(self) -> None:
        for s in self._solutions:
            s.close()
        self._solutions = []

    def __enter__(self) -> "MediaPipeDetector":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def detect(self, image: NDArray[np.uint8] | None, timestamp_ns: int = 0, index: int = 0) -> list[HandDetection]:
        """Hands in one MID image.

        Args:
            image: (H, W, 3) BGR or (H, W) gray MID image of the model's size.
            timestamp_ns, index: the frame (unused; frames must come in order in tracking mode).

        Returns:
            Detections in MID fisheye pixels.
        """
        if image is None:
            raise ValueError("the mediapipe backend needs the MID image")
        m = self.model
        cands: list[tuple[HandDetection, float]] = []
        for view, sol in zip(self.views, self._solutions):
            img = view.render(image, m)
            if self.params.clahe:
                img = equalize(img)
            for h in run_solution(sol, img):
                uv, ok = view.to_fisheye(h.uv, m)
                inside_view = np.all((h.uv >= -0.5) & (h.uv < view.size - 0.5), axis=1)
                ok = ok & m.in_image(uv)
                if ok.sum() < 11:
                    continue
                conf = np.where(ok & inside_view, h.score, np.where(ok, 0.5 * h.score, 0.0))
                kp = np.concatenate([uv, conf[:, None]], 1)
                box = keypoint_box(uv, ok, m.width, m.height, self.params.box_margin)
                centrality = float(np.linalg.norm(h.uv - view.center, axis=1).mean() / view.size)
                cands.append((HandDetection(box, h.score, h.handedness, kp), centrality))
        return merge_duplicates(cands, self.params.duplicate_radius)


class PerspectiveLandmarker:
    """MediaPipe on one ordinary image (photographs; also the crops of the ONNX backend)."""

    def __init__(self, params: MediaPipeParams = MediaPipeParams(), max_hands: int = 4) -> None:
        self._solution = _solution(params, True, max_hands)

    def __call__(self, image_bgr: NDArray[np.uint8]) -> list[ViewHand]:
        return run_solution(self._solution, image_bgr)

    def close(self) -> None:
        self._solution.close()

    def __enter__(self) -> "PerspectiveLandmarker":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


__all__ = ["MediaPipeDetector", "MediaPipeParams", "PerspectiveLandmarker", "ViewHand", "equalize",
           "merge_duplicates", "run_solution"]
