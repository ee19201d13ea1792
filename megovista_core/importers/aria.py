"""``megovista import aria``: a Project Aria VRS file into a recording (DESIGN 4.1).

Read with ``projectaria_tools`` (its core reader; no viewer stack). Cameras — the contract's
rig is MID plus side cameras, Aria has no central camera, so by default:

* Gen2 (four SLAM fisheyes): ``mid = slam-front-left`` (the device frame's origin, forward
  and slightly down, sees the hands), ``right = slam-front-right`` (12.9 cm away, the wide
  stereo partner), ``left = slam-side-left`` (looking ~60° to the left from 1 cm beside mid:
  coverage for the head stage, almost no stereo baseline). ``slam-side-right`` is left out.
* Gen1 (two SLAM fisheyes, mounted sideways): ``mid = camera-slam-left``,
  ``right = camera-slam-right`` — a two-camera rig.

Other mappings are a parameter. Every FISHEYE624 camera is refit to KB4 by least squares
over its valid circle (``get_valid_radius`` about the principal point); the refit error over
every valid pixel is reported, and images are resampled to the refit model when the largest
error exceeds 0.1 px (it does on every SLAM camera seen: 0.6–1.1 px max, 0.16–0.39 px RMS).
Pixels outside the valid circle are black.

IMU: one of Aria's IMUs (default: the highest rate), rectified with its factory model
(``raw_to_rectified_*``), in its own frame — specific force, +9.81 m/s² up at rest, checked
against the on-device VIO's gravity in the tests — on the device clock shared with the
images (``time_offset_ns = 0``). Samples flagged invalid are dropped.

Hand tracking (Gen2 stream ``handtracking``) is written as DESIGN 4.2 detections for
comparison (see :mod:`megovista_core.importers.aria_hands`). With a reference folder, the
on-device VIO (``vio_high_frequency``: ``T_odometry_device``) becomes ``head_cluster.tum``
with ``cluster_from_rig = device_from_mid``: an odometry reference, not mocap.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from datetime import timedelta
from pathlib import Path
from typing import Any, Iterator

import cv2
import numpy as np
from numpy.typing import NDArray

from megovista_core.errors import InputError
from megovista_core.geometry.se3 import Rigid3
from megovista_core.importers.aria_hands import TrackedHand, hand_detection, write_detections
from megovista_core.importers.imu import clean_imu
from megovista_core.importers.output import ImportReport, write_recording, write_reference
from megovista_core.importers.resample import in_bounds, in_circle
from megovista_core.importers.rig_conversion import (ConversionPolicy, SourceCamera, SourceRig,
                                                     convert_rig)
from megovista_core.importers.source_cameras import Fisheye624
from megovista_core.labels.trajectory import PoseTrajectory
from megovista_core.progress import Progress, silent

GEN2_CAMERAS = {"mid": "slam-front-left", "left": "slam-side-left", "right": "slam-front-right"}
GEN1_CAMERAS = {"mid": "camera-slam-left", "right": "camera-slam-right"}
HAND_STREAM = "handtracking"
VIO_STREAM = "vio_high_frequency"


@dataclass(frozen=True)
class AriaImportOptions:
    """How to import an Aria VRS file.

    Attributes:
        cameras: our name -> Aria camera label (default by generation, see the module).
        imu: Aria IMU label (default: the highest-rate IMU).
        detections: where to write the hand tracking as detections (default: next to the
            recording, ``<name>.hand_tracking.jsonl``); only when the file has hand tracking.
        write_detections: write them at all.
        min_keypoints: tracked keypoints inside the MID image for a hand to be reported.
        image_format: ``png`` or ``jpeg``. jpeg_quality: for ``jpeg``.
        sync_tolerance_ns: largest time difference between the images of one rig frame.
        max_frames: write at most this many frames.
        policy: how cameras become KB4.
    """

    cameras: dict[str, str] | None = None
    imu: str | None = None
    detections: Path | None = None
    write_detections: bool = True
    min_keypoints: int = 5
    image_format: str = "png"
    jpeg_quality: int = 95
    sync_tolerance_ns: int = 2_000_000
    max_frames: int | None = None
    policy: ConversionPolicy = field(default_factory=ConversionPolicy)


def _ns(td: Any) -> int:
    """A projectaria ``timedelta`` (µs resolution) or int as ns."""
    if isinstance(td, timedelta):
        return (td // timedelta(microseconds=1)) * 1000
    return int(td)


def _provider(path: Path) -> Any:
    try:
        from projectaria_tools.core import data_provider
    except ImportError as e:  # pragma: no cover - pinned in the Makefile
        raise InputError(f"projectaria_tools is not installed ({e})", topic=str(path),
                         rule="install projectaria-tools==2.3.0 --no-deps") from None
    if not path.is_file():
        raise InputError(f"{path} does not exist", topic=str(path),
                         rule="file must exist and be readable")
    p = data_provider.create_vrs_data_provider(str(path))
    if p is None:
        raise InputError(f"{path} is not a readable Aria VRS file", topic=str(path),
                         rule="an Aria recording (VRS)")
    return p


def default_cameras(labels: list[str]) -> dict[str, str]:
    """The default camera mapping for a device's camera labels."""
    for m in (GEN2_CAMERAS, GEN1_CAMERAS):
        if all(v in labels for v in m.values()):
            return dict(m)
    raise InputError(f"no known SLAM camera set among {labels}", field="cameras",
                     rule="Gen2 slam-front-left/right + slam-side-left, or Gen1 "
                     "camera-slam-left/right; or give the mapping")


