"""Write a recording in the contract of DESIGN 4.1 (one chunked, indexed, compressed MCAP).

The writer is strict: it refuses (``ValueError``) anything a valid recording cannot contain —
wrong cameras, out-of-order sequences, non-increasing timestamps, wrong image sizes, pre-encoded
bytes without their format's magic — so what it writes from arrays passes
:func:`~megovista_core.recording.validate.validate_recording`. The output
is deterministic: the same calls give the same bytes (uploads deduplicate by content hash).
"""

from __future__ import annotations

import os
import types
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import IO, Any, Mapping

import cv2
import mcap.writer as mcap_writer
import numpy as np
from mcap.writer import CompressionType, IndexType, Writer

from megovista_core.camera.rig import RigCalibration
from megovista_core.errors import InputError
from megovista_core.recording import schema as S

DEFAULT_CHUNK_SIZE = 4 * 1024 * 1024
_LIBRARY = "megovista-recording/1"


def _compression() -> CompressionType:
    if getattr(mcap_writer, "zstandard", None) is not None:
        return CompressionType.ZSTD
    if getattr(mcap_writer, "lz4", None) is not None:
        return CompressionType.LZ4
    return CompressionType.NONE  # pragma: no cover - both are dependencies of the venv


class RecordingWriter:
    """Writes one recording; use as a context manager.

    Metadata, then the calibration attachment, go first; frames and IMU batches follow in call
    order (interleave them in time for the best locality when reading). Leaving the ``with``
    block on an exception closes the file *without* its summary, so a half-written recording
    reads as truncated instead of passing for a short one.

    Args:
        path: the ``.mcap`` file to create (parent folders are created).
        calibration: the rig; its cameras fix the camera topics.
        metadata: extra ``megovista.recording`` keys (strings); ``device`` defaults to
            ``"unknown"``, ``format_version`` is always ``"1"``.
        image_format: ``jpeg`` or ``png``: how arrays are encoded, and the ``format`` of bytes.
        jpeg_quality: 0–100, for ``jpeg``.
        chunk_size: MCAP chunk size in bytes (uncompressed), the unit of random access.

    Raises:
        ValueError: a bad argument.
    """

    def __init__(self, path: str | Path, calibration: RigCalibration,
                 metadata: dict[str, str] | None = None, image_format: str = "jpeg",
                 jpeg_quality: int = 92, *, chunk_size: int = DEFAULT_CHUNK_SIZE) -> None:
        if image_format not in S.IMAGE_FORMATS:
            raise ValueError(f"image_format must be one of {S.IMAGE_FORMATS}, got {image_format!r}")
        if not 0 <= int(jpeg_quality) <= 100:
            raise ValueError(f"jpeg_quality must be in 0..100, got {jpeg_quality}")
        names = calibration.names
        if "mid" not in names or not calibration.stereo_partners():
            raise ValueError(f"a rig has mid and at least one of left, right; got {names}")
        meta = {"device": "unknown"}
        for k, v in (metadata or {}).items():
            if not isinstance(k, str) or not isinstance(v, str):
                raise ValueError(f"metadata keys and values must be strings, got {k!r}: {v!r}")
            meta[k] = v
        if meta.get("format_version", S.FORMAT_VERSION) != S.FORMAT_VERSION:
            raise ValueError(f"format_version is {S.FORMAT_VERSION!r}, "
                             f"got {meta['format_version']!r}")
        meta["format_version"] = S.FORMAT_VERSION

        self.path = Path(path)
        self.calibration = calibration
        self.metadata = meta
        self.image_format = image_format
        self._ext = ".jpg" if image_format == "jpeg" else ".png"
        self._params = ([cv2.IMWRITE_JPEG_QUALITY, int(jpeg_quality)] if image_format == "jpeg"
                        else [cv2.IMWRITE_PNG_COMPRESSION, 3])
        self._sizes = {n: (calibration[n].model.width, calibration[n].model.height) for n in names}
        self._next_sequence = 0
        self._last_frame_ns = -1
        self._last_imu_ns = -1
        self._imu_count = 0
        self._imu_channel: int | None = None
        self._closed = False
        self._pool: ThreadPoolExecutor | None = None  # encodes a frame's images in parallel

        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._stream: IO[bytes] = open(self.path, "wb")
        self._mcap = Writer(self._stream, chunk_size=int(chunk_size), compression=_compression(),
                            index_types=IndexType.ALL)
        self._mcap.start(profile="", library=_LIBRARY)
        self._mcap.add_metadata(S.METADATA_NAME, dict(sorted(meta.items())))
        self._mcap.add_attachment(create_time=0, log_time=0, name=S.CALIBRATION_ATTACHMENT,
                                  media_type=S.CALIBRATION_MEDIA_TYPE,
                                  data=calibration.to_json().encode())
        image_schema = self._mcap.register_schema(S.IMAGE_SCHEMA_NAME, S.IMAGE_SCHEMA_ENCODING,
                                                  S.image_schema_data())
        self._channels = {n: self._mcap.register_channel(S.CAMERA_TOPICS[n],
                                                         S.IMAGE_MESSAGE_ENCODING, image_schema)
                          for n in names}

    # ------------------------------------------------------------------ context
    def __enter__(self) -> "RecordingWriter":
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: types.TracebackType | None) -> None:
        if exc_type is None:
            self.close()
        else:
            self.abort()

    @property
    def num_frames(self) -> int:
        """Frames written so far."""
        return self._next_sequence

    # ------------------------------------------------------------------ frames
    def write_frame(self, sequence: int, timestamp_ns: int,
                    images: Mapping[str, "np.ndarray | bytes"]) -> None:
        """Write one rig frame: one image per camera, sharing ``sequence`` and ``log_time``.

        Args:
            sequence: the decode index; must be 0, 1, 2, ... in call order.
            timestamp_ns: capture time, ns, device clock; strictly increasing.
            images: camera name -> a uint8 (H, W, 3) BGR or (H, W) gray array of the
                calibration's size, encoded here, or bytes already encoded in ``image_format``
                (only their magic bytes are checked). Exactly the rig's cameras.

        Raises:
            ValueError: wrong cameras, sequence, timestamp, dtype or size.
        """
        self._check_open()
        if set(images) != set(self._channels):
            raise ValueError(f"frame {sequence} has cameras {sorted(images)}, "
                             f"the rig has {sorted(self._channels)}")
        if int(sequence) != self._next_sequence:
            raise ValueError(f"sequence must be {self._next_sequence} (0, 1, 2, ... in order), "
                             f"got {sequence}")
        t = _as_ns(timestamp_ns, "timestamp_ns")
        if t <= self._last_frame_ns:
            raise ValueError(f"frame timestamps must increase: {t} after {self._last_frame_ns}")
        if self._pool is None and len(self._channels) > 1 and (os.cpu_count() or 1) > 1:
            workers = min(len(self._channels), os.cpu_count() or 1)
            self._pool = ThreadPoolExecutor(max_workers=workers,
                                            thread_name_prefix="recording-encode")
        if self._pool is not None:  # cv2.imencode releases the GIL
            futures = {n: self._pool.submit(self._encode, n, images[n]) for n in self._channels}
            encoded = {n: f.result() for n, f in futures.items()}
        else:
            encoded = {n: self._encode(n, images[n]) for n in self._channels}
        for n, cid in self._channels.items():
            data = S.encode_image_message(t, n, encoded[n], self.image_format)
            self._mcap.add_message(cid, log_time=t, data=data, publish_time=t,
                                   sequence=self._next_sequence)
        self._next_sequence += 1
        self._last_frame_ns = t

    def _encode(self, name: str, image: Any) -> bytes:
        if isinstance(image, (bytes, bytearray, memoryview)):
            data = bytes(image)
            try:  # only the magic bytes: decoding is the validator's job
                S.check_image_markers(data, self.image_format, S.CAMERA_TOPICS[name],
                                      self._next_sequence)
            except InputError as e:
                raise ValueError(f"image {name}: {e}") from None
            return data
        img = np.asarray(image)
        if img.dtype != np.uint8 or not (img.ndim == 2 or (img.ndim == 3 and img.shape[2] == 3)):
            raise ValueError(f"image {name} must be uint8 (H, W, 3) BGR or (H, W) gray, "
                             f"got {img.dtype} {img.shape}")
        w, h = self._sizes[name]
        if img.shape[:2] != (h, w):
            raise ValueError(f"image {name} is {img.shape[1]}x{img.shape[0]}, "
                             f"the calibration says {w}x{h}")
        ok, buf = cv2.imencode(self._ext, img, self._params)
        if not ok:  # pragma: no cover - OpenCV fails only on impossible input
            raise ValueError(f"could not encode image {name} as {self.image_format}")
        return buf.tobytes()

    # ------------------------------------------------------------------ IMU
    def write_imu(self, timestamps_ns: np.ndarray, angular_velocity: np.ndarray,
                  linear_acceleration: np.ndarray) -> None:
        """Write a batch of IMU samples on ``/imu`` (the topic exists once this is called).

        Args:
            timestamps_ns: (N,) integer ns, IMU clock, strictly increasing across all calls.
            angular_velocity: (N, 3) rad/s, IMU frame.
            linear_acceleration: (N, 3) m/s², IMU frame.

        Raises:
            ValueError: wrong shapes or dtype, non-increasing timestamps, non-finite values.
        """
        self._check_open()
        t = np.asarray(timestamps_ns)
        w = np.asarray(angular_velocity, dtype=np.float64)
        a = np.asarray(linear_acceleration, dtype=np.float64)
        if t.ndim != 1 or w.shape != (len(t), 3) or a.shape != (len(t), 3):
            raise ValueError(f"IMU shapes must be (N,), (N, 3), (N, 3); got {t.shape}, "
                             f"{w.shape}, {a.shape}")
        if len(t) == 0:
            return
        if not np.issubdtype(t.dtype, np.integer):
            raise ValueError(f"IMU timestamps must be integer ns, got {t.dtype}")
        t = t.astype(np.int64)
        if t[0] <= self._last_imu_ns or t[0] < 0 or np.any(np.diff(t) <= 0):
            raise ValueError("IMU timestamps must be non-negative and strictly increasing")
        if not (np.isfinite(w).all() and np.isfinite(a).all()):
            raise ValueError("IMU values must be finite")
        if self._imu_channel is None:
            sid = self._mcap.register_schema(S.IMU_SCHEMA_NAME, S.IMU_SCHEMA_ENCODING,
                                             S.imu_schema_data())
            self._imu_channel = self._mcap.register_channel(S.IMU_TOPIC, S.IMU_MESSAGE_ENCODING,
                                                            sid)
        for ti, wi, ai in zip(t.tolist(), w.tolist(), a.tolist()):
            self._mcap.add_message(self._imu_channel, log_time=ti,
                                   data=S.encode_imu_message(ti, wi, ai), publish_time=ti,
                                   sequence=self._imu_count & 0xFFFFFFFF)
            self._imu_count += 1
        self._last_imu_ns = int(t[-1])

    # ------------------------------------------------------------------ closing
    def close(self) -> None:
        """Write the summary (schemas, channels, statistics, indexes) and close. Idempotent."""
        if self._closed:
            return
        self._closed = True
        self._stop_pool()
        try:
            self._mcap.finish()
        finally:
            self._stream.close()

    def abort(self) -> None:
        """Close the file without its summary: it will read as truncated. Idempotent."""
        if self._closed:
            return
        self._closed = True
        self._stop_pool()
        self._stream.close()

    def _stop_pool(self) -> None:
        if self._pool is not None:
            self._pool.shutdown(wait=True)
            self._pool = None

    def _check_open(self) -> None:
        if self._closed:
            raise ValueError(f"the writer of {self.path} is closed")


def _as_ns(value: Any, name: str) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
        raise ValueError(f"{name} must be an integer (ns), got {value!r}")
    v = int(value)
    if not 0 <= v < 2**64:
        raise ValueError(f"{name} must be in [0, 2^64), got {v}")
    return v
