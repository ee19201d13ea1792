"""Wide-baseline common-rotation rectification of MID×LEFT and MID×RIGHT (TriVP, paper III-B).

For a pair (MID, side) the rectified frame shares one rotation for both cameras:

    e1 = the baseline, from MID's centre to the side camera's (absorbs any three-axis
         mounting offset: the side camera's centre lies on e1 exactly);
    e3 = the bisector of the two optical axes, made orthogonal to e1 (the common field of
         view is centred in the rectified images);
    e2 = e3 × e1.

Each camera is replaced by a virtual pinhole (perspective) plane with that rotation, at its
own centre, with one focal length and principal point: epipolar lines are image rows, and a
point at depth ``Z`` (along e3) has disparity ``d = x_mid − x_side = f·B / Z`` (MID is the
matcher's left/reference image, the side camera is at ``+B·e1``). The MID×LEFT images are
therefore rotated ~180° (e1 points to the wearer's left); nothing downstream cares.

The remap tables (rectified pixel -> fisheye pixel) are computed once per calibration from
the Kannala–Brandt model and cached in-process, keyed by the calibration's JSON and the
parameters. Pixel centres are at integer coordinates, as in :mod:`cv2` and the KB model.
"""

from __future__ import annotations

import hashlib
import json
import math
from collections import OrderedDict
from dataclasses import asdict, dataclass
from functools import cached_property

import cv2
import numpy as np
from numpy.typing import NDArray

from megovista_core.camera.kannala_brandt import KannalaBrandt
from megovista_core.camera.rig import RigCalibration
from megovista_core.errors import InputError
from megovista_core.params import Params

Array = NDArray[np.float64]

REFERENCE = "mid"


@dataclass(frozen=True, kw_only=True)
class RectifyParams(Params):
    """How the virtual pinhole planes are sized.

    Attributes:
        focal_scale: rectified focal length / MID's fisheye focal length (``fx``, pixels per
            radian at the axis). 1 keeps MID's resolution at the centre of the view.
        half_fov_x_deg: half field of view of the rectified view along e1, degrees (< 90).
        half_fov_y_deg: half field of view along e2, degrees (< 90).
        max_theta_deg: the lenses' usable half field of view (the image circle), degrees:
            rays further from a fisheye's axis are outside its view.
    """

    focal_scale: float = 1.0
    half_fov_x_deg: float = 70.0
    half_fov_y_deg: float = 70.0
    max_theta_deg: float = 95.0

    def validate(self) -> None:
        if not 0.05 <= self.focal_scale <= 8.0:
            raise InputError("focal_scale must be in [0.05, 8]", field="focal_scale")
        for name in ("half_fov_x_deg", "half_fov_y_deg"):
            if not 1.0 <= getattr(self, name) <= 85.0:
                raise InputError(f"{name} must be in [1, 85] degrees", field=name)
        if not 10.0 <= self.max_theta_deg <= 180.0:
            raise InputError("max_theta_deg must be in [10, 180] degrees", field="max_theta_deg")


@dataclass(frozen=True)
class PinholeView:
    """A virtual pinhole camera (no distortion), square pixels.

    Attributes:
        width, height: image size, pixels.
        f: focal length, pixels.
        cx, cy: principal point, pixels (pixel centres at integers).
    """

    width: int
    height: int
    f: float
    cx: float
    cy: float

    def project(self, dirs: Array) -> tuple[Array, Array]:
        """Project directions (or points) in the view's frame.

        Args:
            dirs: (..., 3) directions or points, rectified frame.

        Returns:
            (xy, valid): (..., 2) pixels and (...) mask of z > 0.
        """
        d = np.asarray(dirs, dtype=np.float64)
        z = d[..., 2]
        front = z > 1e-12
        zs = np.where(front, z, 1.0)
        xy = np.stack([self.f * d[..., 0] / zs + self.cx, self.f * d[..., 1] / zs + self.cy], -1)
        return xy, front

    def rays(self, xy: Array) -> Array:
        """Unit rays of pixels.

        Args:
            xy: (..., 2) pixels.

        Returns:
            (..., 3) unit directions in the view's frame.
        """
        xy = np.asarray(xy, dtype=np.float64)
        d = np.stack([(xy[..., 0] - self.cx) / self.f, (xy[..., 1] - self.cy) / self.f,
                      np.ones(xy.shape[:-1])], -1)
        return d / np.linalg.norm(d, axis=-1, keepdims=True)

    def grid(self) -> Array:
        """(H, W, 2) pixel centres ``(x, y)``."""
        x, y = np.meshgrid(np.arange(self.width, dtype=np.float64),
                           np.arange(self.height, dtype=np.float64))
        return np.stack([x, y], -1)