def _matrix(T: Any) -> Rigid3:
    return Rigid3.from_matrix(np.asarray(T.to_matrix(), np.float64))


def _read_imu(p: Any, calib: Any, label: str) -> tuple[Any, int]:
    sid = p.get_stream_id_from_label(label)
    n = p.get_num_data(sid)
    t = np.empty(n, np.int64)
    w = np.empty((n, 3))
    a = np.empty((n, 3))
    ok = np.ones(n, bool)
    for i in range(n):
        d = p.get_imu_data_by_index(sid, i)
        t[i] = d.capture_timestamp_ns
        a[i] = np.asarray(calib.raw_to_rectified_accel(np.asarray(d.accel_msec2, float))).ravel()
        w[i] = np.asarray(calib.raw_to_rectified_gyro(np.asarray(d.gyro_radsec, float))).ravel()
        ok[i] = bool(d.accel_valid) and bool(d.gyro_valid)
    data, cleanup = clean_imu(t[ok], w[ok], a[ok])
    return data, cleanup.total + int((~ok).sum())


def _imu_rate(p: Any, label: str) -> float:
    sid = p.get_stream_id_from_label(label)
    n = min(p.get_num_data(sid), 200)
    if n < 2:
        return 0.0
    ts = [p.get_imu_data_by_index(sid, i).capture_timestamp_ns for i in range(n)]
    return 1e9 / float(np.median(np.diff(ts)))


def _stamps(p: Any, label: str) -> NDArray[np.int64]:
    sid = p.get_stream_id_from_label(label)
    return np.array([p.get_image_data_by_index(sid, i)[1].capture_timestamp_ns
                     for i in range(p.get_num_data(sid))], np.int64)


def _image(p: Any, label: str, index: int) -> NDArray[np.uint8]:
    img = np.asarray(p.get_image_data_by_index(p.get_stream_id_from_label(label), index)[0]
                     .to_numpy_array())
    if img.dtype != np.uint8:
        raise InputError(f"{label} image {index} is {img.dtype}", topic=label, field="pixel",
                         rule="8-bit images")
    return cv2.cvtColor(img, cv2.COLOR_RGB2BGR) if img.ndim == 3 else img


def _hands(p: Any) -> list[tuple[int, list[TrackedHand]]]:
    sid = p.get_stream_id_from_label(HAND_STREAM)
    if sid is None:
        return []
    out = []
    for i in range(p.get_num_data(sid)):
        r = p.get_hand_pose_data_by_index(sid, i)
        hands = []
        for side in ("left", "right"):
            h = getattr(r, f"{side}_hand")
            if h is None or h.confidence is None or h.confidence <= 0:
                continue
            lm = np.asarray(h.landmark_positions_device, np.float64)
            if lm.shape == (21, 3) and np.isfinite(lm).all():
                hands.append(TrackedHand(side, float(h.confidence), lm))
        out.append((_ns(r.tracking_timestamp), hands))
    return out


