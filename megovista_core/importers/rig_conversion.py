"""A foreign rig (any camera models) turned into the contract's all-KB4 rig calibration.

Per camera, by source model:
* Kannala–Brandt (Kalibr/ASL ``equidistant``, TUM-VI): kept as is, images untouched;
* pinhole, with or without radial–tangential distortion (EuRoC, KITTI): resampled into an
  exact equidistant KB4 image that keeps the field of view (:func:`equidistant_target`);
* a fisheye such as Aria's FISHEYE624: refit to KB4; images are resampled to the refit
  model when its error anywhere in the valid region exceeds ``refit_tolerance_px``, else kept
  with the refit model as their (approximate, reported) calibration.

Resampling keeps each camera's optical centre and axes, so ``cam_from_rig`` carries over.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from megovista_core.camera.kannala_brandt import KannalaBrandt
from megovista_core.camera.rig import CAMERA_NAMES, CameraCalibration, RigCalibration
from megovista_core.errors import InputError
from megovista_core.geometry.se3 import Rigid3
from megovista_core.importers.resample import (PixelRegion, RefitReport, Resampler,
                                               equidistant_target, refit_kb4)
from megovista_core.importers.source_cameras import Fisheye624, PinholeRadtan

SourceModel = KannalaBrandt | PinholeRadtan | Fisheye624


@dataclass(frozen=True)
class SourceCamera:
    """One camera of a foreign rig.

    Attributes:
        name: our name (``mid``, ``left``, ``right``).
        label: the source's name (``cam0``, ``image_1``, ``slam-front-left``).
        model: its camera model.
        cam_from_rig: extrinsics, rig = the ``mid`` camera.
        region: source pixels that hold image data (None: the whole image).
    """

    name: str
    label: str
    model: Any
    cam_from_rig: Rigid3
    region: PixelRegion | None = None


@dataclass(frozen=True)
class SourceRig:
    """A foreign rig as read, before conversion.

    Attributes:
        cameras: name -> camera; ``mid`` is the rig frame.
        imu_from_rig: the IMU's pose (None: no IMU).
        time_offset_ns: added to IMU timestamps gives the camera clock.
        extra: further calibration facts kept in the calibration's ``extra``.
    """

    cameras: dict[str, SourceCamera]
    imu_from_rig: Rigid3 | None = None
    time_offset_ns: int = 0
    extra: dict[str, Any] = field(default_factory=dict)


@dataclass(frozen=True)
class ConversionPolicy:
    """How cameras become KB4.

    Attributes:
        refit_tolerance_px: a refit fisheye is resampled when its largest error over the
            valid region exceeds this, pixels.
        sizes: target image size per camera name, ``(width, height)`` (default: the source's).
        interpolation: ``linear``, ``cubic`` or ``lanczos``.
    """

    refit_tolerance_px: float = 0.1
    sizes: dict[str, tuple[int, int]] = field(default_factory=dict)
    interpolation: str = "lanczos"


@dataclass(frozen=True)
class CameraConversion:
    """What became of one camera.

    Attributes:
        name, label: ours and the source's.
        source: the source model.
        target: the KB4 model written into the calibration.
        method: ``kept`` (already KB4), ``resized`` (KB4 resampled to another size),
            ``equidistant`` (resampled from a pinhole), ``refit`` (refit KB4, image kept) or
            ``refit+resampled``.
        resampler: the resampling maps (None when images are kept).
        refit: the refit's error report (None unless refit).
    """

    name: str
    label: str
    source: Any
    target: KannalaBrandt
    method: str
    resampler: Resampler | None = None
    refit: RefitReport | None = None

    @property
    def resampled(self) -> bool:
        return self.resampler is not None

    def convert(self, image: NDArray[np.uint8]) -> NDArray[np.uint8]:
        """The image in the target camera (the input itself when not resampled)."""
        return self.resampler.apply(image) if self.resampler is not None else image

    def summary(self) -> dict[str, Any]:
        src = self.source
        described = src.describe() if hasattr(src, "describe") else {
            "model": "KANNALA_BRANDT4", **src.to_dict()}
        out: dict[str, Any] = {"source_label": self.label, "source_model": described,
                               "method": self.method, "resampled": self.resampled,
                               "target": self.target.to_dict()}
        if self.resampler is not None:
            out["coverage"] = self.resampler.coverage
        if self.refit is not None:
            out["refit_error"] = self.refit.to_dict()
        return out


def _resized(kb: KannalaBrandt, size: tuple[int, int]) -> KannalaBrandt:
    """The same lens on an image of ``size``: scaled when the aspect ratio allows it, else the
    equidistant camera that keeps the field of view."""
    w, h = int(size[0]), int(size[1])
    scaled = kb.scaled(w / kb.width)
    if (scaled.width, scaled.height) == (w, h):
        return scaled
    return equidistant_target(kb, w, h)


def convert_camera(cam: SourceCamera, policy: ConversionPolicy) -> CameraConversion:
    """Choose and build the KB4 target of one camera (see the module docstring)."""
    model = cam.model
    size = policy.sizes.get(cam.name)
    if size is not None and tuple(size) == (model.width, model.height):
        size = None
    if isinstance(model, KannalaBrandt):
        if size is None:
            return CameraConversion(cam.name, cam.label, model, model, "kept")
        target = _resized(model, size)
        rs = Resampler.build(model, target, cam.region, policy.interpolation)
        return CameraConversion(cam.name, cam.label, model, target, "resized", rs)
    if isinstance(model, PinholeRadtan):
        w, h = size or (model.width, model.height)
        target = equidistant_target(model, w, h)
        rs = Resampler.build(model, target, cam.region, policy.interpolation)
        return CameraConversion(cam.name, cam.label, model, target, "equidistant", rs)
    if isinstance(model, Fisheye624):
        try:
            kb, rep = refit_kb4(model, cam.region)
        except ValueError as e:
            raise InputError(f"camera {cam.label} cannot be refit to KB4: {e}",
                             topic=cam.label, field="calibration",
                             rule="the camera's valid region must hold enough pixels") from None
        if size is not None:
            kb = _resized(kb, size)
        if rep.max_px > policy.refit_tolerance_px or size is not None:
            rs = Resampler.build(model, kb, cam.region, policy.interpolation)
            return CameraConversion(cam.name, cam.label, model, kb, "refit+resampled", rs, rep)
        return CameraConversion(cam.name, cam.label, model, kb, "refit", None, rep)
    raise InputError(f"camera {cam.label} has an unsupported model {type(model).__name__}",
                     topic=cam.label, field="camera_model",
                     rule="pinhole, pinhole-radtan, equidistant (KB4) or FISHEYE624")


def convert_rig(rig: SourceRig, policy: ConversionPolicy | None = None
                ) -> tuple[RigCalibration, dict[str, CameraConversion]]:
    """The contract's calibration and the per-camera conversions of a foreign rig.

    Raises:
        InputError: no ``mid`` camera, no side camera, or an unsupported camera model.
    """
    policy = policy or ConversionPolicy()
    if "mid" not in rig.cameras:
        raise InputError("the imported rig has no mid camera", field="cameras",
                         rule="the rig needs a mid camera")
    if not any(n in rig.cameras for n in ("left", "right")):
        raise InputError("the imported rig has only one camera", field="cameras",
                         rule="the rig needs mid and at least one of left, right")
    conversions = {n: convert_camera(rig.cameras[n], policy) for n in CAMERA_NAMES
                   if n in rig.cameras}
    cams = {n: CameraCalibration(n, c.target, rig.cameras[n].cam_from_rig)
            for n, c in conversions.items()}
    cams["mid"] = CameraCalibration("mid", conversions["mid"].target, Rigid3.identity())
    calib = RigCalibration(cams, rig.imu_from_rig, int(rig.time_offset_ns), "mid", dict(rig.extra))
    return calib, conversions
