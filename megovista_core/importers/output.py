"""What every importer writes: the recording (DESIGN 4.1), the reference folder (4.3), a report.

Frames arrive as ``(timestamp_ns, {camera: image})`` in the source's camera models; each image
goes through its :class:`~megovista_core.importers.rig_conversion.CameraConversion`, the IMU
samples are interleaved before the frame they precede (on the camera clock), and the finished
file is validated against the contract before the import reports success.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Iterable, Mapping

import numpy as np
from numpy.typing import NDArray

from megovista_core.camera.rig import RigCalibration
from megovista_core.errors import InputError
from megovista_core.geometry.se3 import Rigid3
from megovista_core.importers.rig_conversion import CameraConversion
from megovista_core.labels.trajectory import PoseTrajectory, write_tum
from megovista_core.progress import Progress, silent
from megovista_core.recording.reader import ImuData
from megovista_core.recording.validate import validate_recording
from megovista_core.recording.writer import RecordingWriter

HEAD_REFERENCE = "head_cluster.tum"
CLUSTER_FROM_RIG = "cluster_from_rig.json"
REFERENCE_INFO = "reference.json"

Frame = tuple[int, Mapping[str, NDArray[np.uint8]]]


@dataclass
class ImportReport:
    """The outcome of one import (printed by ``megovista import``).

    Attributes:
        format: ``euroc``, ``tumvi``, ``kitti`` or ``aria``.
        source: the input path. recording: the written MCAP.
        frames: rig frames written. dropped_frames: source frames without a partner on every
            camera (or otherwise unusable), not written.
        duration_s, fps: of the written frames.
        cameras: per camera name, the conversion summary (source model, method, refit error).
        camera_map: our camera name -> the source's (and ``imu`` -> the IMU used, for Aria).
        imu_samples, imu_rate_hz, imu_dropped: the IMU as written (0 / None without one).
        time_offset_ns: the calibration's IMU clock offset.
        reference: the reference folder written, if any.
        detections: the detections file written (Aria hand tracking), if any.
        validation: the validator's summary of the written file.
        notes: anything the user should know (approximations, what was left out).
    """

    format: str
    source: str
    recording: str
    frames: int = 0
    dropped_frames: int = 0
    duration_s: float = 0.0
    fps: float = 0.0
    cameras: dict[str, Any] = field(default_factory=dict)
    camera_map: dict[str, str] = field(default_factory=dict)
    imu_samples: int = 0
    imu_rate_hz: float | None = None
    imu_dropped: int = 0
    time_offset_ns: int = 0
    reference: str | None = None
    detections: str | None = None
    validation: dict[str, Any] = field(default_factory=dict)
    notes: list[str] = field(default_factory=list)

    def to_dict(self) -> dict[str, Any]:
        return _json_clean(asdict(self))

    def text(self) -> str:
        """A short human summary."""
        lines = [f"{self.format} import of {self.source}",
                 f"  recording  {self.recording}: {self.frames} frames at {self.fps:.2f} fps, "
                 f"{self.duration_s:.2f} s ({self.dropped_frames} source frames dropped)"]
        for name, c in self.cameras.items():
            src = c.get("source_label", "?")
            model = c.get("source_model", {}).get("model", "?")
            extra = ""
            if "refit_error" in c:
                r = c["refit_error"]
                extra = f", KB4 refit error rms {r['rms_px']:.3f} px, max {r['max_px']:.3f} px"
            lines.append(f"  {name:<6} <- {src} ({model}): {c.get('method')}{extra}")
        if self.imu_samples:
            lines.append(f"  imu        {self.imu_samples} samples at {self.imu_rate_hz or 0:.1f} Hz "
                         f"({self.imu_dropped} dropped), time_offset_ns {self.time_offset_ns}")
        else:
            lines.append("  imu        none")
        if self.reference:
            lines.append(f"  reference  {self.reference}")
        if self.detections:
            lines.append(f"  detections {self.detections}")
        lines += [f"  note: {n}" for n in self.notes]
        return "\n".join(lines)


def _json_clean(x: Any) -> Any:
    if isinstance(x, dict):
        return {str(k): _json_clean(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_json_clean(v) for v in x]
    if isinstance(x, (np.integer,)):
        return int(x)
    if isinstance(x, (np.floating, float)):
        return float(x) if np.isfinite(x) else None
    if isinstance(x, np.bool_):
        return bool(x)
    return x


def write_recording(path: Path, calibration: RigCalibration,
                    conversions: Mapping[str, CameraConversion], frames: Iterable[Frame],
                    imu: ImuData | None, metadata: Mapping[str, str], report: ImportReport,
                    *, n_frames: int | None = None, image_format: str = "png",
                    jpeg_quality: int = 95, progress: Progress = silent) -> None:
    """Write and validate one recording; fills ``report`` (frames, fps, IMU, validation).

    Args:
        path: the ``.mcap`` to write.
        calibration: the converted rig (all KB4).
        conversions: per camera, how its images are converted.
        frames: ``(timestamp_ns, {camera: uint8 image in the source model})`` in time order.
        imu: samples on the IMU clock (``calibration.time_offset_ns`` maps them to the
            camera clock), or None.
        metadata: ``megovista.recording`` keys (``device``, ``source_format``, ...).
        report: filled in place.
        n_frames: expected frame count, for progress.
        image_format: ``png`` (lossless, default) or ``jpeg``.
        jpeg_quality: for ``jpeg``.
        progress: progress callback.

    Raises:
        InputError: fewer than 2 frames, or the written file breaks the contract.
    """
    path = Path(path)
    offset = int(calibration.time_offset_ns)
    imu_cam = imu.timestamps_ns + np.int64(offset) if imu is not None and len(imu) else None
    pos = 0
    count = 0
    first = last = None
    try:
        with RecordingWriter(path, calibration, dict(metadata), image_format=image_format,
                             jpeg_quality=jpeg_quality) as writer:
            for ts, images in frames:
                ts = int(ts)
                if imu_cam is not None:
                    end = int(np.searchsorted(imu_cam, ts, side="right"))
                    if end > pos:
                        writer.write_imu(imu.timestamps_ns[pos:end], imu.angular_velocity[pos:end],
                                         imu.linear_acceleration[pos:end])
                        pos = end
                writer.write_frame(count, ts, {n: conversions[n].convert(images[n])
                                               for n in calibration.names})
                count += 1
                first = ts if first is None else first
                last = ts
                if n_frames:
                    progress(min(1.0, count / n_frames), f"frame {count}/{n_frames}")
            if imu_cam is not None and pos < len(imu_cam):
                writer.write_imu(imu.timestamps_ns[pos:], imu.angular_velocity[pos:],
                                 imu.linear_acceleration[pos:])
            if count < 2:
                raise InputError(f"only {count} usable rig frame(s) in the source",
                                 topic=report.source, field="frames",
                                 rule="a recording has at least 2 rig frames")
    except ValueError as e:  # the writer's refusal of something the source holds
        raise InputError(f"cannot write the recording: {e}", topic=report.source,
                         rule="the source must map onto DESIGN 4.1") from None
    summary = validate_recording(path, decode="sample")
    report.frames = count
    report.duration_s = (last - first) / 1e9 if count > 1 else 0.0
    report.fps = summary.fps
    report.imu_samples = summary.imu_samples
    report.imu_rate_hz = summary.imu_rate_hz
    report.time_offset_ns = offset
    report.cameras = {n: c.summary() for n, c in conversions.items()}
    report.validation = summary.to_dict()


def write_reference(folder: Path, mocap_from_cluster: PoseTrajectory, cluster_from_rig: Rigid3,
                    info: Mapping[str, Any]) -> None:
    """Write a reference folder (DESIGN 4.3) that ``megovista eval`` reads directly.

    Args:
        folder: created if needed.
        mocap_from_cluster: the ground-truth trajectory of whatever the source tracked (a body
            frame, a marker cluster, a camera), on the recording's clock.
        cluster_from_rig: the constant pose of the rig (MID camera) in that tracked frame;
            ``megovista eval --cluster-from-rig`` reads the file.
        info: provenance written to ``reference.json`` (source file, frames, conventions).
    """
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    write_tum(folder / HEAD_REFERENCE, mocap_from_cluster)
    (folder / CLUSTER_FROM_RIG).write_text(json.dumps(cluster_from_rig.to_dict(), indent=2) + "\n")
    (folder / REFERENCE_INFO).write_text(json.dumps(_json_clean(dict(info)), indent=2) + "\n")