def _nearest(ts: NDArray[np.int64], t: int) -> int:
    j = int(np.searchsorted(ts, t))
    cands = [k for k in (j - 1, j) if 0 <= k < len(ts)]
    return min(cands, key=lambda k: abs(int(ts[k]) - t))


def import_aria(src: str | Path, out: str | Path, reference_dir: str | Path | None = None,
                options: AriaImportOptions | None = None, progress: Progress = silent
                ) -> ImportReport:
    """Import an Aria VRS recording (see the module docstring).

    Args:
        src: the ``.vrs`` file.
        out: the ``.mcap`` to write.
        reference_dir: if given, write the on-device VIO as a reference folder there.
        options: import options.
        progress: progress callback.

    Returns:
        The report, with each camera's FISHEYE624 → KB4 refit error.

    Raises:
        InputError: an unreadable file, unknown cameras or IMU, too few synchronised frames.
    """
    options = options or AriaImportOptions()
    path = Path(src)
    p = _provider(path)
    dc = p.get_device_calibration()
    if dc is None:
        raise InputError(f"{path} has no device calibration", topic=str(path),
                         field="calibration", rule="Aria recordings carry a factory calibration")
    if reference_dir is not None:
        vio = p.get_stream_id_from_label(VIO_STREAM)
        if vio is None or p.get_num_data(vio) < 2:
            raise InputError(f"{path} has no on-device VIO for --reference", topic=str(path),
                             field=VIO_STREAM, rule="--reference needs the VIO stream (Gen2)")
    labels = list(dc.get_camera_labels())
    cam_map = dict(options.cameras) if options.cameras else default_cameras(labels)
    if "mid" not in cam_map:
        raise InputError(f"camera mapping {cam_map} has no mid", field="cameras",
                         rule="the rig needs a mid camera")
    report = ImportReport("aria", str(src), str(out))
    report.camera_map = dict(cam_map)
    cams: dict[str, SourceCamera] = {}
    device_from = {}
    for name, label in cam_map.items():
        c = dc.get_camera_calib(label)
        sid = p.get_stream_id_from_label(label)
        if c is None or sid is None:
            raise InputError(f"{path} has no camera {label!r}", topic=str(path), field=name,
                             rule=f"Aria cameras here: {', '.join(labels)}")
        if str(c.get_model_name()).split(".")[-1] != "FISHEYE624":
            raise InputError(f"camera {label} is {c.get_model_name()}", topic=label,
                             field="model", rule="SLAM cameras are FISHEYE624")
        w, h = (int(x) for x in c.get_image_size())
        model = Fisheye624.from_aria_params(c.get_projection_params(), w, h)
        radius = c.get_valid_radius()
        region = (in_circle(w, h, model.cx, model.cy, float(radius)) if radius
                  else in_bounds(w, h))
        device_from[name] = _matrix(c.get_transform_device_camera())
        cams[name] = SourceCamera(name, label, model, Rigid3.identity(), region)
    d_mid = device_from["mid"]
    for name, cam in cams.items():
        cams[name] = SourceCamera(name, cam.label, cam.model,
                                  device_from[name].inverse() @ d_mid, cam.region)

    imu_labels = list(dc.get_imu_labels())
    imu_label = options.imu or (max(imu_labels, key=lambda lab: _imu_rate(p, lab))
                                if imu_labels else None)
    imu = None
    imu_from_rig = None
    if imu_label is not None:
        ic = dc.get_imu_calib(imu_label)
        if ic is None or p.get_stream_id_from_label(imu_label) is None:
            raise InputError(f"{path} has no IMU {imu_label!r}", topic=str(path), field="imu",
                             rule=f"Aria IMUs here: {', '.join(imu_labels)}")
        imu, report.imu_dropped = _read_imu(p, ic, imu_label)
        imu_from_rig = _matrix(ic.get_transform_device_imu()).inverse() @ d_mid
        report.camera_map["imu"] = imu_label
    rig = SourceRig(cams, imu_from_rig, 0, {"source_device": str(dc.get_device_version())})
    calibration, conversions = convert_rig(rig, options.policy)

    stamps = {n: _stamps(p, lab) for n, lab in cam_map.items()}
    mid_ts = stamps["mid"]
    rows: list[tuple[int, dict[str, int]]] = []
    used: dict[str, set[int]] = {n: set() for n in cam_map}
    for i, t in enumerate(mid_ts):
        idx = {"mid": i}
        for n in cam_map:
            if n == "mid":
                continue
            j = _nearest(stamps[n], int(t)) if len(stamps[n]) else -1
            if j < 0 or abs(int(stamps[n][j]) - int(t)) > options.sync_tolerance_ns or j in used[n]:
                break
            idx[n] = j
        else:
            for n, j in idx.items():
                used[n].add(j)
            rows.append((int(t), idx))
    report.dropped_frames = len(mid_ts) - len(rows)
    if options.max_frames is not None:
        rows = rows[:options.max_frames]

    def frames() -> Iterator[tuple[int, dict[str, NDArray[np.uint8]]]]:
        for t, idx in rows:
            yield t, {n: _image(p, cam_map[n], j) for n, j in idx.items()}

    meta = {"device": f"aria {str(dc.get_device_version()).split('.')[-1].lower()} (imported)",
            "source_format": "aria", "source_path": str(path.resolve()),
            "camera_map": json.dumps(report.camera_map)}
    write_recording(Path(out), calibration, conversions, frames(), imu, meta, report,
                    n_frames=len(rows), image_format=options.image_format,
                    jpeg_quality=options.jpeg_quality, progress=progress)
    spread = max((abs(int(stamps[n][j]) - t) for t, idx in rows for n, j in idx.items()),
                 default=0)
    report.notes.append(f"rig frames carry mid's capture time; the other cameras' images lie "
                        f"within {spread / 1e3:.1f} µs of it")

    tracked = _hands(p)
    if tracked and options.write_detections:
        det_path = Path(options.detections or Path(out).with_suffix(".hand_tracking.jsonl"))
        mid_from_device = d_mid.inverse()
        period = float(np.median(np.diff([t for t, _ in rows]))) if len(rows) > 1 else 1e9
        h_ts = np.array([t for t, _ in tracked], np.int64)

        def lines() -> Iterator[tuple[int, list[dict[str, Any]]]]:
            for t, _ in rows:
                k = _nearest(h_ts, t)
                hands = []
                if abs(int(h_ts[k]) - t) <= 0.5 * period:
                    for hand in tracked[k][1]:
                        d = hand_detection(hand, mid_from_device, calibration.mid.model,
                                           options.min_keypoints)
                        if d is not None:
                            hands.append(d)
                yield t, hands

        n_hands = write_detections(det_path, lines())
        report.detections = str(det_path)
        report.notes.append(f"on-device hand tracking: {len(tracked)} samples, {n_hands} hands "
                            "in the MID image written as detections (thumb CMC untracked, "
                            "confidence 0)")
    elif not tracked:
        report.notes.append("no on-device hand tracking in this file")

    if reference_dir is not None:
        _write_vio_reference(p, path, Path(reference_dir), d_mid, report)
    return report


