"""``megovista import euroc|tumvi``: an ASL / EuRoC MAV folder (or TUM-VI's EuRoC export) into
a recording (DESIGN 4.1), optionally with a reference folder (4.3) that ``megovista eval``
scores without hand-eye calibration.

Cameras: ``cam0 → mid``, ``cam1 → left`` by default (``camera_names`` renames them, e.g.
``mid,right``: EuRoC's cam1 sits 11 cm along cam0's +x, i.e. to its right, TUM-VI's to its
left; the geometry is in ``cam_from_rig`` either way);
EuRoC's pinhole-radtan images are resampled into exact equidistant KB4 images (field of view
kept), TUM-VI's equidistant cameras are KB4 already and keep their images (16-bit PNGs are
scaled to 8 bits). Calibration from each ``sensor.yaml`` (``T_BS`` is body_from_sensor), or
from a Kalibr camchain given with ``--calibration`` (TUM-VI: ``dso/camchain.yaml`` is found by
itself when the sensor files carry no intrinsics). Rig frames are the images of cam0 with a
partner on every other camera within ``sync_tolerance_ns``; the frame's time is cam0's.

IMU: ``imu0/data.csv`` is specific force and angular rate in the IMU frame on the cameras'
clock (ns) — the contract's convention — so samples are kept as they are (sorted, repeats
dropped, trimmed to the frames ± 1 s); ``imu_from_rig = inv(T_BS_imu) · T_BS_cam0`` (or from
Kalibr's ``T_cam_imu``, with its ``timeshift_cam_imu`` as the clock offset).

Reference: the ground-truth CSV (``state_groundtruth_estimate0``, else ``mocap0``, else
``vicon0``, or one given) is ``R_from_S`` of its sensor S; ``head_cluster.tum`` is that
trajectory and ``cluster_from_rig.json`` is ``S_from_cam0 = inv(T_BS_S) · T_BS_cam0``
(``body_from_cam0`` for EuRoC's body-frame estimate, whose ``T_BS`` is identity).
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterator

import cv2
import numpy as np
from numpy.typing import NDArray

from megovista_core.errors import InputError
from megovista_core.geometry.se3 import Rigid3
from megovista_core.importers import asl_files as F
from megovista_core.importers.imu import clean_imu, window
from megovista_core.importers.kalibr_source import read_kalibr_rig
from megovista_core.importers.output import ImportReport, write_recording, write_reference
from megovista_core.importers.rig_conversion import (ConversionPolicy, SourceCamera, SourceRig,
                                                     convert_rig)
from megovista_core.progress import Progress, silent

FLAVOURS = ("euroc", "tumvi")
GROUND_TRUTH_FOLDERS = {"euroc": ("state_groundtruth_estimate0", "mocap0", "vicon0"),
                        "tumvi": ("mocap0", "state_groundtruth_estimate0", "vicon0")}
IMU_MARGIN_NS = 1_000_000_000


@dataclass(frozen=True)
class AslImportOptions:
    """How to import an ASL folder.

    Attributes:
        flavour: ``euroc`` or ``tumvi`` (device name, ground-truth search order).
        camera_names: our names of ``cam0, cam1, ...`` (``mid`` first); cameras beyond are
            left out.
        calibration: a Kalibr camchain overriding the sensor files' cameras (and IMU).
        imu_calibration: a Kalibr ``imu.yaml`` (noise densities into the calibration).
        ground_truth: a ground-truth CSV (ASL pose columns) instead of the search.
        image_format: ``png`` (lossless) or ``jpeg``.
        jpeg_quality: for ``jpeg``.
        sync_tolerance_ns: largest time difference between the images of one rig frame.
        max_frames: write at most this many rig frames (None: all).
        policy: how cameras become KB4.
    """

    flavour: str = "euroc"
    camera_names: tuple[str, ...] = ("mid", "left")
    calibration: Path | None = None
    imu_calibration: Path | None = None
    ground_truth: Path | None = None
    image_format: str = "png"
    jpeg_quality: int = 95
    sync_tolerance_ns: int = 1_000_000
    max_frames: int | None = None
    policy: ConversionPolicy = field(default_factory=ConversionPolicy)


@dataclass(frozen=True)
class _Rig:
    source: SourceRig
    body_from_rig: Rigid3 | None
    body_from_imu: Rigid3 | None


def _camera_folders(mav: Path, names: tuple[str, ...]) -> list[Path]:
    folders = []
    for i in range(len(names)):
        f = mav / f"cam{i}"
        if not f.is_dir():
            break
        folders.append(f)
    if len(folders) < 2:
        raise InputError(f"{mav} has {len(folders)} camera folder(s)", topic=str(mav),
                         field="cam1", rule="the rig needs cam0 (mid) and cam1")
    return folders


def _sensor(folder: Path) -> dict:
    p = folder / "sensor.yaml"
    return F.read_yaml(p) if p.is_file() else {}


def _rig_from_sensors(mav: Path, folders: list[Path], names: tuple[str, ...],
                      notes: list[str]) -> _Rig:
    cams: dict[str, SourceCamera] = {}
    t_bs: list[Rigid3] = []
    for folder, name in zip(folders, names):
        src = str(folder / "sensor.yaml")
        d = _sensor(folder)
        model = F.camera_model(d, src)
        if model is None:
            raise InputError(f"{src} has no camera intrinsics; pass a Kalibr camchain with "
                             "--calibration", topic=src, field="intrinsics",
                             rule="each camera needs intrinsics and T_BS")
        T = F.read_t_bs(d, src)
        if T is None:
            raise InputError(f"{src} has no T_BS", topic=src, field="T_BS",
                             rule="each camera needs its body_from_sensor T_BS")
        t_bs.append(T)
        cams[name] = SourceCamera(name, folder.name, model, Rigid3.identity())
    body_from_rig = t_bs[0]
    for (name, cam), T in zip(list(cams.items()), t_bs):
        cams[name] = SourceCamera(name, cam.label, cam.model, T.inverse() @ body_from_rig)
    imu_from_rig = None
    body_from_imu = None
    if (mav / "imu0").is_dir():
        d = _sensor(mav / "imu0")
        body_from_imu = F.read_t_bs(d, str(mav / "imu0" / "sensor.yaml"))
        if body_from_imu is None:
            notes.append("imu0 has no T_BS: the IMU is taken as the body frame")
            body_from_imu = Rigid3.identity()
        imu_from_rig = body_from_imu.inverse() @ body_from_rig
    return _Rig(SourceRig(cams, imu_from_rig, 0, {}), body_from_rig, body_from_imu)


def _rig_from_kalibr(mav: Path, camchain: Path, imu_yaml: Path | None,
                     names: tuple[str, ...], n_cams: int, notes: list[str]) -> _Rig:
    rig = read_kalibr_rig(camchain, imu_yaml, names)
    if len(rig.cameras) < n_cams:
        notes.append(f"the Kalibr chain has {len(rig.cameras)} cameras; only those are imported")
    d_imu = _sensor(mav / "imu0") if (mav / "imu0").is_dir() else {}
    body_from_imu = F.read_t_bs(d_imu, str(mav / "imu0" / "sensor.yaml")) if d_imu else None
    d_cam0 = _sensor(mav / "cam0")
    body_from_cam0 = F.read_t_bs(d_cam0, str(mav / "cam0" / "sensor.yaml")) if d_cam0 else None
    imu_from_rig = rig.imu_from_rig
    if imu_from_rig is None and body_from_cam0 is not None and (mav / "imu0").is_dir():
        imu_from_rig = (body_from_imu or Rigid3.identity()).inverse() @ body_from_cam0
        notes.append("camera-IMU extrinsics from the sensor files (the Kalibr chain has none)")
    if imu_from_rig is not None:
        # The body frame of the ground truth: the IMU's sensor.yaml T_BS, identity when absent
        # (TUM-VI and EuRoC both use the IMU as body).
        b_imu = body_from_imu or Rigid3.identity()
        body_from_rig = b_imu @ imu_from_rig
        body_from_imu = b_imu
    else:
        body_from_rig = body_from_cam0
    return _Rig(SourceRig(rig.cameras, imu_from_rig, rig.time_offset_ns, rig.extra),
                body_from_rig, body_from_imu)


def _pair_frames(stamps: list[NDArray[np.int64]], tol: int) -> tuple[NDArray[np.int64], NDArray[np.int64]]:
    """Indices (F, C) into each camera's list for the cam0 images with partners everywhere."""
    t0 = stamps[0]
    idx = [np.arange(len(t0))]
    ok = np.ones(len(t0), bool)
    for t in stamps[1:]:
        j = np.clip(np.searchsorted(t, t0), 1, max(1, len(t) - 1))
        j0 = np.clip(j - 1, 0, len(t) - 1)
        j1 = np.clip(j, 0, len(t) - 1)
        pick = np.where(np.abs(t[j0] - t0) <= np.abs(t[j1] - t0), j0, j1)
        ok &= np.abs(t[pick] - t0) <= tol
        idx.append(pick)
    # A partner image may serve only one rig frame.
    table = np.stack(idx, 1)[ok]
    for c in range(1, table.shape[1]):
        _, first = np.unique(table[:, c], return_index=True)
        keep = np.zeros(len(table), bool)
        keep[first] = True
        table = table[keep]
    return t0[table[:, 0]], table


