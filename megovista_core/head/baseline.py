"""The benchmark's "scale is arbitrary" row: the MID camera alone through pycolmap's default
incremental pipeline (no rig, no stereo seed), given the calibrated fisheye intrinsics.

Its trajectory is only defined up to a similarity, so it is scored after a Sim3 fit; its
fitted scale shows what monocular reconstruction gets wrong.
"""

from __future__ import annotations

import shutil
import time
from pathlib import Path

import cv2
import numpy as np
import pycolmap

from megovista_core.camera.colmap_rig import colmap_params
from megovista_core.labels.trajectory import PoseTrajectory
from megovista_core.recording.reader import Recording


def monocular_baseline(recording: Path, frame_indices: list[int], workdir: Path,
                       max_features: int = 4096) -> tuple[PoseTrajectory | None, dict]:
    """Reconstruct MID keyframes with COLMAP's defaults.

    Args:
        recording: the recording.
        frame_indices: the frames to use (e.g. the head stage's keyframes).
        workdir: scratch folder (emptied).
        max_features: SIFT features per image.

    Returns:
        (``world_from_rig`` of the registered frames in COLMAP's arbitrary gauge, or None when
        nothing reconstructs; a summary with timings and registration counts).
    """
    t0 = time.perf_counter()
    if workdir.exists():
        shutil.rmtree(workdir)
    images = workdir / "images"
    images.mkdir(parents=True)
    with Recording(recording) as rec:
        ts = rec.frame_timestamps_ns
        model = rec.calibration.mid.model
        for i in frame_indices:
            buf = rec.frame(i, ["mid"]).encoded("mid")
            img = cv2.imdecode(np.frombuffer(buf, np.uint8), cv2.IMREAD_COLOR)
            cv2.imwrite(str(images / f"{i:06d}.jpg"), img, [cv2.IMWRITE_JPEG_QUALITY, 95])
    db = workdir / "database.db"
    reader = pycolmap.ImageReaderOptions()
    reader.camera_model = "OPENCV_FISHEYE"
    reader.camera_params = ",".join(f"{v:.10g}" for v in colmap_params(model))
    extraction = pycolmap.FeatureExtractionOptions()
    extraction.sift.max_num_features = max_features
    pycolmap.extract_features(db, images, camera_mode=pycolmap.CameraMode.SINGLE, reader_options=reader,
                              extraction_options=extraction, device=pycolmap.Device.cpu)
    pycolmap.match_sequential(db, device=pycolmap.Device.cpu)
    models = pycolmap.incremental_mapping(db, images, workdir / "sparse")
    summary = {"frames": len(frame_indices), "wall_time_s": round(time.perf_counter() - t0, 2)}
    if not models:
        summary["registered"] = 0
        return None, summary
    best = max(models.values(), key=lambda r: r.num_reg_images())
    names = {im.name: im for im in best.images.values() if im.has_pose}
    rows = []
    for i in frame_indices:
        im = names.get(f"{i:06d}.jpg")
        if im is None:
            continue
        T = im.cam_from_world()
        R = T.rotation.matrix()
        rows.append((ts[i], R.T, -R.T @ np.asarray(T.translation)))
    summary["registered"] = len(rows)
    summary["models"] = len(models)
    if len(rows) < 3:
        return None, summary
    return PoseTrajectory(np.array([r[0] for r in rows]), np.array([r[1] for r in rows]),
                          np.array([r[2] for r in rows])), summary
