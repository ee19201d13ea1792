"""Local features of keyframe images: SIFT inside the lens' well-conditioned field.

COLMAP's camera models project through (x/z, y/z), so points at or beyond 90° from the
optical axis cannot enter its reconstruction; features are kept below ``max_angle_deg``.
The mask also drops the black border outside the image circle.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import NDArray

from megovista_core.camera.kannala_brandt import KannalaBrandt
from megovista_core.params import Params


@dataclass(frozen=True, kw_only=True)
class FeatureParams(Params):
    """SIFT settings.

    Attributes:
        max_features: per image. max_angle_deg: field kept. contrast_threshold: SIFT's.
    """

    max_features: int = 1500
    max_angle_deg: float = 84.0
    contrast_threshold: float = 0.02


@dataclass
class ImageFeatures:
    """Keypoints (N, 2) pixels (our convention: pixel centres at integers), their unit rays
    (N, 3) in the camera frame, and L2-normalised descriptors (N, 128) float32."""

    uv: NDArray
    rays: NDArray
    desc: NDArray


def field_mask(model: KannalaBrandt, max_angle_deg: float) -> NDArray:
    """uint8 (H, W) mask: 255 where the pixel's ray is within ``max_angle_deg`` of the axis."""
    rays, valid = model.pixel_grid_rays()
    ok = valid & (rays[..., 2] > np.cos(np.radians(max_angle_deg)))
    return (ok * 255).astype(np.uint8)


class SiftExtractor:
    """OpenCV SIFT with root-SIFT descriptors (L2-normalised), one per thread."""

    def __init__(self, params: FeatureParams) -> None:
        self.params = params
        # enable_precise_upscale: OpenCV's default upscaling of the first octave maps pixel x to
        # 2x + 0.5, so every keypoint comes out 0.25 px right and down of the blob (measured on a
        # Gaussian blob: +0.255, +0.242 px; precise: +0.002, +0.001). A constant image offset is a
        # principal-point error in every camera; on a toed-out fisheye rig it shortened
        # two-view stereo depths by 1.2 % and the head's map by 0.1–0.3 % (issue 18).
        self._sift = cv2.SIFT_create(nfeatures=params.max_features,
                                     contrastThreshold=params.contrast_threshold,
                                     enable_precise_upscale=True)

    def extract(self, gray: NDArray, mask: NDArray, model: KannalaBrandt) -> ImageFeatures:
        kps, desc = self._sift.detectAndCompute(gray, mask)
        if desc is None or len(kps) == 0:
            return ImageFeatures(np.zeros((0, 2)), np.zeros((0, 3)), np.zeros((0, 128), np.float32))
        uv = np.array([k.pt for k in kps], dtype=np.float64)
        # Root-SIFT: L1-normalise, sqrt (Hellinger), which makes L2 matching work better.
        d = desc / np.maximum(desc.sum(1, keepdims=True), 1e-9)
        d = np.sqrt(d).astype(np.float32)
        rays, valid = model.unproject(uv)
        keep = valid & (rays[:, 2] > np.cos(np.radians(self.params.max_angle_deg)))
        return ImageFeatures(uv[keep], rays[keep], d[keep])
