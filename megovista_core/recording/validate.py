"""``megovista validate``: check a recording against DESIGN 4.1, stopping at the first violation.

The checks run in passes, cheapest first, and the first violation raises an
:class:`~megovista_core.errors.InputError` naming the topic, the field and the rule:

1. file, metadata, calibration, schemas and camera topics (opening a
   :class:`~megovista_core.recording.reader.Recording`);
2. every message in file order: log-time order per topic, ``CompressedImage`` fields
   (timestamp = log_time, format, JPEG/PNG markers), IMU fields; images are decoded in a
   thread pool (OpenCV releases the GIL) and their size checked against the calibration —
   all of them (``decode="all"``) or about 50 evenly spaced frames (``"sample"``);
3. across cameras: every sequence on every camera, contiguous ``0..N-1`` in log-time order,
   one shared log_time per rig frame.
"""

from __future__ import annotations

import os
from array import array
from collections import deque
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from mcap.records import Message

from megovista_core.errors import InputError
from megovista_core.recording import schema as S
from megovista_core.recording.reader import Recording, decode_image

SAMPLE_FRAMES = 50
DECODE_MODES = ("all", "sample")


@dataclass
class ValidationSummary:
    """What a valid recording holds.

    Attributes:
        path: the file.
        cameras: camera names, rig order.
        num_frames: rig frames.
        duration_s: first to last frame, seconds.
        fps: frames per second, from the median frame period.
        image_size: camera -> (width, height), pixels.
        image_format: ``jpeg``, ``png`` (or ``jpeg+png`` when mixed).
        imu_samples: IMU messages (0 without ``/imu``).
        imu_rate_hz: from the median IMU period, ``None`` without an IMU.
        device: the metadata's ``device``.
        file_size_bytes: size of the file.
        decoded_images: images fully decoded during validation.
    """

    path: str
    cameras: list[str]
    num_frames: int
    duration_s: float
    fps: float
    image_size: dict[str, tuple[int, int]]
    image_format: str
    imu_samples: int
    imu_rate_hz: float | None
    device: str
    file_size_bytes: int
    decoded_images: int = 0

    def text(self) -> str:
        """A short human summary (what ``megovista validate`` prints)."""
        cams = ", ".join(f"{c} {w}x{h}" for c, (w, h) in self.image_size.items())
        imu = (f"{self.imu_samples} samples at {self.imu_rate_hz:.1f} Hz"
               if self.imu_samples and self.imu_rate_hz is not None
               else f"{self.imu_samples} samples" if self.imu_samples else "none")
        return "\n".join([
            f"{Path(self.path).name}: valid MEgoVista recording (format {S.FORMAT_VERSION})",
            f"  device   {self.device}",
            f"  cameras  {cams} ({self.image_format})",
            f"  frames   {self.num_frames} at {self.fps:.2f} fps, {self.duration_s:.2f} s",
            f"  imu      {imu}",
            f"  file     {_human_size(self.file_size_bytes)}; {self.decoded_images} images decoded",
        ])

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready dictionary."""
        d = asdict(self)
        d["image_size"] = {c: [int(w), int(h)] for c, (w, h) in self.image_size.items()}
        return d


def validate_recording(path: str | Path, decode: str = "all") -> ValidationSummary:
    """Check a recording against the contract (DESIGN 4.1).

    Args:
        path: the ``.mcap`` file.
        decode: ``"all"`` decodes every image; ``"sample"`` about 50 evenly spaced frames
            (markers are still checked on every image).

    Returns:
        The summary of a valid recording.

    Raises:
        InputError: the first violation, naming the topic, the field and the rule.
        ValueError: a bad ``decode``.
    """
    if decode not in DECODE_MODES:
        raise ValueError(f"decode must be one of {DECODE_MODES}, got {decode!r}")
    with Recording(path) as rec:
        n = rec.num_frames
        mid = S.CAMERA_TOPICS["mid"]
        if n < 2:
            raise InputError(f"the recording has {n} frame(s)", topic=mid, field="(topic)",
                             rule="at least 2 rig frames (the frame rate is read from the data)")
        sample = None
        if decode == "sample":
            sample = set(np.linspace(0, n - 1, min(n, SAMPLE_FRAMES)).round().astype(int).tolist())
        checker = _MessageChecker(rec, sample)
        checker.run()
        checker.cross_check()
        ts = rec.frame_timestamps_ns
        return ValidationSummary(
            path=str(rec.path), cameras=list(rec.camera_names), num_frames=n,
            duration_s=float(ts[-1] - ts[0]) / 1e9, fps=rec.fps,
            image_size={c: (rec.calibration[c].model.width, rec.calibration[c].model.height)
                        for c in rec.camera_names},
            image_format="+".join(sorted(checker.formats)), imu_samples=checker.imu_count,
            imu_rate_hz=rec.imu_rate_hz(), device=rec.metadata["device"],
            file_size_bytes=rec.file_size_bytes, decoded_images=checker.decoded)


class _MessageChecker:
    """Pass 2 (per message, file order) and pass 3 (across cameras)."""

    def __init__(self, rec: Recording, sample: set[int] | None) -> None:
        self.rec = rec
        self.sample = sample
        self.topics = [S.CAMERA_TOPICS[c] for c in rec.camera_names]
        self.sizes = {S.CAMERA_TOPICS[c]: (rec.calibration[c].model.width,
                                           rec.calibration[c].model.height)
                      for c in rec.camera_names}
        self.seqs = {t: array("q") for t in self.topics}
        self.times = {t: array("q") for t in self.topics}
        self.last = {t: -1 for t in self.topics + [S.IMU_TOPIC]}
        self.formats: set[str] = set()
        self.imu_count = 0
        self.decoded = 0
        self._pending: deque[Future[None]] = deque()
        workers = max(1, min(8, os.cpu_count() or 2))
        self._limit = 4 * workers
        self._pool = ThreadPoolExecutor(max_workers=workers, thread_name_prefix="validate-decode")

    def run(self) -> None:
        topics = self.topics + ([S.IMU_TOPIC] if self.rec.has_imu else [])
        try:
            try:
                for topic, msg in self.rec.iter_messages(topics, file_order=True):
                    if topic == S.IMU_TOPIC:
                        self._imu(msg)
                    else:
                        self._image(topic, msg)
            except InputError:
                self._drain()  # an earlier image that failed to decode comes first
                raise
            self._drain()
        finally:
            self._pool.shutdown(wait=True, cancel_futures=True)

    # ------------------------------------------------------------------ per message
    def _order(self, topic: str, fieldname: str, t: int, index: int) -> None:
        last = self.last[topic]
        if t == last:
            raise InputError(f"message {index} on {topic} repeats {fieldname} {t}", topic=topic,
                             field=fieldname, rule=f"no duplicate {fieldname} within a topic")
        if t < last:
            raise InputError(f"message {index} on {topic} has {fieldname} {t} after {last}",
                             topic=topic, field=fieldname,
                             rule=f"messages on a topic must be sorted by {fieldname}")
        self.last[topic] = t

    def _image(self, topic: str, msg: Message) -> None:
        seq = msg.sequence
        self._order(topic, "log_time", msg.log_time, len(self.seqs[topic]))
        img = S.decode_image_message(msg.data, topic, seq)
        stamp = S.image_timestamp_ns(img)
        if stamp != msg.log_time:
            raise InputError(f"image {seq} on {topic} has timestamp {stamp} but log_time "
                             f"{msg.log_time}", topic=topic, field="timestamp",
                             rule="CompressedImage.timestamp must equal the message log_time")
        S.check_image_format(img.format, topic, seq)
        S.check_image_markers(img.data, img.format, topic, seq)
        self.formats.add(img.format)
        self.seqs[topic].append(seq)
        self.times[topic].append(msg.log_time)
        if self.sample is None or seq in self.sample:
            self._pending.append(self._pool.submit(_decode_check, topic, seq, img.data,
                                                   self.sizes[topic], img.format))
            self.decoded += 1
            while len(self._pending) > self._limit:
                self._pending.popleft().result()

    def _imu(self, msg: Message) -> None:
        t, _, _ = S.decode_imu_message(msg.data, S.IMU_TOPIC, self.imu_count)
        if t != msg.log_time:
            raise InputError(f"IMU message {self.imu_count} has timestamp_ns {t} but log_time "
                             f"{msg.log_time}", topic=S.IMU_TOPIC, field="timestamp_ns",
                             rule="timestamp_ns must equal the message log_time")
        self._order(S.IMU_TOPIC, "timestamp_ns", t, self.imu_count)
        self.imu_count += 1

    def _drain(self) -> None:
        while self._pending:
            self._pending.popleft().result()

    # ------------------------------------------------------------------ across cameras
    def cross_check(self) -> None:
        seqs = {t: np.frombuffer(self.seqs[t], np.int64) for t in self.topics}
        rule_all = "every sequence has one image on every camera"
        for t, s in seqs.items():
            u, c = np.unique(s, return_counts=True)
            if (c > 1).any():
                raise InputError(f"sequence {int(u[c > 1][0])} appears twice on {t}", topic=t,
                                 field="sequence",
                                 rule="sequence numbers are unique within a topic")
        union = np.unique(np.concatenate(list(seqs.values())))
        for t, s in seqs.items():
            missing = np.setdiff1d(union, s)
            if len(missing):
                k = int(missing[0])
                other = next(o for o, so in seqs.items() if k in so)
                raise InputError(f"sequence {k} exists on {other} but not on {t}", topic=t,
                                 field="sequence", rule=rule_all)
        n = len(union)
        mid = self.topics[0]
        if union[0] != 0 or union[-1] != n - 1:
            gap = int(np.setdiff1d(np.arange(n), union)[0])
            raise InputError(f"sequences are {int(union[0])}..{int(union[-1])} for {n} frames "
                             f"(first gap at {gap})", topic=mid, field="sequence",
                             rule="sequences must be contiguous 0..N-1")
        for t, s in seqs.items():
            bad = np.flatnonzero(s != np.arange(n))
            if len(bad):
                raise InputError(f"image {int(bad[0])} in log_time order on {t} has sequence "
                                 f"{int(s[bad[0]])}", topic=t, field="sequence",
                                 rule="sequence must increase with log_time (0..N-1)")
        ref = np.frombuffer(self.times[mid], np.int64)
        for t in self.topics[1:]:
            bad = np.flatnonzero(np.frombuffer(self.times[t], np.int64) != ref)
            if len(bad):
                k = int(bad[0])
                raise InputError(f"frame {k} has log_time {self.times[t][k]} on {t} but "
                                 f"{ref[k]} on {mid}", topic=t, field="log_time",
                                 rule="the images of one rig frame share log_time")


def _decode_check(topic: str, sequence: int, data: bytes, size: tuple[int, int], fmt: str = "png") -> None:
    """Decode one image (in a worker thread) and check it against the calibration's size.

    A JPEG is decoded to grey: the whole entropy-coded stream is still decoded and its size
    checked, without the chroma upsampling and colour conversion (30 % of the decode); a JPEG
    that decodes is 8-bit grey or BGR by construction. A PNG is decoded as stored (its bit
    depth and channels are checked).
    """
    img = decode_image(data, cv2.IMREAD_GRAYSCALE if fmt == "jpeg" else cv2.IMREAD_UNCHANGED)
    if img is None:
        raise InputError(f"image {sequence} on {topic} does not decode", topic=topic,
                         field="data", rule="image data must decode as its format")
    h, w = img.shape[:2]
    if (w, h) != tuple(size):
        raise InputError(f"image {sequence} on {topic} is {w}x{h}", topic=topic, field="data",
                         rule=f"decoded size must equal the calibration's {size[0]}x{size[1]}")
    if img.dtype != np.uint8 or not (img.ndim == 2 or img.shape[2] in (3, 4)):
        raise InputError(f"image {sequence} on {topic} is {img.dtype} with shape {img.shape}",
                         topic=topic, field="data",
                         rule="images must be 8-bit gray or BGR")


def _human_size(n: int) -> str:
    for unit in ("B", "KiB", "MiB", "GiB"):
        if n < 1024 or unit == "GiB":
            return f"{n:.0f} {unit}" if unit == "B" else f"{n:.1f} {unit}"
        n /= 1024  # type: ignore[assignment]
    return f"{n} B"  # pragma: no cover
