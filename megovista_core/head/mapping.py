"""Rig-constrained incremental mapping of the keyframes with pycolmap.

One generalised camera: images sharing a keyframe form one rig frame with a single pose;
all cameras under OPENCV_FISHEYE (= our Kannala–Brandt); intrinsics and ``cam_from_rig``
frozen, so bundle adjustment cannot trade the calibration for reprojection error. The
initial pair threshold is lowered for rotation-dominated motion (pycolmap's 16° default
finds nothing when the head pivots), and global bundle adjustment is rationed.
"""

from __future__ import annotations

import contextlib
import os
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator

import numpy as np
import pycolmap
from numpy.typing import NDArray

from megovista_core.errors import QualityError
from megovista_core.params import Params, bad


@dataclass(frozen=True, kw_only=True)
class MappingParams(Params):
    """Attributes:
        init_min_tri_angle: degrees. ba_global_frames_ratio, ba_global_points_ratio,
        ba_global_max_refinements, ba_global_max_num_iterations: global BA rationing.
        ba_local_num_images: local BA window. threads: worker threads (-1: all cores).
        max_runtime_s: abort budget (0: none).
        ba_function_tolerance: the local and global adjustments stop once an iteration lowers
            the cost by less than this fraction (COLMAP's 0 runs every iteration).
    """

    init_min_tri_angle: float = 1.5
    ba_global_frames_ratio: float = 1.8
    ba_global_points_ratio: float = 1.8
    ba_global_max_refinements: int = 1
    ba_global_max_num_iterations: int = 20
    ba_local_num_images: int = 6
    abs_pose_max_error: float = 4.0
    filter_max_reproj_error: float = 3.0
    threads: int = -1
    max_runtime_s: int = 0
    ba_function_tolerance: float = 1e-6

    def validate(self) -> None:
        if not 0 <= self.ba_function_tolerance < 1:
            raise bad("ba_function_tolerance", f"must lie in [0, 1), got {self.ba_function_tolerance}")


def pipeline_options(params: MappingParams) -> pycolmap.IncrementalPipelineOptions:
    o = pycolmap.IncrementalPipelineOptions()
    o.ba_refine_focal_length = False
    o.ba_refine_principal_point = False
    o.ba_refine_extra_params = False
    o.ba_refine_sensor_from_rig = False
    o.extract_colors = False
    o.multiple_models = True
    o.min_model_size = 3
    o.num_threads = params.threads
    o.ba_global_frames_ratio = params.ba_global_frames_ratio
    o.ba_global_points_ratio = params.ba_global_points_ratio
    o.ba_global_max_refinements = params.ba_global_max_refinements
    o.ba_global_max_num_iterations = params.ba_global_max_num_iterations
    o.ba_local_function_tolerance = params.ba_function_tolerance
    o.ba_global_function_tolerance = params.ba_function_tolerance
    o.random_seed = 0
    if params.max_runtime_s:
        o.max_runtime_seconds = int(params.max_runtime_s)
    m = o.mapper
    m.init_min_tri_angle = params.init_min_tri_angle
    m.ba_local_num_images = params.ba_local_num_images
    m.abs_pose_max_error = params.abs_pose_max_error
    m.filter_max_reproj_error = params.filter_max_reproj_error
    m.num_threads = params.threads
    m.random_seed = 0
    o.mapper = m
    return o


@contextlib.contextmanager
def native_log(path: Path) -> Iterator[None]:
    """Send what native code (COLMAP, Ceres) writes to stderr into ``path`` for the block.

    COLMAP logs every step at INFO level through its own logger, which Python cannot quiet;
    the log is kept beside the stage's artifacts instead of flooding the terminal.
    """
    sys.stderr.flush()
    saved = os.dup(2)
    with open(path, "ab") as f:
        os.dup2(f.fileno(), 2)
        try:
            yield
        finally:
            os.dup2(saved, 2)
            os.close(saved)


def run_mapping(database: Path, workdir: Path, params: MappingParams,
                input_path: Path | None = None) -> pycolmap.Reconstruction:
    """Map the keyframes; returns the model with the most registered frames.

    Raises:
        QualityError: no model could be built.
    """
    out = workdir / "sparse"
    out.mkdir(parents=True, exist_ok=True)
    images = workdir / "images"
    images.mkdir(exist_ok=True)
    with native_log(workdir / "colmap.log"):
        models = pycolmap.incremental_mapping(str(database), str(images), str(out), pipeline_options(params),
                                              input_path=str(input_path) if input_path else "")
    if not models:
        raise QualityError("rig mapping built no model (too few verified matches between keyframes)")
    return max(models.values(), key=lambda r: r.num_reg_frames())


@dataclass
class MapResult:
    """The frozen map in arrays.

    Attributes:
        frame_pose: keyframe position -> (R, t) of ``rig_from_world``.
        points: (P, 3) world points. point_ids: (P,) COLMAP ids.
        observations: (keyframe position, camera) -> (point2D indices (n,), point rows (n,)).
    """

    frame_pose: dict[int, tuple[NDArray, NDArray]]
    points: NDArray
    point_ids: NDArray
    observations: dict[tuple[int, str], tuple[NDArray, NDArray]]


def extract_map(rec: pycolmap.Reconstruction, image_keys: dict[int, tuple[int, str]]) -> MapResult:
    """Arrays of the reconstruction.

    Args:
        rec: the reconstruction.
        image_keys: COLMAP image id -> (keyframe position, camera).
    """
    ids = np.array(sorted(rec.points3D.keys()), dtype=np.int64)
    row = {int(p): i for i, p in enumerate(ids)}
    pts = np.array([rec.points3D[int(p)].xyz for p in ids]).reshape(-1, 3)
    poses: dict[int, tuple[NDArray, NDArray]] = {}
    obs: dict[tuple[int, str], tuple[NDArray, NDArray]] = {}
    for iid, image in rec.images.items():
        if not image.has_pose:
            continue
        key = image_keys[iid]
        if image.camera.camera_id is not None and key[1] == "mid":
            T = image.frame.rig_from_world
            poses[key[0]] = (T.rotation.matrix(), np.asarray(T.translation))
        idx, rows = [], []
        for j, p2 in enumerate(image.points2D):
            if p2.has_point3D():
                idx.append(j)
                rows.append(row[int(p2.point3D_id)])
        obs[key] = (np.asarray(idx, np.int64), np.asarray(rows, np.int64))
    # Frames whose MID image is missing from the model still have a frame pose.
    for iid, image in rec.images.items():
        if image.has_pose:
            key = image_keys[iid]
            if key[0] not in poses:
                T = image.frame.rig_from_world
                poses[key[0]] = (T.rotation.matrix(), np.asarray(T.translation))
    return MapResult(poses, pts, ids, obs)