def _rounded(obj: object) -> object:
    if isinstance(obj, float):
        return float(f"{obj:.10g}")
    if isinstance(obj, dict):
        return {k: _rounded(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_rounded(v) for v in obj]
    return obj


def calibration_key(calib: RigCalibration) -> str:
    """A content hash of a calibration: its JSON, numbers to 10 significant digits (so a
    calibration read back from its own JSON has the same key), hex."""
    text = json.dumps(_rounded(calib.to_dict()), sort_keys=True)
    return hashlib.sha256(text.encode()).hexdigest()[:20]


def rectifying_rotation(baseline: Array, axis_ref: Array, axis_partner: Array) -> Array:
    """The common rotation ``rect_from_rig`` of a pair.

    Args:
        baseline: (3,) partner centre minus reference centre, rig frame, metres.
        axis_ref: (3,) reference optical axis, rig frame.
        axis_partner: (3,) partner optical axis, rig frame.

    Returns:
        (3, 3) rotation whose rows are e1 (baseline), e2 = e3 × e1, e3 (bisector ⟂ e1).

    Raises:
        InputError: when the baseline is zero or parallel to the bisector.
    """
    b = np.asarray(baseline, dtype=np.float64)
    nb = np.linalg.norm(b)
    if nb < 1e-6:
        raise InputError("stereo pair has no baseline (camera centres coincide)",
                         field="cam_from_rig", rule="stereo needs a baseline")
    e1 = b / nb
    a = axis_ref / np.linalg.norm(axis_ref) + axis_partner / np.linalg.norm(axis_partner)
    a = a - (a @ e1) * e1
    na = np.linalg.norm(a)
    if na < 1e-6:
        raise InputError("stereo baseline is along the optical axes", field="cam_from_rig",
                         rule="the baseline must be across the view")
    e3 = a / na
    e2 = np.cross(e3, e1)
    return np.stack([e1, e2, e3])


def _fixed_maps(xy: NDArray[np.float32]) -> tuple[NDArray, NDArray]:
    m1, m2 = cv2.convertMaps(xy[..., 0], xy[..., 1], cv2.CV_16SC2)
    return m1, m2


@dataclass(frozen=True)
class MidGrid:
    """The MID fisheye pixel grid seen from one pair's rectified plane.

    Attributes:
        xy: (H_mid, W_mid, 2) float32 rectified coordinates of each MID pixel centre (−1
            outside).
        inside: (H_mid, W_mid) pixels whose ray lands in the plane and the pair's common view.
        ray_z: (H_mid, W_mid) float32 the unit ray's component along e3 (depth / range).
    """

    xy: NDArray[np.float32]
    inside: NDArray[np.bool_]
    ray_z: NDArray[np.float32]


_GRID_RAYS: OrderedDict[tuple, tuple[Array, NDArray[np.bool_]]] = OrderedDict()


def grid_rays(model: KannalaBrandt) -> tuple[Array, NDArray[np.bool_]]:
    """A camera's pixel-centre rays (:meth:`KannalaBrandt.pixel_grid_rays`), cached per model."""
    key = (model.width, model.height, *map(float, model.params))
    hit = _GRID_RAYS.get(key)
    if hit is None:
        hit = model.pixel_grid_rays()
        _GRID_RAYS[key] = hit
        while len(_GRID_RAYS) > 2:
            _GRID_RAYS.popitem(last=False)
    return hit


def _submap(table: NDArray[np.float32], x0: int, y0: int, x1: int, y1: int) -> NDArray[np.float32]:
    """A window of a (H, W, 2) remap table; outside the table reads −1 (black)."""
    H, W = table.shape[:2]
    out = np.full((y1 - y0, x1 - x0, 2), -1.0, np.float32)
    xa, xb, ya, yb = max(x0, 0), min(x1, W), max(y0, 0), min(y1, H)
    if xa < xb and ya < yb:
        out[ya - y0:yb - y0, xa - x0:xb - x0] = table[ya:yb, xa:xb]
    return out


class RectifiedPair:
    """The rectification of one (MID, side) pair.

    Attributes:
        partner: ``left`` or ``right``.
        rect_from_rig: (3, 3) the shared rotation (rect frame origin at MID's centre).
        baseline_m: B, metres; the partner's centre is ``B·e1`` in the rect frame.
        view: the virtual pinhole (same for both cameras).
        map_ref, map_partner: (H, W, 2) float32 fisheye pixel of every rectified pixel
            (−1 where the ray is outside that fisheye's view).
        valid_ref, valid_partner: (H, W) rays inside each fisheye's view.
    """

    def __init__(self, calib: RigCalibration, partner: str, params: RectifyParams) -> None:
        if partner not in calib.cameras or partner == REFERENCE:
            raise InputError(f"rig has no {partner} camera for stereo", field=f"cameras.{partner}",
                             rule="a stereo pair needs mid and a side camera")
        self.partner = partner
        self.params = params
        ref = calib[REFERENCE]
        side = calib[partner]
        self.ref_model: KannalaBrandt = ref.model
        self.partner_model: KannalaBrandt = side.model
        rig_from_side = side.rig_from_cam
        b = rig_from_side.t - ref.rig_from_cam.t
        self.rect_from_rig = rectifying_rotation(b, ref.rig_from_cam.R[:, 2], rig_from_side.R[:, 2])
        self.baseline_m = float(np.linalg.norm(b))
        # Rotations taking rect-frame directions into each camera.
        self.ref_from_rect = ref.cam_from_rig.R @ self.rect_from_rig.T
        self.partner_from_rect = side.cam_from_rig.R @ self.rect_from_rig.T
        f = params.focal_scale * ref.model.fx
        hx = math.tan(math.radians(params.half_fov_x_deg))
        hy = math.tan(math.radians(params.half_fov_y_deg))
        W = 2 * int(math.ceil(f * hx)) + 1
        H = 2 * int(math.ceil(f * hy)) + 1
        self.view = PinholeView(W, H, f, (W - 1) / 2, (H - 1) / 2)
        rays = self.view.rays(self.view.grid())
        self.max_theta = min(math.radians(params.max_theta_deg), ref.model.theta_max,
                             side.model.theta_max)
        self.map_ref, self.valid_ref = self._map(rays, self.ref_from_rect, self.ref_model)
        self.map_partner, self.valid_partner = self._map(rays, self.partner_from_rect,
                                                         self.partner_model)
        self._fixed_ref = _fixed_maps(self.map_ref)
        self._fixed_partner = _fixed_maps(self.map_partner)

    def _map(self, rays: Array, cam_from_rect: Array, model: KannalaBrandt
             ) -> tuple[NDArray[np.float32], NDArray[np.bool_]]:
        d = rays @ cam_from_rect.T
        uv, ok = model.project(d)
        theta = np.arccos(np.clip(d[..., 2], -1.0, 1.0))
        ok &= (theta <= self.max_theta) & model.in_image(uv)
        uv = np.where(ok[..., None], uv, -1.0).astype(np.float32)
        return uv, ok

    # ------------------------------------------------------------------ facts
    @cached_property
    def common_mask(self) -> NDArray[np.bool_]:
        """(H, W) rectified pixels whose ray both fisheyes see (at infinity)."""
        return self.valid_ref & self.valid_partner

    @property
    def fb(self) -> float:
        """``f·B``: disparity (px) × depth (m)."""
        return self.view.f * self.baseline_m

    # ------------------------------------------------------------------ mapping
    def rect_from_ref_pixels(self, uv: Array) -> tuple[Array, Array]:
        """Rectified pixels of MID fisheye pixels (the same rays).

        Args:
            uv: (..., 2) MID fisheye pixels.

        Returns:
            (xy, valid): (..., 2) rectified pixels and (...) mask (ray in front of the plane,
            inside the MID lens' view).
        """
        rays, ok = self.ref_model.unproject(uv)
        return self._to_rect(rays, ok, self.ref_from_rect)

    def rect_from_partner_pixels(self, uv: Array) -> tuple[Array, Array]:
        """Rectified pixels of side-camera fisheye pixels (the same rays)."""
        rays, ok = self.partner_model.unproject(uv)
        return self._to_rect(rays, ok, self.partner_from_rect)

    def _to_rect(self, rays: Array, ok: Array, cam_from_rect: Array) -> tuple[Array, Array]:
        ok = ok & (np.arccos(np.clip(rays[..., 2], -1, 1)) <= self.max_theta)
        xy, front = self.view.project(rays @ cam_from_rect)  # rect_from_cam = cam_from_rect^T
        return xy, ok & front

    @cached_property
    def mid_grid(self) -> "MidGrid":
        """Where every MID fisheye pixel centre lands on the rectified plane (cached)."""
        rays, ok = grid_rays(self.ref_model)
        xy, ok = self._to_rect(rays, ok, self.ref_from_rect)
        W, H = self.view.width, self.view.height
        inside = ok & (xy[..., 0] >= 0) & (xy[..., 0] <= W - 1) & (xy[..., 1] >= 0) & (xy[..., 1] <= H - 1)
        xi = np.clip(np.round(xy[..., 0]).astype(int), 0, W - 1)
        yi = np.clip(np.round(xy[..., 1]).astype(int), 0, H - 1)
        inside &= self.common_mask[yi, xi]
        ray_z = (rays @ self.ref_from_rect)[..., 2]
        return MidGrid(np.where(inside[..., None], xy, -1.0).astype(np.float32), inside,
                       np.where(inside, ray_z, 0.0).astype(np.float32))

    # ------------------------------------------------------------------ images
    def rectify(self, ref_image: NDArray, partner_image: NDArray) -> tuple[NDArray, NDArray]:
        """Warp both fisheye images onto the whole rectified planes.

        Args:
            ref_image: (H, W[, C]) MID image.
            partner_image: (H, W[, C]) side image.

        Returns:
            The two (H_r, W_r[, C]) rectified images, black outside a lens' view.
        """
        (a1, a2), (b1, b2) = self._fixed_ref, self._fixed_partner
        r = cv2.remap(ref_image, a1, a2, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)
        p = cv2.remap(partner_image, b1, b2, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)
        return r, p

    def rectify_window(self, image: NDArray, which: str, window: tuple[int, int, int, int]) -> NDArray:
        """Warp one fisheye image onto a window of its rectified plane (ROI mode).

        Only the window's pixels are sampled; it may extend past the plane (black there).

        Args:
            image: (H, W[, C]) the camera's fisheye image.
            which: ``ref`` (MID) or ``partner``.
            window: ``(x0, y0, x1, y1)`` rectified pixels, half-open.

        Returns:
            (y1 − y0, x1 − x0[, C]) rectified pixels.
        """
        table = self.map_ref if which == "ref" else self.map_partner
        sub = _submap(table, *window)
        return cv2.remap(image, sub, None, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)


class RigRectification:
    """Both pairs of a rig (those it has).

    Attributes:
        key: the calibration hash.
        pairs: side name -> :class:`RectifiedPair`.
    """

    def __init__(self, calib: RigCalibration, params: RectifyParams) -> None:
        partners = [n for n in ("left", "right") if n in calib.cameras]
        if REFERENCE not in calib.cameras or not partners:
            raise InputError("depth needs mid and at least one of left, right",
                             topic="calibration.json", field="cameras",
                             rule="the rig needs mid and at least one of left, right")
        self.key = calibration_key(calib)
        self.calibration = calib
        self.params = params
        self.pairs = {n: RectifiedPair(calib, n, params) for n in partners}


_CACHE: OrderedDict[tuple[str, str], RigRectification] = OrderedDict()
_CACHE_SIZE = 4


def rig_rectification(calib: RigCalibration, params: RectifyParams | None = None) -> RigRectification:
    """The rectification of a rig, computed once per (calibration, parameters) and cached.

    Args:
        calib: the rig calibration.
        params: the rectified views' sizing.

    Returns:
        The cached :class:`RigRectification`.
    """
    params = params or RectifyParams()
    key = (calibration_key(calib), json.dumps(asdict(params), sort_keys=True))
    hit = _CACHE.get(key)
    if hit is not None:
        _CACHE.move_to_end(key)
        return hit
    rect = RigRectification(calib, params)
    _CACHE[key] = rect
    while len(_CACHE) > _CACHE_SIZE:
        _CACHE.popitem(last=False)
    return rect
