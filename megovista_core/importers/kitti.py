"""``megovista import kitti``: a KITTI odometry sequence into a recording (DESIGN 4.1).

Layout::

    SEQUENCE/image_0/000000.png …   left  (or image_l/; image_2/ for the colour pair)
    SEQUENCE/image_1/000000.png …   right (or image_r/; image_3/)
    SEQUENCE/calib.txt              "P0: 12 numbers" … rectified 3×4 projections (P2/P3 for
                                    the colour pair), pixels, camera i from the reference camera 0;
                                    or the headerless variant KITTI-derived repositories carry:
                                    bare rows of 12 numbers, taken as P0, P1, … in order (a
                                    headerless file lists the pair it ships with, so its first
                                    two rows serve image_2/image_3 too). The report says which.
    SEQUENCE/times.txt              optional, one time per frame, seconds
    SEQUENCE/poses.txt              optional, 12 numbers per frame: the 3×4 pose of camera 0
                                    in the first frame's camera-0 frame

The rectified pinhole images are resampled into exact equidistant KB4 images that keep the
field of view (left → ``mid``, right → ``right``); each camera's pose follows from its
projection matrix (``P = K [R | t]``, so the right camera sits at ``-t`` along x: the baseline
from P1). Without ``times.txt`` frames are ``1/fps`` apart from t = 0. The sequence has no
IMU. With a reference folder, ``head_cluster.tum`` holds ``poses.txt`` at the frame times and
``cluster_from_rig.json`` is ``cam0_from_mid`` — the identity for the gray pair.
"""

from __future__ import annotations

import json
import re
from dataclasses import dataclass, field
from decimal import Decimal, InvalidOperation
from pathlib import Path
from typing import Iterator

import cv2
import numpy as np
import scipy.linalg
from numpy.typing import NDArray

from megovista_core.errors import InputError
from megovista_core.geometry.se3 import Rigid3
from megovista_core.geometry.so3 import project_to_so3
from megovista_core.importers.asl import read_image
from megovista_core.importers.output import ImportReport, write_recording, write_reference
from megovista_core.importers.rig_conversion import (ConversionPolicy, SourceCamera, SourceRig,
                                                     convert_rig)
from megovista_core.importers.source_cameras import PinholeRadtan
from megovista_core.labels.trajectory import PoseTrajectory
from megovista_core.progress import Progress, silent

#: (left folder, right folder, left projection, right projection), tried in order.
LAYOUTS = (("image_0", "image_1", "P0", "P1"), ("image_l", "image_r", "P0", "P1"),
           ("image_2", "image_3", "P2", "P3"))
IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg")


@dataclass(frozen=True)
class KittiImportOptions:
    """How to import a KITTI sequence.

    Attributes:
        fps: frame rate when ``times.txt`` is absent.
        image_format: ``png`` (lossless) or ``jpeg``. jpeg_quality: for ``jpeg``.
        max_frames: write at most this many frames.
        policy: how cameras become KB4 (target sizes, interpolation).
    """

    fps: float = 10.0
    image_format: str = "png"
    jpeg_quality: int = 95
    max_frames: int | None = None
    policy: ConversionPolicy = field(default_factory=ConversionPolicy)


#: How ``calib.txt`` named its rows: ``named`` (``P0: …`` as the official KITTI files) or
#: ``headerless`` (bare rows of 12 numbers, as KITTI-derived repositories carry it).
CALIB_NAMED, CALIB_HEADERLESS = "named", "headerless"


def read_calib(path: Path) -> dict[str, NDArray[np.float64]]:
    """``calib.txt`` as name -> (3, 4) matrix (other shapes are kept flat).

    Both variants are read: ``NAME: numbers`` rows, or headerless rows of 12 numbers each
    (taken as ``P0``, ``P1``, … in order); :func:`read_calib_variant` also says which.

    Raises:
        InputError: unreadable, a non-numeric entry, or a mix of the two variants.
    """
    return read_calib_variant(path)[0]


