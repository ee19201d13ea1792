"""Cleaning and final adjustment of the keyframe map.

A head-worn camera sees the wearer's own body, hands and whatever they hold within arm's
length, and those move with respect to the room. Points closer than ``near_m`` to a camera
that observes them are therefore removed (while enough points remain), and the rest is
bundle-adjusted with a robust loss, dropping observations whose reprojection error stays
above ``max_error_px`` between rounds. Intrinsics and ``cam_from_rig`` stay frozen.
"""

from __future__ import annotations

from dataclasses import dataclass

from pathlib import Path

import numpy as np
import pycolmap

from megovista_core.head.mapping import native_log
from megovista_core.params import Params, bad


@dataclass(frozen=True, kw_only=True)
class RefineParams(Params):
    """Attributes:
        near_m: points seen closer than this are treated as the wearer's own (moving) body.
        min_keep: near-point removal is skipped if it would leave fewer than this fraction.
        max_error_px: observations above this after a round are dropped.
        rounds: filter-and-adjust rounds. max_iterations: of the first adjustment;
        later ones start near the optimum and get ``later_iterations``.
        function_tolerance: Ceres stops an adjustment once an iteration lowers the cost by
            less than this fraction (COLMAP's 0 always runs every iteration; 1e-6, Ceres'
            own default, stopped a 12 s episode's refinement after a quarter of the CPU time at
            the same reprojection error).
    """

    near_m: float = 0.8
    min_keep: float = 0.3
    max_error_px: float = 1.0
    rounds: int = 3
    max_iterations: int = 40
    later_iterations: int = 15
    function_tolerance: float = 1e-6

    def validate(self) -> None:
        if not 0 <= self.function_tolerance < 1:
            raise bad("function_tolerance", f"must lie in [0, 1), got {self.function_tolerance}")


def bundle_adjust(rec: pycolmap.Reconstruction, max_iterations: int, function_tolerance: float = 0.0) -> None:
    """Robust (soft-L1) global BA of poses and points, calibration and rig frozen, for at most
    ``max_iterations`` or until the relative cost decrease falls below ``function_tolerance``."""
    bo = pycolmap.BundleAdjustmentOptions()
    bo.refine_focal_length = False
    bo.refine_principal_point = False
    bo.refine_extra_params = False
    bo.refine_sensor_from_rig = False
    bo.print_summary = False
    c = bo.ceres
    c.loss_function_type = pycolmap.LossFunctionType.SOFT_L1
    c.loss_function_scale = 1.0
    s = c.solver_options
    s.max_num_iterations = max_iterations
    s.function_tolerance = function_tolerance
    c.solver_options = s
    bo.ceres = c
    pycolmap.bundle_adjustment(rec, bo)


def near_points(rec: pycolmap.Reconstruction, near_m: float) -> set[int]:
    """Ids of points closer than ``near_m`` to any camera observing them."""
    near: set[int] = set()
    for image in rec.images.values():
        if not image.has_pose:
            continue
        ids = [p.point3D_id for p in image.points2D if p.has_point3D()]
        if not ids:
            continue
        X = np.array([rec.points3D[i].xyz for i in ids])
        T = image.cam_from_world()
        d = np.linalg.norm(X @ T.rotation.matrix().T + np.asarray(T.translation), axis=1)
        near.update(int(i) for i, di in zip(ids, d) if di < near_m)
    return near


@dataclass
class RefineReport:
    """What refinement did: points removed as near, observations filtered, final error."""

    near_removed: int
    observations_filtered: int
    mean_reprojection_px: float
    num_points: int


def refine_map(rec: pycolmap.Reconstruction, params: RefineParams, log: Path | None = None) -> RefineReport:
    """Clean and adjust the map in place (COLMAP's log goes to ``log`` when given)."""
    if log is not None:
        with native_log(log):
            return refine_map(rec, params)
    near = near_points(rec, params.near_m)
    removed = 0
    if near and rec.num_points3D() - len(near) >= params.min_keep * rec.num_points3D():
        for pid in near:
            if rec.exists_point3D(pid):
                rec.delete_point3D(pid)
                removed += 1
    filtered = 0
    for r in range(params.rounds):
        bundle_adjust(rec, params.max_iterations if r == 0 else params.later_iterations, params.function_tolerance)
        obs = pycolmap.ObservationManager(rec)
        n = obs.filter_points3D_with_large_reprojection_error(params.max_error_px, set(rec.point3D_ids()))
        filtered += int(n)
        if n == 0:
            break
    else:
        bundle_adjust(rec, params.later_iterations, params.function_tolerance)
    return RefineReport(removed, filtered, float(rec.compute_mean_reprojection_error()), rec.num_points3D())