def read_image(path: Path, size: tuple[int, int]) -> NDArray[np.uint8]:
    """An image file as 8-bit gray or BGR (16-bit images are scaled to 8 bits).

    Raises:
        InputError: unreadable, or not of ``size`` (width, height).
    """
    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise InputError(f"cannot read image {path}", topic=str(path), field="data",
                         rule="images must be readable PNG/JPEG files")
    if img.dtype == np.uint16:
        img = ((img.astype(np.uint32) * 255 + 32767) // 65535).astype(np.uint8)
    if img.dtype != np.uint8:
        raise InputError(f"image {path} is {img.dtype}", topic=str(path), field="data",
                         rule="images must be 8- or 16-bit")
    if img.ndim == 3 and img.shape[2] == 4:
        img = cv2.cvtColor(img, cv2.COLOR_BGRA2BGR)
    if (img.shape[1], img.shape[0]) != tuple(size):
        raise InputError(f"image {path} is {img.shape[1]}x{img.shape[0]}, the calibration says "
                         f"{size[0]}x{size[1]}", topic=str(path), field="resolution",
                         rule="images must have the calibration's size")
    return img


def _ground_truth_path(mav: Path, options: AslImportOptions) -> Path:
    if options.ground_truth is not None:
        p = Path(options.ground_truth)
        if not p.is_file():
            raise InputError(f"ground truth {p} does not exist", topic=str(p),
                             rule="file must exist and be readable")
        return p
    for name in GROUND_TRUTH_FOLDERS[options.flavour]:
        p = mav / name / "data.csv"
        if p.is_file():
            return p
    raise InputError(f"{mav} has no ground truth for --reference", topic=str(mav),
                     field="state_groundtruth_estimate0/data.csv",
                     rule="a pose CSV in state_groundtruth_estimate0, mocap0 or vicon0 "
                     "(or give one)")


def import_asl(src: str | Path, out: str | Path, reference_dir: str | Path | None = None,
               options: AslImportOptions | None = None, progress: Progress = silent
               ) -> ImportReport:
    """Import an ASL / EuRoC / TUM-VI folder (see the module docstring).

    Args:
        src: the dataset folder (or its ``mav0``).
        out: the ``.mcap`` to write.
        reference_dir: if given, write the reference folder (DESIGN 4.3) there.
        options: import options.
        progress: progress callback.

    Returns:
        The report (frames, cameras and their conversion, IMU, reference, validation).

    Raises:
        InputError: naming the file, field and rule for anything the folder lacks or breaks.
    """
    options = options or AslImportOptions()
    if options.flavour not in FLAVOURS:
        raise InputError(f"unknown ASL flavour {options.flavour!r}", field="flavour",
                         rule=f"one of {', '.join(FLAVOURS)}")
    mav = F.mav_root(Path(src))
    names = tuple(options.camera_names)
    if not names or names[0] != "mid" or len(set(names)) != len(names):
        raise InputError(f"bad camera names {names}", field="camera_names",
                         rule="unique names from mid, left, right; mid first")
    folders = _camera_folders(mav, names)
    report = ImportReport(options.flavour, str(src), str(out))
    notes = report.notes
    camchain = options.calibration
    if camchain is None and options.flavour == "tumvi":
        auto = mav.parent / "dso" / "camchain.yaml"
        if auto.is_file() and F.camera_model(_sensor(folders[0]), "cam0") is None:
            camchain = auto
            notes.append(f"calibration from {auto}")
    if camchain is not None:
        rig = _rig_from_kalibr(mav, Path(camchain), options.imu_calibration, names,
                               len(folders), notes)
        folders = folders[:len(rig.source.cameras)]
    else:
        rig = _rig_from_sensors(mav, folders, names, notes)
    used = names[:len(folders)]
    report.camera_map = {n: f.name for n, f in zip(used, folders)}

    stamps, files = zip(*(F.read_camera_csv(f) for f in folders))
    frame_ts, table = _pair_frames(list(stamps), int(options.sync_tolerance_ns))
    report.dropped_frames = int(len(stamps[0]) - len(frame_ts))
    if options.max_frames is not None:
        frame_ts, table = frame_ts[:options.max_frames], table[:options.max_frames]
    if len(frame_ts) < 2:
        raise InputError(f"only {len(frame_ts)} rig frame(s) have an image on every camera",
                         topic=str(folders[1] / "data.csv"), field="timestamp",
                         rule=f"images of one rig frame within {options.sync_tolerance_ns} ns")

    imu = None
    imu_csv = mav / "imu0" / "data.csv"
    if imu_csv.is_file() and rig.source.imu_from_rig is not None:
        imu, cleanup = clean_imu(*F.read_imu_csv(imu_csv))
        off = int(rig.source.time_offset_ns)
        imu = window(imu, int(frame_ts[0]) - IMU_MARGIN_NS - off,
                     int(frame_ts[-1]) + IMU_MARGIN_NS - off)
        report.imu_dropped = cleanup.total
    elif imu_csv.is_file():
        notes.append("imu0 has no extrinsics to the cameras: the IMU is left out")

    gt_path = _ground_truth_path(mav, options) if reference_dir is not None else None
    if gt_path is not None and rig.body_from_rig is None:
        raise InputError("the rig's pose in the ground truth's body frame is unknown",
                         topic=str(mav / "cam0" / "sensor.yaml"), field="T_BS",
                         rule="--reference needs cam0's T_BS or a camera-IMU calibration")
    calibration, conversions = convert_rig(rig.source, options.policy)
    sizes = {n: (rig.source.cameras[n].model.width, rig.source.cameras[n].model.height)
             for n in used}

    def frames() -> Iterator[tuple[int, dict[str, NDArray[np.uint8]]]]:
        for ts, row in zip(frame_ts, table):
            yield int(ts), {n: read_image(files[c][row[c]], sizes[n])
                            for c, n in enumerate(used)}

    meta = {"device": f"{options.flavour} (imported)", "source_format": options.flavour,
            "source_path": str(Path(src).resolve()), "camera_map": json.dumps(report.camera_map)}
    write_recording(Path(out), calibration, conversions, frames(), imu, meta, report,
                    n_frames=len(frame_ts), image_format=options.image_format,
                    jpeg_quality=options.jpeg_quality, progress=progress)

    if gt_path is not None and reference_dir is not None:
        _write_asl_reference(gt_path, Path(reference_dir), rig.body_from_rig, frame_ts,
                             options, report)
    return report


def _write_asl_reference(gt_path: Path, folder: Path, body_from_rig: Rigid3 | None,
                         frame_ts: NDArray[np.int64], options: AslImportOptions,
                         report: ImportReport) -> None:
    if body_from_rig is None:  # checked before the recording was written
        raise InputError("the rig's pose in the ground truth's body frame is unknown",
                         field="T_BS", rule="--reference needs cam0's T_BS")
    traj = F.read_pose_csv(gt_path)
    gt_yaml = gt_path.parent / "sensor.yaml"
    body_from_s = (F.read_t_bs(F.read_yaml(gt_yaml), str(gt_yaml)) if gt_yaml.is_file()
                   else None) or Rigid3.identity()
    cluster_from_rig = body_from_s.inverse() @ body_from_rig
    inside = (frame_ts >= traj.timestamps_ns[0]) & (frame_ts <= traj.timestamps_ns[-1])
    info = {"source": str(gt_path), "format": options.flavour,
            "head_cluster": "the ground-truth CSV's R_from_S poses (S: its sensor)",
            "cluster_from_rig": "inv(T_BS of the ground-truth sensor) · T_BS of cam0",
            "T_BS_ground_truth": body_from_s.to_dict(), "samples": int(len(traj)),
            "frames_inside_reference": int(inside.sum()), "frames": int(len(frame_ts))}
    write_reference(folder, traj, cluster_from_rig, info)
    report.reference = str(folder)
    if not inside.all():
        report.notes.append(f"{int((~inside).sum())} of {len(frame_ts)} frames lie outside the "
                            "ground truth's time span")
