"""The rig calibration in COLMAP's terms: ``pycolmap.Camera`` and ``rig_config.json``.

Facts about pycolmap 4.2.1 that the head stage depends on (checked by
``tests/camera/test_colmap_rig.py``):

* **Pixel convention.** COLMAP puts the centre of the top-left pixel at (0.5, 0.5) (its SIFT
  keypoints of a blob centred on pixel (60, 70) come out at (60.5, 70.5)); we, OpenCV and
  Kalibr put it at (0, 0). The exports here therefore add :data:`COLMAP_PIXEL_OFFSET` = 0.5 to
  ``cx, cy`` by default, which is right for features COLMAP extracts itself. Keypoints of our
  own written into a COLMAP database must get +0.5 as well (:func:`to_colmap_pixels`), or the
  export must be made with ``pixel_offset=0.0`` — never mix the two.
* **Same model in front of the camera.** ``OPENCV_FISHEYE`` with
  ``[fx, fy, cx, cy, k1, k2, k3, k4]`` is our Kannala–Brandt model: ``Camera.img_from_cam``
  agrees with :meth:`KannalaBrandt.project` (+0.5 px) to better than 1e-9 px for every
  θ < 90° (measured ~2e-13 px, up to 90° - 1e-6°), and ``cam_ray_from_img`` with our rays.
* **Nothing at or behind the image plane (θ >= 90°, z <= 0).** COLMAP's fisheye model goes
  through the normalised plane ``(x/z, y/z)`` and ``θ = atan(r)``, not ``atan2``:

  - ``img_from_cam(X)`` (default ``check_cheirality=True``) returns ``None`` for one point and
    a row of NaN in the batched form for every point with z <= 0;
  - with ``check_cheirality=False`` a point with z < 0 is projected as if it were its
    mirror ``-X``: at angle ``180° - θ`` on the *opposite* side of the image — a wrong pixel,
    not an error; z == 0 gives NaN;
  - the inverse ``cam_from_img`` / ``cam_ray_from_img`` of a pixel whose true angle is
    >= 90° returns a wrong, *forward-facing* ray (for θ >= 90° the normalised coordinates it
    returns have norm θ instead of tan θ, e.g. a pixel at θ = 100° unprojects to a ray at 60°
    from the axis), despite ``cam_ray_from_img``'s docstring about back-facing rays (that is
    for the spherical models, not ``OPENCV_FISHEYE``).

  So every keypoint whose ray is at θ >= 90° must be dropped (or kept out of COLMAP) before it
  reaches COLMAP (features, matches, PnP): COLMAP would unproject it to a wrong ray without any
  error. Observations of 3D points behind a camera's image plane cannot be expressed in COLMAP
  either (its projection gives None/NaN there); for those use our own rays
  (:meth:`KannalaBrandt.unproject`) and :mod:`megovista_core.geometry.triangulation`.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import pycolmap
from numpy.typing import NDArray

from megovista_core.camera.kannala_brandt import KannalaBrandt
from megovista_core.camera.rig import RigCalibration

Array = NDArray[np.float64]

COLMAP_MODEL_NAME = "OPENCV_FISHEYE"
#: COLMAP pixel coordinate = ours + this (COLMAP's top-left pixel centre is at (0.5, 0.5)).
COLMAP_PIXEL_OFFSET = 0.5


def to_colmap_pixels(uv: Array, pixel_offset: float = COLMAP_PIXEL_OFFSET) -> Array:
    """Our pixel coordinates (pixel centres at integers) to COLMAP's.

    Args:
        uv: (..., 2) pixels.
        pixel_offset: added to both coordinates.

    Returns:
        (..., 2) pixels in COLMAP's convention.
    """
    return np.asarray(uv, dtype=np.float64) + pixel_offset


def from_colmap_pixels(uv: Array, pixel_offset: float = COLMAP_PIXEL_OFFSET) -> Array:
    """Inverse of :func:`to_colmap_pixels`."""
    return np.asarray(uv, dtype=np.float64) - pixel_offset


def colmap_params(model: KannalaBrandt, pixel_offset: float = COLMAP_PIXEL_OFFSET) -> list[float]:
    """``OPENCV_FISHEYE`` parameters ``[fx, fy, cx, cy, k1, k2, k3, k4]`` in COLMAP's pixels."""
    p = model.params.copy()
    p[2:4] += pixel_offset
    return [float(v) for v in p]


