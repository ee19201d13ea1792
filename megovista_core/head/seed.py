"""Calibrated-stereo metric initialisation (the paper's Motion Tracking B).

Left–right matches at a key timestamp (MID–side when the rig lacks a pair of sides) are
triangulated by DLT on the calibrated extrinsics and refined by Levenberg–Marquardt: one rig
frame registered at the true baseline, with metric points, that the incremental mapper
grows from. Scale therefore comes from calibration rather than alignment. After mapping,
the seed's points are compared with the finished map: the ratio is the seed's scale
against the map, an independent check of the gauge.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pycolmap
from numpy.typing import NDArray

from megovista_core.camera.rig import RigCalibration
from megovista_core.geometry.triangulation import triangulate
from megovista_core.head.colmap_db import DatabaseIds
from megovista_core.head.features import ImageFeatures
from megovista_core.params import Params


@dataclass(frozen=True, kw_only=True)
class SeedParams(Params):
    """Attributes:
        min_points: fewer valid seed points and the mapper initialises itself.
        max_depth_m: seed points further than this are dropped (weak depth at the baseline).
    """

    min_points: int = 40
    max_depth_m: float = 6.0


@dataclass
class Seed:
    """The seed: keyframe position, the camera pair, points in its rig frame and their
    observations ``(image id, point2D index)`` in both images."""

    keyframe: int
    cameras: tuple[str, str]
    points_rig: NDArray
    obs: list[tuple[tuple[int, int], tuple[int, int]]]


def choose_pair(cameras: list[str]) -> tuple[str, str]:
    """LEFT–RIGHT when both exist, else MID with the one side."""
    if "left" in cameras and "right" in cameras:
        return "left", "right"
    return "mid", [c for c in cameras if c != "mid"][0]


def build_seed(calib: RigCalibration, cameras: list[str], features: dict[tuple[int, str], ImageFeatures],
               matches: dict[tuple[tuple[int, str], tuple[int, str]], NDArray], ids: DatabaseIds,
               params: SeedParams) -> Seed | None:
    """Triangulate the best key timestamp's stereo matches (DLT + LM, calibrated extrinsics)."""
    ca, cb = choose_pair(cameras)
    keys = sorted({k for (a, b) in matches for k in (a[0], b[0])})
    best, best_n = None, 0
    for k in keys:
        m = matches.get(((k, ca), (k, cb)))
        if m is not None and len(m) > best_n:
            best, best_n = k, len(m)
    if best is None:
        return None
    m = matches[((best, ca), (best, cb))]
    fa, fb = features[(best, ca)], features[(best, cb)]
    rays = np.stack([fa.rays[m[:, 0]], fb.rays[m[:, 1]]], axis=1)
    Ta, Tb = calib[ca].cam_from_rig, calib[cb].cam_from_rig
    R = np.broadcast_to(np.stack([Ta.R, Tb.R]), (len(m), 2, 3, 3))
    t = np.broadcast_to(np.stack([Ta.t, Tb.t]), (len(m), 2, 3))
    X, _rms, valid = triangulate(rays, R, t)
    valid &= np.linalg.norm(X, axis=1) < params.max_depth_m
    if valid.sum() < params.min_points:
        return None
    ia, ib = ids.image_ids[(best, ca)], ids.image_ids[(best, cb)]
    obs = [((ia, int(i)), (ib, int(j))) for (i, j), v in zip(m, valid) if v]
    return Seed(best, (ca, cb), X[valid], obs)


def write_seed_reconstruction(database: Path, seed: Seed, ids: DatabaseIds, out: Path) -> None:
    """A COLMAP model with the seed frame registered at identity and its metric points."""
    rec = pycolmap.Reconstruction()
    seed_images = {ids.image_ids[(seed.keyframe, c)] for c in ids.camera_ids}
    with pycolmap.Database.open(str(database)) as db:
        for cam in db.read_all_cameras():
            rec.add_camera(cam)
        for rig in db.read_all_rigs():
            rec.add_rig(rig)
        seed_frame = None
        for frame in db.read_all_frames():
            rec.add_frame(frame)
            if any(d.id in seed_images for d in frame.data_ids):
                seed_frame = frame.frame_id
        for image in db.read_all_images():
            kps = db.read_keypoints(image.image_id)
            image.points2D = pycolmap.Point2DList([pycolmap.Point2D(xy) for xy in kps[:, :2].astype(np.float64)])
            rec.add_image(image)
    frame = rec.frame(seed_frame)
    frame.rig_from_world = pycolmap.Rigid3d()
    rec.register_frame(seed_frame)
    for X, (a, b) in zip(seed.points_rig, seed.obs):
        track = pycolmap.Track()
        track.add_element(a[0], a[1])
        track.add_element(b[0], b[1])
        rec.add_point3D(X, track)
    out.mkdir(parents=True, exist_ok=True)
    rec.write(str(out))


def seed_scale(rec: pycolmap.Reconstruction, seed: Seed, ids: DatabaseIds) -> tuple[float, int, float]:
    """Median ratio of the finished map's depths to the seed's (in the seed frame), the
    number of seed points still in the map, and the median's standard error (relative, from
    the spread of the log-ratios: 1.2533 · 1.4826 · MAD / √n; two-view depths are noisy at low
    resolution, so a scale is only as good as this). 1 means the map kept the calibrated scale."""
    mid_id = ids.image_ids[(seed.keyframe, "mid")]
    if mid_id not in rec.images or not rec.images[mid_id].has_pose:
        return float("nan"), 0, float("nan")
    T = rec.images[mid_id].frame.rig_from_world
    Rm, tm = T.rotation.matrix(), np.asarray(T.translation)
    ratios = []
    for X, (a, _b) in zip(seed.points_rig, seed.obs):
        if a[0] not in rec.images:
            continue
        image = rec.images[a[0]]
        if not image.has_pose:
            continue
        p2 = image.points2D[a[1]]
        if not p2.has_point3D():
            continue
        Xm = Rm @ rec.points3D[p2.point3D_id].xyz + tm
        ratios.append(np.linalg.norm(Xm) / np.linalg.norm(X))
    if not ratios:
        return float("nan"), 0, float("nan")
    lr = np.log(np.asarray(ratios))
    mad = float(np.median(np.abs(lr - np.median(lr))))
    sigma = 1.2533 * 1.4826 * mad / np.sqrt(len(lr)) if len(lr) > 1 else float("inf")
    return float(np.exp(np.median(lr))), len(ratios), float(sigma)