def read_calib_variant(path: Path) -> tuple[dict[str, NDArray[np.float64]], str]:
    """``calib.txt`` as (name -> (3, 4) matrix, :data:`CALIB_NAMED` | :data:`CALIB_HEADERLESS`).

    A headerless file has only rows of exactly 12 numbers; row ``i`` (blank lines skipped)
    is ``P{i}``. A named file has ``NAME: numbers`` on every non-blank row.

    Raises:
        InputError: unreadable, empty, a non-numeric entry, a headerless row without 12
            numbers, or named and headerless rows in one file.
    """
    try:
        text = Path(path).read_text()
    except OSError as e:
        raise InputError(f"cannot read {path}: {e}", topic=str(path),
                         rule="file must exist and be readable") from None
    rows = [(lineno, line) for lineno, line in enumerate(text.splitlines(), 1) if line.strip()]
    if not rows:
        raise InputError(f"{path} is empty", topic=str(path), field="line 1",
                         rule="KITTI calib.txt: 'P0: 12 numbers' rows or bare rows of 12 numbers")
    named = [re.match(r"^\s*([A-Za-z0-9_]+)\s*:\s*(.*)$", line) for _, line in rows]
    if not any(named):
        out: dict[str, NDArray[np.float64]] = {}
        for i, (lineno, line) in enumerate(rows):
            try:
                vals = np.array([float(x) for x in line.split()], np.float64)
            except ValueError:
                raise InputError(f"{path}:{lineno}: expected 'NAME: numbers' or 12 numbers",
                                 topic=str(path), field=f"line {lineno}",
                                 rule="KITTI calib.txt") from None
            if len(vals) != 12:
                raise InputError(f"{path}:{lineno}: a headerless row has {len(vals)} numbers, "
                                 f"not 12", topic=str(path), field=f"P{i} (line {lineno})",
                                 rule="headerless KITTI calib.txt: rows of 12 numbers, P0, P1, …")
            out[f"P{i}"] = vals.reshape(3, 4)
        return out, CALIB_HEADERLESS
    out = {}
    for (lineno, line), m in zip(rows, named):
        if not m:
            raise InputError(f"{path}:{lineno}: expected 'NAME: numbers' (the other rows are "
                             f"named)", topic=str(path), field=f"line {lineno}",
                             rule="KITTI calib.txt: all rows named or none")
        try:
            vals = np.array([float(x) for x in m.group(2).split()], np.float64)
        except ValueError:
            raise InputError(f"{path}:{lineno}: {m.group(1)} is not numeric", topic=str(path),
                             field=m.group(1), rule="KITTI calib.txt") from None
        out[m.group(1)] = vals.reshape(3, 4) if len(vals) == 12 else vals
    return out, CALIB_NAMED


def decompose_projection(P: NDArray[np.float64], name: str, src: str
                         ) -> tuple[PinholeRadtan, Rigid3]:
    """``P = K [R | t]`` -> (pinhole intrinsics, cam_from_ref).

    Raises:
        InputError: P is not 3×4, singular, or has a skewed K.
    """
    P = np.asarray(P, np.float64)
    if P.shape != (3, 4) or not np.isfinite(P).all():
        raise InputError(f"{src}: {name} is not a 3x4 matrix", topic=src, field=name,
                         rule="12 numbers, row-major 3x4 projection")
    M = P[:, :3]
    if abs(np.linalg.det(M)) < 1e-12:
        raise InputError(f"{src}: {name} is singular", topic=src, field=name,
                         rule="P = K [R | t] with an invertible K R")
    K, R = scipy.linalg.rq(M)
    S = np.diag(np.sign(np.diag(K)))
    K, R = K @ S, S @ R
    if np.linalg.det(R) < 0:
        K, R = -K, -R
    t = np.linalg.solve(K, P[:, 3])
    K = K / K[2, 2]
    if abs(K[0, 1]) > 1e-6 * K[0, 0]:
        raise InputError(f"{src}: {name} has a skewed K", topic=src, field=name,
                         rule="a rectified pinhole has zero skew")
    model = PinholeRadtan(1, 1, K[0, 0], K[1, 1], K[0, 2], K[1, 2])
    return model, Rigid3(project_to_so3(R), t)


def _images(folder: Path) -> list[Path]:
    return sorted(p for p in folder.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES)


def _seconds_ns(text: str) -> int:
    return int((Decimal(text) * 1_000_000_000).to_integral_value())