def colmap_camera(model: KannalaBrandt, camera_id: int | None = None,
                  pixel_offset: float = COLMAP_PIXEL_OFFSET) -> pycolmap.Camera:
    """A ``pycolmap.Camera`` for one of our cameras.

    Args:
        model: our Kannala–Brandt camera.
        camera_id: optional COLMAP camera id to set.
        pixel_offset: added to ``cx, cy`` (see the module docstring); 0.0 keeps our pixels.

    Returns:
        An ``OPENCV_FISHEYE`` camera with ``has_prior_focal_length = True`` (required for
        COLMAP's rig registration).
    """
    cam = pycolmap.Camera.create_from_model_name(
        camera_id if camera_id is not None else 0, COLMAP_MODEL_NAME, model.fx,
        model.width, model.height)
    cam.params = np.asarray(colmap_params(model, pixel_offset))
    cam.has_prior_focal_length = True
    return cam


def kannala_brandt_from_colmap(cam: pycolmap.Camera,
                               pixel_offset: float = COLMAP_PIXEL_OFFSET) -> KannalaBrandt:
    """Inverse of :func:`colmap_camera` (an ``OPENCV_FISHEYE`` camera to our model)."""
    if cam.model_name != COLMAP_MODEL_NAME:
        raise ValueError(f"expected an {COLMAP_MODEL_NAME} camera, got {cam.model_name}")
    fx, fy, cx, cy, *k = (float(v) for v in cam.params)
    return KannalaBrandt(cam.width, cam.height, fx, fy, cx - pixel_offset, cy - pixel_offset,
                         np.asarray(k))


def rig_config_dict(calib: RigCalibration, image_prefix_fmt: str = "{name}/",
                    pixel_offset: float = COLMAP_PIXEL_OFFSET) -> list[dict[str, Any]]:
    """The JSON content of COLMAP's ``rig_config.json`` for one rig.

    Args:
        calib: the rig; ``mid`` becomes the reference sensor.
        image_prefix_fmt: image name prefix of each camera, formatted with ``name``.
        pixel_offset: added to ``cx, cy`` (see the module docstring).

    Returns:
        ``[{"cameras": [...]}]``: per camera ``image_prefix``, ``camera_model_name``,
        ``camera_params``, and either ``ref_sensor: true`` (mid) or
        ``cam_from_rig_rotation`` (unit quaternion ``[w, x, y, z]``) and
        ``cam_from_rig_translation`` (metres).
    """
    cams: list[dict[str, Any]] = []
    for name in calib.names:
        c = calib.cameras[name]
        entry: dict[str, Any] = {"image_prefix": image_prefix_fmt.format(name=name)}
        if name == calib.rig_frame:
            entry["ref_sensor"] = True
        else:
            q = c.cam_from_rig.qvec_wxyz
            entry["cam_from_rig_rotation"] = [float(v) for v in q / np.linalg.norm(q)]
            entry["cam_from_rig_translation"] = [float(v) for v in c.cam_from_rig.t]
        entry["camera_model_name"] = COLMAP_MODEL_NAME
        entry["camera_params"] = colmap_params(c.model, pixel_offset)
        cams.append(entry)
    return [{"cameras": cams}]


def export_colmap_rig_config(calib: RigCalibration, path: str | Path,
                             image_prefix_fmt: str = "{name}/",
                             pixel_offset: float = COLMAP_PIXEL_OFFSET) -> None:
    """Write COLMAP's ``rig_config.json`` (readable by ``pycolmap.read_rig_config``).

    COLMAP's rig config carries no image size: cameras it creates from it have width and
    height 0 until images are attached; prefer :func:`colmap_camera` when writing a database.

    Args:
        calib: the rig.
        path: output file.
        image_prefix_fmt: image name prefix per camera, formatted with ``name``
            (``"{name}/"`` matches images named ``mid/f000000.jpg``).
        pixel_offset: added to ``cx, cy`` (see the module docstring).
    """
    Path(path).write_text(json.dumps(rig_config_dict(calib, image_prefix_fmt, pixel_offset),
                                     indent=2))
