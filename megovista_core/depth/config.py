"""Settings of the depth stage and the per-rig state its functions share.

:class:`DepthRig` bundles what ROI and dense depth need for one calibration — the cached
rectifications (one per focal scale), the matcher and the parameters — so that a caller
(the stage, the ownership code) builds it once and passes it to every frame.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from pathlib import Path

from megovista_core.camera.rig import RigCalibration
from megovista_core.depth.fusion import FusionParams
from megovista_core.depth.matchers import OnnxParams, SgbmParams, StereoMatcher, make_matcher
from megovista_core.depth.point import PointParams
from megovista_core.depth.rectify import RectifyParams, RigRectification, rig_rectification
from megovista_core.errors import InputError
from megovista_core.params import Params, bad


@dataclass(frozen=True, kw_only=True)
class RoiParams(Params):
    """Region-of-interest depth around hand boxes.

    Attributes:
        range_min_m, range_max_m: ranges searched (sets each window's disparity range).
        margin_px: added around each box, MID pixels.
        focal_scales: rectified focal scales tried in order (largest first); the first whose
            window samples the box at most ``max_density`` times as densely as MID does and
            has at most ``max_window_px`` pixels is used (the last one otherwise).
        max_density: rectified pixels per MID pixel of the box beyond which a coarser scale
            is taken (the fisheye's detail is already resolved; more only costs time).
        max_window_px: largest rectified window (disparity margins included).
        min_common_frac: least share of the box inside a pair's common view for that pair.
        pairs: ``all`` (every pair that sees the box, fused) or ``best`` (one pair: the one
            that sees most of the box, nearest its view's centre; about half the time).
        window: what is matched: ``point`` (a request with a point: a square around it, all
            that the point's estimate reads plus the matcher's context; without a point, the
            box) or ``box`` (the whole box, for maps of the whole hand).
        point_context: the square's half side in radii of the point's disc
            (:class:`~megovista_core.depth.point.PointParams`).
        point_half_min_px: its smallest half side, MID pixels.
    """

    range_min_m: float = 0.15
    range_max_m: float = 2.5
    margin_px: int = 4
    focal_scales: tuple[float, ...] = (1.0, 0.71, 0.5, 0.35, 0.25)
    max_density: float = 2.0
    max_window_px: int = 60000
    min_common_frac: float = 0.3
    pairs: str = "all"
    window: str = "point"
    point_context: float = 3.0
    point_half_min_px: float = 24.0

    def validate(self) -> None:
        for name, allowed in (("pairs", ("all", "best")), ("window", ("point", "box"))):
            if getattr(self, name) not in allowed:
                raise bad(name, f"{getattr(self, name)!r} is not {' or '.join(allowed)}")
        if self.point_context <= 0 or self.point_half_min_px <= 0:
            raise bad("point_context", "the point window's size must be positive")


@dataclass(frozen=True, kw_only=True)
class DenseParams(Params):
    """Dense keyframe depth.

    Attributes:
        focal_scale: rectified focal scale of the dense views.
        range_min_m: nearest range searched, metres (sets the disparity range).
    """

    focal_scale: float = 0.5
    range_min_m: float = 0.2


@dataclass(frozen=True, kw_only=True)
class DepthParams(Params):
    """Parameters of the depth stage.

    Attributes:
        matcher: ``auto`` (default: ``onnx`` when the user gave a ``stereo_onnx`` export,
            else ``sgbm``), or ``sgbm`` / ``onnx`` forced (``onnx`` needs the export).
        keyframe_interval_s: dense depth every this many seconds (first frame included).
        half_fov_deg: half field of view of the rectified views (both axes), degrees.
        max_theta_deg: the fisheye lenses' usable half field of view, degrees.
        sgbm, onnx_scale, onnx_mean, onnx_std, onnx_channel_order: matcher settings.
        roi, dense, fusion, point: the modes' settings.
    """

    matcher: str = "auto"
    keyframe_interval_s: float = 1.0
    half_fov_deg: float = 70.0
    max_theta_deg: float = 95.0
    sgbm: SgbmParams = field(default_factory=SgbmParams)
    onnx_scale: float = 1.0 / 255.0
    onnx_mean: tuple[float, float, float] = (0.485, 0.456, 0.406)
    onnx_std: tuple[float, float, float] = (0.229, 0.224, 0.225)
    onnx_channel_order: str = "rgb"
    roi: RoiParams = field(default_factory=RoiParams)
    dense: DenseParams = field(default_factory=DenseParams)
    fusion: FusionParams = field(default_factory=FusionParams)
    point: PointParams = field(default_factory=PointParams)

    def validate(self) -> None:
        if self.matcher not in ("auto", "sgbm", "onnx"):
            raise InputError(f"unknown stereo matcher {self.matcher!r}", field="matcher",
                             rule="auto, sgbm or onnx")
        if self.keyframe_interval_s <= 0:
            raise InputError("keyframe_interval_s must be positive", field="keyframe_interval_s")
        if not self.roi.focal_scales:
            raise InputError("roi.focal_scales needs at least one scale", field="roi.focal_scales")
        if self.roi.pairs not in ("all", "best"):
            raise InputError("roi.pairs must be all or best", field="roi.pairs")
        if not 0 < self.roi.range_min_m < self.roi.range_max_m:
            raise InputError("need 0 < roi.range_min_m < roi.range_max_m", field="roi")

    def rectify_params(self, focal_scale: float) -> RectifyParams:
        return RectifyParams(focal_scale=focal_scale, half_fov_x_deg=self.half_fov_deg,
                             half_fov_y_deg=self.half_fov_deg, max_theta_deg=self.max_theta_deg)


class DepthRig:
    """Everything the per-frame depth functions need for one rig.

    Attributes:
        calibration: the rig.
        params: the depth parameters.
        matcher: the stereo matcher.
        partners: the side cameras used (``left``, ``right`` present in the rig).
    """

    def __init__(self, calibration: RigCalibration, params: DepthParams | None = None,
                 onnx_path: str | Path | None = None, matcher: StereoMatcher | None = None) -> None:
        params = params or DepthParams()
        self.calibration = calibration
        self.params = params
        self.partners = [n for n in ("left", "right") if n in calibration.cameras]
        if "mid" not in calibration.cameras or not self.partners:
            raise InputError("depth needs mid and at least one of left, right",
                             topic="calibration.json", field="cameras",
                             rule="the rig needs mid and at least one of left, right")
        if matcher is None:
            kind = params.matcher
            if kind == "auto":
                kind = "onnx" if onnx_path is not None else "sgbm"
            onnx = None
            if kind == "onnx":
                if onnx_path is None:
                    raise InputError("matcher onnx needs a FoundationStereo ONNX export",
                                     field="stereo_onnx", rule="give --stereo-onnx FILE")
                onnx = OnnxParams(path=str(onnx_path), scale=params.onnx_scale, mean=params.onnx_mean,
                                  std=params.onnx_std, channel_order=params.onnx_channel_order)
            matcher = make_matcher(kind, params.sgbm, onnx_path, onnx)
        self.matcher = matcher
        self._rect: dict[float, RigRectification] = {}

    def rectification(self, focal_scale: float) -> RigRectification:
        """The rectification of the rig at one focal scale (computed once, then cached)."""
        hit = self._rect.get(focal_scale)
        if hit is None:
            hit = rig_rectification(self.calibration, self.params.rectify_params(focal_scale))
            self._rect[focal_scale] = hit
        return hit

    def with_params(self, **changes: object) -> "DepthRig":
        """The same rig and matcher with some parameters replaced."""
        return DepthRig(self.calibration, replace(self.params, **changes), matcher=self.matcher)