def read_times(path: Path) -> NDArray[np.int64]:
    """``times.txt`` as ns (exact decimal conversion).

    Raises:
        InputError: a non-numeric line or times that do not increase.
    """
    try:
        lines = [ln.strip() for ln in Path(path).read_text().splitlines() if ln.strip()]
        ns = np.array([_seconds_ns(ln.split()[0]) for ln in lines], np.int64)
    except (OSError, InvalidOperation, IndexError) as e:
        raise InputError(f"cannot read {path}: {e}", topic=str(path),
                         rule="one time per line, seconds") from None
    if len(ns) > 1 and np.any(np.diff(ns) <= 0):
        k = int(np.flatnonzero(np.diff(ns) <= 0)[0]) + 2
        raise InputError(f"{path}: times do not increase at line {k}", topic=str(path),
                         field=f"line {k}", rule="times strictly increase")
    if len(ns) and ns[0] < 0:
        raise InputError(f"{path}: negative time", topic=str(path), field="line 1",
                         rule="times are non-negative seconds")
    return ns


def read_poses(path: Path) -> NDArray[np.float64]:
    """``poses.txt`` as (N, 4, 4) ``world_from_cam0`` (rotations projected onto SO(3)).

    Raises:
        InputError: a line without 12 numbers.
    """
    try:
        text = Path(path).read_text()
    except OSError as e:
        raise InputError(f"cannot read {path}: {e}", topic=str(path)) from None
    rows = []
    for lineno, line in enumerate(text.splitlines(), 1):
        if not line.strip():
            continue
        try:
            v = [float(x) for x in line.split()]
        except ValueError:
            v = []
        if len(v) != 12:
            raise InputError(f"{path}:{lineno}: expected 12 numbers", topic=str(path),
                             field=f"line {lineno}", rule="KITTI poses: 3x4 per line")
        rows.append(v)
    T = np.tile(np.eye(4), (len(rows), 1, 1))
    if rows:
        T[:, :3, :] = np.asarray(rows).reshape(-1, 3, 4)
        T[:, :3, :3] = project_to_so3(T[:, :3, :3])
    return T


