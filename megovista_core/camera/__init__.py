"""Camera models and the rig calibration."""

from megovista_core.camera.kannala_brandt import KannalaBrandt
from megovista_core.camera.rig import CAMERA_NAMES, CameraCalibration, RigCalibration

__all__ = ["CAMERA_NAMES", "CameraCalibration", "KannalaBrandt", "RigCalibration"]
