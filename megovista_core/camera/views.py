"""Virtual perspective views cut from a Kannala–Brandt fisheye image.

A detector trained on ordinary photographs sees a fisheye hand bent and squeezed near the
rim. A :class:`PerspectiveView` is a pinhole camera sharing the fisheye's centre, turned by
``fish_from_view`` (yaw/pitch in the fisheye frame); its image is resampled from the fisheye
through the KB model (``cv2.remap`` of the projected view rays), and pixels found in it map
back to fisheye pixels exactly through the same rays. :func:`lower_field_views` lays out the
default set: views covering the central and lower field, where a head-worn camera sees its
wearer's hands.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np
from numpy.typing import NDArray

from megovista_core.camera.kannala_brandt import KannalaBrandt
from megovista_core.geometry.so3 import so3_exp
from megovista_core.params import Params

Array = NDArray[np.float64]


def view_rotation(yaw_deg: float, pitch_deg: float) -> Array:
    """``fish_from_view`` for a view turned by yaw (about the fisheye's y, + to the image right)
    then pitch (about the view's x, + towards the image bottom).

    Returns:
        (3, 3) rotation taking view-frame rays to fisheye-frame rays (OpenCV axes).
    """
    Ry = so3_exp(np.array([0.0, np.radians(yaw_deg), 0.0]))
    Rx = so3_exp(np.array([-np.radians(pitch_deg), 0.0, 0.0]))
    return Ry @ Rx


@dataclass
class PerspectiveView:
    """A pinhole view sharing the fisheye camera's centre.

    Attributes:
        fish_from_view: (3, 3) rotation, view rays -> fisheye rays.
        size: view width = height, pixels.
        fov_deg: full horizontal (= vertical) field of view, degrees.
        name: a label for logs.
    """

    fish_from_view: Array
    size: int
    fov_deg: float
    name: str = ""
    _maps: tuple[NDArray[np.float32], NDArray[np.float32]] | None = field(default=None, repr=False)
    _key: str | None = field(default=None, repr=False)

    @property
    def focal(self) -> float:
        """Focal length, pixels."""
        return 0.5 * self.size / np.tan(np.radians(0.5 * self.fov_deg))

    @property
    def center(self) -> float:
        """Principal point (both axes), pixels (pixel centres at integers)."""
        return 0.5 * (self.size - 1)

    def view_rays(self, uv: Array) -> Array:
        """(..., 3) unit view-frame rays of view pixels (..., 2)."""
        uv = np.asarray(uv, dtype=np.float64)
        x = (uv[..., 0] - self.center) / self.focal
        y = (uv[..., 1] - self.center) / self.focal
        r = np.stack([x, y, np.ones_like(x)], -1)
        return r / np.linalg.norm(r, axis=-1, keepdims=True)

    def to_fisheye(self, uv_view: Array, model: KannalaBrandt) -> tuple[Array, NDArray[np.bool_]]:
        """Map view pixels to fisheye pixels.

        Args:
            uv_view: (..., 2) view pixels.
            model: the fisheye camera.

        Returns:
            (uv, valid): (..., 2) fisheye pixels and the KB validity mask.
        """
        rays = self.view_rays(uv_view) @ self.fish_from_view.T
        return model.project(rays)

    def from_fisheye(self, uv_fish: Array, model: KannalaBrandt) -> tuple[Array, NDArray[np.bool_]]:
        """Map fisheye pixels into the view.

        Returns:
            (uv, valid): (..., 2) view pixels and a mask of rays in front of the view.
        """
        rays, ok = model.unproject(uv_fish)
        v = rays @ self.fish_from_view
        z = v[..., 2]
        safe = np.where(z > 1e-9, z, 1.0)
        uv = np.stack([self.focal * v[..., 0] / safe + self.center,
                       self.focal * v[..., 1] / safe + self.center], -1)
        return uv, ok & (z > 1e-9)

    def maps(self, model: KannalaBrandt) -> tuple[NDArray[np.float32], NDArray[np.float32]]:
        """``cv2.remap`` maps (size, size) float32 of the view into the fisheye (cached)."""
        key = repr(model.to_dict())
        if self._maps is None or self._key != key:
            g = np.arange(self.size, dtype=np.float64)
            uu, vv = np.meshgrid(g, g)
            uv, ok = self.to_fisheye(np.stack([uu, vv], -1), model)
            uv[~ok] = -1e4  # outside the lens: border colour
            self._maps = (uv[..., 0].astype(np.float32), uv[..., 1].astype(np.float32))
            self._key = key
        return self._maps

    def render(self, image: NDArray[np.uint8], model: KannalaBrandt) -> NDArray[np.uint8]:
        """The view's image (bilinear) from a fisheye image of ``model``'s size."""
        mx, my = self.maps(model)
        return cv2.remap(image, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0)


@dataclass(frozen=True, kw_only=True)
class ViewLayout(Params):
    """Where the virtual views look.

    Attributes:
        directions_deg: (yaw, pitch) per view in the fisheye frame, degrees (pitch + is
            towards the image bottom). The default looks at the centre, the lower left and
            right field and straight down, where the wearer's hands hold things (the
            zoomed tiles of the palm detector, at 0.6 of the field, then cover the lower centre
            too).
        fov_deg: each view's field of view, degrees.
        size: each view's width and height, pixels.
    """

    directions_deg: tuple[tuple[float, float], ...] = ((0.0, 0.0), (-48.0, 38.0), (48.0, 38.0), (0.0, 45.0))
    fov_deg: float = 100.0
    size: int = 320


def lower_field_views(layout: ViewLayout = ViewLayout()) -> list[PerspectiveView]:
    """The views of a layout (default: the centre, the lower left and right field, below)."""
    return [PerspectiveView(view_rotation(y, p), layout.size, layout.fov_deg, f"yaw{y:+.0f}_pitch{p:+.0f}")
            for y, p in layout.directions_deg]


def frame_towards(z_dir: Array, up_hint: Array) -> Array:
    """``fish_from_view`` (3, 3) of a view looking along ``z_dir`` whose image "up" (-y) is
    ``up_hint`` as seen from there (its part across the view axis).

    Args:
        z_dir: (3,) the view's axis in the fisheye frame.
        up_hint: (3,) the direction that should point up in the view.
    """
    z = np.asarray(z_dir, dtype=np.float64)
    z = z / np.linalg.norm(z)
    up_hint = np.asarray(up_hint, dtype=np.float64)
    up = up_hint - (up_hint @ z) * z
    n = np.linalg.norm(up)
    if n < 1e-9:
        up = np.array([0.0, -1.0, 0.0]) - z[1] * z
        n = np.linalg.norm(up)
    y = -up / n
    x = np.cross(y, z)
    return np.stack([x, y, z], 1)


def view_towards(ray_fish: Array, fov_deg: float, size: int) -> PerspectiveView:
    """A view centred on a fisheye-frame direction (for a crop around one hand), the fisheye's
    image "up" kept up (its x axis where the direction is nearly vertical).

    Args:
        ray_fish: (3,) direction in the fisheye frame.
        fov_deg: field of view, degrees.
        size: pixels.
    """
    z = np.asarray(ray_fish, dtype=np.float64)
    z = z / np.linalg.norm(z)
    up = np.array([0.0, -1.0, 0.0]) if abs(z[1]) < 0.9 else np.array([-1.0, 0.0, 0.0])
    return PerspectiveView(frame_towards(z, up), size, fov_deg, "towards")


__all__ = ["PerspectiveView", "ViewLayout", "frame_towards", "lower_field_views", "view_rotation", "view_towards"]
