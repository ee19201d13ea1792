"""A distortion-free pinhole camera with the interface of :class:`~megovista_core.camera.kannala_brandt.KannalaBrandt`.

For plain video (``megovista detect clip.mp4``): one camera, no calibration, image pixels.
Code written against the KB model's ``project`` / ``unproject`` / ``in_image`` (the hand
detector's views and crops, the ownership cues) runs on it unchanged.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Mapping

import numpy as np
from numpy.typing import NDArray

from megovista_core.camera.kannala_brandt import image_mask, pixel_grid
from megovista_core.errors import InputError

Array = NDArray[np.float64]
MODEL_NAME = "PINHOLE"


@dataclass(frozen=True)
class Pinhole:
    """A pinhole camera (pixel centres at integers).

    Attributes:
        width, height: image size, pixels.
        fx, fy, cx, cy: intrinsics, pixels.
    """

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float

    def __post_init__(self) -> None:
        object.__setattr__(self, "width", int(self.width))
        object.__setattr__(self, "height", int(self.height))
        for name in ("fx", "fy", "cx", "cy"):
            object.__setattr__(self, name, float(getattr(self, name)))
        if self.width <= 0 or self.height <= 0 or self.fx <= 0 or self.fy <= 0:
            raise InputError(f"a pinhole camera needs a positive size and focal length, got {self}")

    @classmethod
    def from_fov(cls, width: int, height: int, fov_deg: float) -> "Pinhole":
        """A centred camera whose horizontal field of view is ``fov_deg`` (square pixels)."""
        if not 1.0 <= fov_deg < 179.0:
            raise InputError(f"a pinhole field of view must lie in [1, 179) degrees, got {fov_deg}",
                             field="fov_deg")
        f = 0.5 * width / np.tan(np.radians(0.5 * fov_deg))
        return cls(width, height, f, f, 0.5 * (width - 1), 0.5 * (height - 1))

    def project(self, points: Array) -> tuple[Array, Array]:
        """(..., 3) camera-frame points -> ((..., 2) pixels, (...) mask of points in front)."""
        p = np.asarray(points, dtype=np.float64)
        z = p[..., 2]
        front = z > 1e-12
        zs = np.where(front, z, 1.0)
        uv = np.stack([self.fx * p[..., 0] / zs + self.cx, self.fy * p[..., 1] / zs + self.cy], -1)
        return uv, front

    def unproject(self, uv: Array) -> tuple[Array, Array]:
        """(..., 2) pixels -> ((..., 3) unit rays, (...) all-true mask)."""
        uv = np.asarray(uv, dtype=np.float64)
        r = np.stack([(uv[..., 0] - self.cx) / self.fx, (uv[..., 1] - self.cy) / self.fy,
                      np.ones(uv.shape[:-1])], -1)
        return r / np.linalg.norm(r, axis=-1, keepdims=True), np.ones(uv.shape[:-1], dtype=bool)

    def in_image(self, uv: Array, margin: float = 0.0) -> Array:
        """Mask of pixels inside ``[margin, W - margin) × [margin, H - margin)`` (image spans [-0.5, W - 0.5))."""
        return image_mask(uv, self.width, self.height, margin)

    def pixel_grid_rays(self) -> tuple[Array, Array]:
        """Rays of every pixel centre: (H, W, 3) and (H, W)."""
        return self.unproject(pixel_grid(self.width, self.height))

    def to_dict(self) -> dict[str, Any]:
        return {"model": MODEL_NAME, "width": self.width, "height": self.height,
                "fx": self.fx, "fy": self.fy, "cx": self.cx, "cy": self.cy}

    @staticmethod
    def from_dict(d: Mapping[str, Any]) -> "Pinhole":
        return Pinhole(int(d["width"]), int(d["height"]), float(d["fx"]), float(d["fy"]),
                       float(d["cx"]), float(d["cy"]))


__all__ = ["Pinhole"]
