"""Writing the rig, keyframe images, keypoints and verified matches into a COLMAP database.

Image ``(k, cam)`` is named ``{cam}/{k:06d}`` and belongs to rig frame ``k``; the rig has
MID as its reference sensor and the calibrated ``cam_from_rig`` of the others. Keypoints
are written in COLMAP's pixel convention (+0.5).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pycolmap
from numpy.typing import NDArray

from megovista_core.camera.colmap_rig import colmap_camera, to_colmap_pixels
from megovista_core.camera.rig import RigCalibration
from megovista_core.head.features import ImageFeatures


def rigid3d(R: NDArray, t: NDArray) -> pycolmap.Rigid3d:
    """A ``pycolmap.Rigid3d`` from a rotation matrix and translation."""
    return pycolmap.Rigid3d(pycolmap.Rotation3d(np.asarray(R, dtype=np.float64)),
                            np.asarray(t, dtype=np.float64))


def image_name(k: int, cam: str) -> str:
    return f"{cam}/{k:06d}"


@dataclass
class DatabaseIds:
    """COLMAP ids of what was written.

    Attributes:
        camera_ids: camera name -> camera id. rig_id: the rig.
        image_ids: (keyframe position, camera) -> image id.
    """

    camera_ids: dict[str, int]
    rig_id: int
    image_ids: dict[tuple[int, str], int]


def write_database(path: Path, calib: RigCalibration, cameras: list[str],
                   features: dict[tuple[int, str], ImageFeatures],
                   matches: dict[tuple[tuple[int, str], tuple[int, str]], NDArray],
                   n_keyframes: int) -> DatabaseIds:
    """Create the database for rig-constrained mapping.

    Args:
        path: database file (created; must not exist).
        calib: the rig calibration.
        cameras: the cameras used (``mid`` first).
        features: per image its features.
        matches: per image pair its verified matches (indices into the features).
        n_keyframes: number of rig frames.
    """
    with pycolmap.Database.open(str(path)) as db:
        cam_ids: dict[str, int] = {}
        for name in cameras:
            cam = colmap_camera(calib[name].model)
            cam.has_prior_focal_length = True
            cam_ids[name] = db.write_camera(cam)
        cams = {c.camera_id: c for c in db.read_all_cameras()}
        rig = pycolmap.Rig()
        rig.add_ref_sensor(cams[cam_ids["mid"]].sensor_id)
        for name in cameras[1:]:
            T = calib[name].cam_from_rig
            rig.add_sensor(cams[cam_ids[name]].sensor_id, rigid3d(T.R, T.t))
        rig_id = db.write_rig(rig)
        image_ids: dict[tuple[int, str], int] = {}
        for k in range(n_keyframes):
            frame = pycolmap.Frame()
            frame.rig_id = rig_id
            for name in cameras:
                key = (k, name)
                image = pycolmap.Image(name=image_name(k, name), camera_id=cam_ids[name])
                iid = db.write_image(image)
                image_ids[key] = iid
                f = features.get(key)
                uv = to_colmap_pixels(f.uv) if f is not None and len(f.uv) else np.zeros((0, 2))
                db.write_keypoints(iid, uv.astype(np.float32))
                image = db.read_image(iid)
                frame.add_data_id(image.data_id)
            db.write_frame(frame)
        for (a, b), m in matches.items():
            ia, ib = image_ids[a], image_ids[b]
            mm = np.asarray(m, dtype=np.uint32).reshape(-1, 2)
            if ia > ib:
                ia, ib = ib, ia
                mm = mm[:, ::-1].copy()
            db.write_matches(ia, ib, mm)
            tvg = pycolmap.TwoViewGeometry()
            tvg.config = pycolmap.TwoViewGeometryConfiguration.CALIBRATED
            tvg.inlier_matches = mm
            db.write_two_view_geometry(ia, ib, tvg)
    return DatabaseIds(cam_ids, rig_id, image_ids)