def import_kitti(src: str | Path, out: str | Path, reference_dir: str | Path | None = None,
                 options: KittiImportOptions | None = None, progress: Progress = silent
                 ) -> ImportReport:
    """Import a KITTI odometry sequence (see the module docstring).

    Args:
        src: the sequence folder.
        out: the ``.mcap`` to write.
        reference_dir: if given, write the reference folder there (needs ``poses.txt``).
        options: import options.
        progress: progress callback.

    Returns:
        The report.

    Raises:
        InputError: naming the file, field and rule for anything missing or malformed.
    """
    options = options or KittiImportOptions()
    root = Path(src)
    if not root.is_dir():
        raise InputError(f"{root} is not a folder", topic=str(root), rule="a KITTI sequence folder")
    layout = next((lay for lay in LAYOUTS if (root / lay[0]).is_dir() and (root / lay[1]).is_dir()),
                  None)
    if layout is None:
        raise InputError(f"{root} has no stereo image folders", topic=str(root),
                         field="image_0/image_1",
                         rule="image_0 + image_1, image_l + image_r, or image_2 + image_3")
    left_dir, right_dir, p_left, p_right = layout
    calib_path = root / "calib.txt"
    calib, calib_variant = read_calib_variant(calib_path)
    if calib_variant == CALIB_HEADERLESS and p_left not in calib:
        # a headerless file lists only the pair it ships with (image_2/image_3 included):
        # its first two rows are that pair's left and right projections.
        p_left, p_right = "P0", "P1"
    for key in (p_left, p_right):
        if key not in calib:
            extra = (f" (headerless: {len(calib)} row(s), taken as "
                     f"{', '.join(calib)})" if calib_variant == CALIB_HEADERLESS else "")
            raise InputError(f"{calib_path} has no {key}{extra}", topic=str(calib_path),
                             field=key, rule=f"{left_dir}/{right_dir} need {p_left} and {p_right}")
    k_l, left_from_ref = decompose_projection(calib[p_left], p_left, str(calib_path))
    k_r, right_from_ref = decompose_projection(calib[p_right], p_right, str(calib_path))
    left_files, right_files = _images(root / left_dir), _images(root / right_dir)
    if len(left_files) != len(right_files):
        raise InputError(f"{left_dir} has {len(left_files)} images, {right_dir} "
                         f"{len(right_files)}", topic=str(root / right_dir), field="images",
                         rule="one right image per left image")
    n = len(left_files)
    if n < 2:
        raise InputError(f"{root / left_dir} holds {n} image(s)", topic=str(root / left_dir),
                         field="images", rule="a recording has at least 2 frames")
    if (root / "times.txt").is_file():
        ts = read_times(root / "times.txt")
        if len(ts) != n:
            raise InputError(f"times.txt has {len(ts)} lines for {n} frames",
                             topic=str(root / "times.txt"), field="lines",
                             rule="one time per frame")
        time_note = "times.txt"
    else:
        if not options.fps > 0:
            raise InputError("fps must be positive", field="fps", rule="fps > 0")
        ts = np.array([round(i * 1e9 / options.fps) for i in range(n)], np.int64)
        time_note = f"no times.txt: frames 1/{options.fps:g} s apart from 0"
    m = min(n, options.max_frames) if options.max_frames else n
    poses = None
    if reference_dir is not None:
        poses_path = root / "poses.txt"
        if not poses_path.is_file():
            raise InputError(f"{root} has no poses.txt for --reference", topic=str(poses_path),
                             rule="--reference needs the ground-truth poses.txt")
        poses = read_poses(poses_path)
        if len(poses) != n:
            raise InputError(f"poses.txt has {len(poses)} poses for {n} frames",
                             topic=str(poses_path), field="lines", rule="one pose per frame")
    probe = cv2.imread(str(left_files[0]), cv2.IMREAD_UNCHANGED)
    if probe is None:
        raise InputError(f"cannot read image {left_files[0]}", topic=str(left_files[0]),
                         field="data", rule="images must be readable PNG/JPEG files")
    h, w = probe.shape[:2]
    sized = {c: PinholeRadtan(w, h, k.fx, k.fy, k.cx, k.cy) for c, k in (("mid", k_l), ("right", k_r))}
    right_from_mid = right_from_ref @ left_from_ref.inverse()
    rig = SourceRig({"mid": SourceCamera("mid", left_dir, sized["mid"], Rigid3.identity()),
                     "right": SourceCamera("right", right_dir, sized["right"], right_from_mid)})
    calibration, conversions = convert_rig(rig, options.policy)
    report = ImportReport("kitti", str(src), str(out))
    report.camera_map = {"mid": left_dir, "right": right_dir}
    report.notes.append(time_note)
    if calib_variant == CALIB_HEADERLESS:
        report.notes.append(f"calib.txt: headerless variant ({len(calib)} rows of 12 numbers, "
                            f"taken as {', '.join(calib)} in order); {p_left}/{p_right} used")
    else:
        report.notes.append(f"calib.txt: named rows ({', '.join(calib)}); "
                            f"{p_left}/{p_right} used")
    report.notes.append(f"baseline {float(np.linalg.norm(right_from_mid.t)):.6f} m from "
                        f"{p_left}/{p_right}; no IMU")

    def frames() -> Iterator[tuple[int, dict[str, NDArray[np.uint8]]]]:
        for i in range(m):
            yield int(ts[i]), {"mid": read_image(left_files[i], (w, h)),
                               "right": read_image(right_files[i], (w, h))}

    meta = {"device": "kitti (imported)", "source_format": "kitti",
            "source_path": str(root.resolve()), "camera_map": json.dumps(report.camera_map)}
    write_recording(Path(out), calibration, conversions, frames(), None, meta, report,
                    n_frames=m, image_format=options.image_format,
                    jpeg_quality=options.jpeg_quality, progress=progress)

    if poses is not None and reference_dir is not None:
        T = poses
        traj = PoseTrajectory(ts[:m], T[:m, :3, :3], T[:m, :3, 3])
        # poses.txt tracks camera 0 (the reference camera of calib.txt).
        cluster_from_rig = left_from_ref.inverse()
        write_reference(Path(reference_dir), traj, cluster_from_rig,
                        {"source": str(root / "poses.txt"), "format": "kitti",
                         "head_cluster": "poses.txt (camera 0 in the first frame's camera 0)",
                         "cluster_from_rig": f"cam0_from_mid = inv({p_left}'s [R | t])",
                         "frames": m})
        report.reference = str(reference_dir)
    return report