def _write_vio_reference(p: Any, path: Path, folder: Path, device_from_mid: Rigid3,
                         report: ImportReport) -> None:
    sid = p.get_stream_id_from_label(VIO_STREAM)
    n = p.get_num_data(sid)
    ts, R, t = [], [], []
    for i in range(n):
        v = p.get_vio_high_freq_data_by_index(sid, i)
        T = np.asarray(v.transform_odometry_device.to_matrix(), np.float64)
        ts.append(_ns(v.tracking_timestamp))
        R.append(T[:3, :3])
        t.append(T[:3, 3])
    ts_a = np.asarray(ts, np.int64)
    order = np.argsort(ts_a, kind="stable")
    keep = np.ones(len(order), bool)
    keep[1:] = np.diff(ts_a[order]) > 0
    sel = order[keep]
    traj = PoseTrajectory(ts_a[sel], np.asarray(R)[sel], np.asarray(t)[sel])
    write_reference(folder, traj, device_from_mid,
                    {"source": str(path), "format": "aria", "stream": VIO_STREAM,
                     "head_cluster": "on-device VIO T_odometry_device (odometry, not mocap)",
                     "cluster_from_rig": "device_from_mid (Aria factory calibration)",
                     "samples": int(len(traj))})
    report.reference = str(folder)
    report.notes.append("the reference is Aria's on-device VIO, not mocap ground truth")
