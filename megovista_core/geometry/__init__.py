"""Pure geometry: rotations, rigid and similarity transforms, hand-eye calibration."""

from megovista_core.geometry.se3 import Rigid3
from megovista_core.geometry.so3 import (
    angle_between,
    chordal_mean,
    hat,
    matrix_to_quat_wxyz,
    quat_wxyz_to_matrix,
    so3_exp,
    so3_log,
    slerp,
)
from megovista_core.geometry.triangulation import (
    parallax_angle,
    refine_point_lm,
    triangulate,
    triangulate_dlt,
)
from megovista_core.geometry.umeyama import Sim3, umeyama

__all__ = [
    "Rigid3", "Sim3", "angle_between", "chordal_mean", "hat", "matrix_to_quat_wxyz",
    "parallax_angle", "quat_wxyz_to_matrix", "refine_point_lm", "so3_exp", "so3_log", "slerp",
    "triangulate", "triangulate_dlt", "umeyama",
]
