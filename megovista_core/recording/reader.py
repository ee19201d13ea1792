"""Read a recording (DESIGN 4.1): lazily, streaming, with random access through the MCAP index.

Opening checks what every reader needs — an indexed MCAP with its summary, the
``megovista.recording`` metadata, the calibration attachment, the topics' schemas, camera
topics equal to the calibration's cameras — and raises
:class:`~megovista_core.errors.InputError` naming the topic, the field and the rule. Message
data is read only when asked for: frames stream in log-time order, grouped by ``sequence`` in a
small bounded buffer; a single frame is fetched by seeking to its ``log_time`` through the chunk
index. Full per-message checks are :func:`~megovista_core.recording.validate.validate_recording`'s.

Every image decode of the package goes through :func:`decode_image`, which counts the images
and the CPU time their decoding took in :data:`DECODES` (per process, every thread): what
:func:`~megovista_core.stage.run_stage` records as a stage's decode time.
"""

from __future__ import annotations

import functools
import io
import json
import struct
import threading
import time
import types
from dataclasses import dataclass, replace
from pathlib import Path
from typing import IO, Iterator, Mapping, Sequence

import cv2
import numpy as np
from mcap.exceptions import McapError
from mcap.opcode import Opcode
from mcap.reader import FOOTER_SIZE, SeekingReader, make_reader
from mcap.records import Channel, Message
from mcap.stream_reader import StreamReader
from mcap.summary import Summary

from megovista_core.camera.rig import RigCalibration
from megovista_core.errors import InputError
from megovista_core.recording import schema as S

try:  # the chunk decompressors' own errors
    from zstandard import ZstdError
except ImportError:  # pragma: no cover
    ZstdError = McapError  # type: ignore[misc,assignment]

_MAGIC = b"\x89MCAP0\r\n"
_READ_ERRORS = (McapError, ZstdError, struct.error, ValueError, RuntimeError, EOFError,
                UnicodeDecodeError, KeyError, StopIteration)
_MAX_PENDING_FRAMES = 8


class DecodeCounter:
    """Images decoded in this process and the CPU seconds their decoding took (thread CPU
    time, summed over the threads that decoded); safe to update from several threads."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._images = 0
        self._cpu_s = 0.0

    def add(self, images: int, cpu_s: float) -> None:
        with self._lock:
            self._images += images
            self._cpu_s += cpu_s

    def snapshot(self) -> tuple[int, float]:
        """``(images, cpu_s)`` so far; a stage's share is the difference of two snapshots."""
        with self._lock:
            return self._images, self._cpu_s


DECODES = DecodeCounter()


def decode_image(data: bytes, flags: int = cv2.IMREAD_UNCHANGED) -> np.ndarray | None:
    """``cv2.imdecode`` of encoded image bytes (``None`` when they do not decode), counted in
    :data:`DECODES`."""
    t0 = time.thread_time()
    img = cv2.imdecode(np.frombuffer(data, np.uint8), flags)
    DECODES.add(1, time.thread_time() - t0)
    return img


@dataclass(frozen=True)
class ImuData:
    """IMU samples as stored (the calibration's ``time_offset_ns`` is *not* applied).

    Attributes:
        timestamps_ns: (N,) int64, ns, IMU clock.
        angular_velocity: (N, 3) float64, rad/s, IMU frame.
        linear_acceleration: (N, 3) float64, m/s², IMU frame.
    """

    timestamps_ns: np.ndarray
    angular_velocity: np.ndarray
    linear_acceleration: np.ndarray

    def __len__(self) -> int:
        return int(self.timestamps_ns.shape[0])

    def on_camera_clock(self, offset_ns: int) -> "ImuData":
        """A copy with ``offset_ns`` (``RigCalibration.time_offset_ns``) added to the timestamps."""
        return replace(self, timestamps_ns=self.timestamps_ns + np.int64(offset_ns))


class RigFrame:
    """The images of one rig frame; each decoded on first use and cached.

    Attributes:
        sequence: the decode index (from 0).
        timestamp_ns: capture time (the MCAP ``log_time``), ns, device clock.
        cameras: the camera names this frame holds, rig order.
    """

    __slots__ = ("sequence", "timestamp_ns", "cameras", "_encoded", "_formats", "_decoded")

    def __init__(self, sequence: int, timestamp_ns: int, encoded: dict[str, bytes],
                 formats: dict[str, str]) -> None:
        self.sequence = int(sequence)
        self.timestamp_ns = int(timestamp_ns)
        self.cameras = [n for n in S.CAMERA_TOPICS if n in encoded]
        self._encoded = encoded
        self._formats = formats
        self._decoded: dict[tuple[str, bool], np.ndarray] = {}

    def __repr__(self) -> str:
        return (f"RigFrame(sequence={self.sequence}, timestamp_ns={self.timestamp_ns}, "
                f"cameras={self.cameras})")

    def encoded(self, name: str) -> bytes:
        """The encoded image of camera ``name`` (bytes as stored)."""
        return self._encoded[name]

    def image_format(self, name: str) -> str:
        """``jpeg`` or ``png``."""
        return self._formats[name]

    def image(self, name: str, grey: bool = False) -> np.ndarray:
        """The decoded image of camera ``name``: uint8 (H, W, 3) BGR or (H, W) gray; with
        ``grey``, always (H, W) (decoded straight to grey, which skips a JPEG's chroma).

        Raises:
            InputError: the bytes do not decode.
        """
        key = (name, grey)
        img = self._decoded.get(key)
        if img is None:
            img = decode_image(self._encoded[name], cv2.IMREAD_GRAYSCALE if grey else cv2.IMREAD_UNCHANGED)
            if img is None:
                topic = S.CAMERA_TOPICS[name]
                raise InputError(f"image {self.sequence} on {topic} does not decode",
                                 topic=topic, field="data",
                                 rule="image data must decode as its format")
            if img.ndim == 3 and img.shape[2] == 4:
                img = cv2.cvtColor(img, cv2.COLOR_BGRA2BGR)
            self._decoded[key] = img
        return img

    def images(self, cameras: Sequence[str] | None = None, grey: bool = False) -> FrameImages:
        """``cameras`` (default all of this frame's) as a mapping that decodes on first read
        (``grey``: to (H, W) grey, see :meth:`image`)."""
        return FrameImages(self, self.cameras if cameras is None else cameras, grey)


class FrameImages(Mapping[str, np.ndarray]):
    """The images of a rig frame as a read-only mapping camera -> image that decodes an image
    only when it is read (:meth:`RigFrame.image`): a consumer that needs some cameras of a frame
    decodes only those."""

    __slots__ = ("_frame", "_cameras", "_grey")

    def __init__(self, frame: "RigFrame", cameras: Sequence[str], grey: bool = False) -> None:
        self._frame, self._cameras, self._grey = frame, tuple(cameras), grey

    def __getitem__(self, name: str) -> np.ndarray:
        if name not in self._cameras:
            raise KeyError(name)
        return self._frame.image(name, self._grey)

    def __iter__(self) -> Iterator[str]:
        return iter(self._cameras)

    def __len__(self) -> int:
        return len(self._cameras)


class Recording:
    """One recording, opened lazily; use as a context manager. Not thread-safe.

    Args:
        path: the ``.mcap`` file.

    Attributes:
        path: the file.
        calibration: the rig calibration (attachment ``calibration.json``).
        metadata: the ``megovista.recording`` metadata record.
        camera_names: the rig's cameras, ``mid`` first.

    Raises:
        InputError: a missing, non-MCAP, truncated or unindexed file, or a broken header
            contract (metadata, calibration, schemas, camera topics).
    """

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        self._where = self.path.name
        self._stream = _open_checked(self.path)
        self._log_times: dict[int, np.ndarray] = {}
        self._imu: ImuData | None = None
        try:
            self._reader = make_reader(self._stream, validate_crcs=True)
            assert isinstance(self._reader, SeekingReader)
            self._summary = self._read_summary()
            self.metadata = self._read_metadata()
            self.calibration = self._read_calibration()
            self._channels = self._check_channels()
        except BaseException:
            self._stream.close()
            raise
        self.camera_names: list[str] = self.calibration.names

    # ------------------------------------------------------------------ lifetime
    def __enter__(self) -> "Recording":
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: types.TracebackType | None) -> None:
        self.close()

    def close(self) -> None:
        """Close the file. Idempotent."""
        self._stream.close()

    def __repr__(self) -> str:
        return f"Recording({str(self.path)!r}, cameras={self.camera_names})"

    # ------------------------------------------------------------------ index facts
    @property
    def file_size_bytes(self) -> int:
        return self.path.stat().st_size

    @functools.cached_property
    def frame_timestamps_ns(self) -> np.ndarray:
        """(N,) int64 capture times of the rig frames, ns, from the MCAP message index."""
        ts = self.log_times(S.CAMERA_TOPICS["mid"]).copy()
        ts.setflags(write=False)
        return ts

    @property
    def num_frames(self) -> int:
        return int(self.frame_timestamps_ns.shape[0])

    @property
    def fps(self) -> float:
        """Frame rate from the median frame period (``nan`` with fewer than 2 frames)."""
        return _rate(self.frame_timestamps_ns)

    @property
    def has_imu(self) -> bool:
        cid = self._channels.get(S.IMU_TOPIC)
        return cid is not None and self.message_count(S.IMU_TOPIC) > 0

    def imu_rate_hz(self) -> float | None:
        """IMU rate from the median sample period (index only), ``None`` without 2 samples."""
        if not self.has_imu:
            return None
        t = self.log_times(S.IMU_TOPIC)
        return _rate(t) if len(t) >= 2 else None

    def message_count(self, topic: str) -> int:
        """Messages on ``topic`` (0 when absent), from the statistics or the index."""
        cid = self._channels.get(topic)
        if cid is None:
            return 0
        stats = self._summary.statistics
        if stats is not None:
            return int(stats.channel_message_counts.get(cid, 0))
        return int(len(self.log_times(topic)))

    def log_times(self, topic: str) -> np.ndarray:
        """(M,) int64 sorted log times of ``topic``'s messages, from the message index (cached).

        Falls back to a scan of the topic when the file has chunk indexes but no message indexes.
        """
        cid = self._channels.get(topic)
        if cid is None:
            return np.zeros(0, np.int64)
        if cid not in self._log_times:
            self._log_times[cid] = self._index_log_times(cid, topic)
        return self._log_times[cid]

    # ------------------------------------------------------------------ data
    def iter_messages(self, topics: Sequence[str], *, file_order: bool = False,
                      starting_at: int | None = None,
                      ending_before: int | None = None) -> Iterator[tuple[str, Message]]:
        """Low level: ``(topic, mcap Message)`` of ``topics``, in log-time (or file) order.

        Raises:
            InputError: a chunk that does not read or decompress.
        """
        wanted = [t for t in topics if t in self._channels]
        if not wanted:
            return
        it = self._reader.iter_messages(topics=wanted, log_time_order=not file_order,
                                        starting_at=starting_at, ending_before=ending_before)
        while True:
            try:
                _, channel, msg = next(it)
            except StopIteration:
                return
            except _READ_ERRORS as e:
                raise InputError(f"{self._where}: a chunk does not read: {e}", topic=self._where,
                                 field="(chunk)",
                                 rule="chunks must read, decompress and match their CRC") from None
            yield channel.topic, msg

    def iter_frames(self, start: int = 0, stop: int | None = None,
                    cameras: Sequence[str] | None = None) -> Iterator[RigFrame]:
        """Rig frames ``start <= sequence < stop`` in order, streamed (memory bounded).

        Args:
            start: first sequence.
            stop: one past the last sequence (``None``: to the end).
            cameras: a subset of :attr:`camera_names` to read (default all).

        Raises:
            InputError: images that do not group into whole frames by sequence.
        """
        names = self._select(cameras)
        n = self.num_frames
        start = max(0, int(start))
        stop = n if stop is None else min(int(stop), n)
        if start >= stop:
            return
        ts = self.frame_timestamps_ns
        end = int(ts[stop]) if stop < n else None
        pending: dict[int, dict[str, Message]] = {}
        expected = start
        for topic, msg in self.iter_messages([S.CAMERA_TOPICS[c] for c in names],
                                             starting_at=int(ts[start]), ending_before=end):
            slot = pending.setdefault(msg.sequence, {})
            cam = S.TOPIC_CAMERAS[topic]
            if cam in slot:
                raise self._frame_error(topic, msg.sequence, "appears twice")
            slot[cam] = msg
            if len(slot) == len(names):
                if msg.sequence != expected:
                    raise self._missing(expected, pending.get(expected, {}), names)
                del pending[msg.sequence]
                yield self._make_frame(msg.sequence, slot)
                expected += 1
            elif len(pending) > _MAX_PENDING_FRAMES:
                raise self._missing(expected, pending.get(expected, {}), names)
        if pending or expected != stop:
            raise self._missing(expected, pending.get(expected, {}), names)

    def frame(self, sequence: int, cameras: Sequence[str] | None = None) -> RigFrame:
        """Rig frame ``sequence``, by seeking to its log time through the chunk index.

        Raises:
            IndexError: ``sequence`` out of range.
            InputError: its images are not all there.
        """
        names = self._select(cameras)
        n = self.num_frames
        if not 0 <= sequence < n:
            raise IndexError(f"frame {sequence} out of range (0..{n - 1})")
        t = int(self.frame_timestamps_ns[sequence])
        slot: dict[str, Message] = {}
        for topic, msg in self.iter_messages([S.CAMERA_TOPICS[c] for c in names],
                                             starting_at=t, ending_before=t + 1):
            if msg.sequence == sequence:
                slot[S.TOPIC_CAMERAS[topic]] = msg
        for c in names:
            if c not in slot:
                raise self._frame_error(S.CAMERA_TOPICS[c], sequence,
                                        f"is missing at log_time {t}")
        return self._make_frame(sequence, slot)

    def imu(self) -> ImuData | None:
        """All IMU samples (cached, read-only arrays), or ``None`` without an ``/imu`` topic.

        Raises:
            InputError: a malformed IMU message.
        """
        if not self.has_imu:
            return None
        if self._imu is None:
            m = self.message_count(S.IMU_TOPIC)
            t = np.empty(m, np.int64)
            w = np.empty((m, 3), np.float64)
            a = np.empty((m, 3), np.float64)
            i = 0
            for _, msg in self.iter_messages([S.IMU_TOPIC]):
                if i >= m:
                    raise InputError("more IMU messages than the statistics say",
                                     topic=S.IMU_TOPIC, field="(topic)",
                                     rule="statistics must count the messages")
                t[i], w[i], a[i] = S.decode_imu_message(msg.data, S.IMU_TOPIC, i)
                i += 1
            t, w, a = t[:i], w[:i], a[:i]
            for arr in (t, w, a):
                arr.setflags(write=False)
            self._imu = ImuData(t, w, a)
        return self._imu

    # ------------------------------------------------------------------ internals
    def _select(self, cameras: Sequence[str] | None) -> list[str]:
        if cameras is None:
            return list(self.camera_names)
        unknown = [c for c in cameras if c not in self.camera_names]
        if unknown or not cameras:
            raise ValueError(f"cameras must be a non-empty subset of {self.camera_names}, "
                             f"got {list(cameras)}")
        return [c for c in self.camera_names if c in cameras]

    def _make_frame(self, sequence: int, slot: dict[str, Message]) -> RigFrame:
        encoded, formats = {}, {}
        times = {m.log_time for m in slot.values()}
        for cam, msg in slot.items():
            img = S.decode_image_message(msg.data, S.CAMERA_TOPICS[cam], sequence)
            encoded[cam] = img.data
            formats[cam] = img.format
        if len(times) != 1:
            raise self._frame_error(S.CAMERA_TOPICS[next(iter(slot))], sequence,
                                    "has images with different log_time")
        return RigFrame(sequence, times.pop(), encoded, formats)

    def _missing(self, sequence: int, slot: dict[str, Message], names: list[str]) -> InputError:
        cam = next((c for c in names if c not in slot), names[0])
        return self._frame_error(S.CAMERA_TOPICS[cam], sequence, "is missing")

    def _frame_error(self, topic: str, sequence: int, what: str) -> InputError:
        return InputError(f"the image of frame {sequence} on {topic} {what}", topic=topic,
                          field="sequence", rule="every rig frame has one image per camera, "
                                                 "sharing sequence and log_time")

    def _read_summary(self) -> Summary:
        try:
            summary = self._reader.get_summary()
        except _READ_ERRORS as e:
            raise InputError(f"{self._where} is truncated or corrupt: {e}", topic=self._where,
                             field="(file)",
                             rule="truncated: the summary section must read") from None
        if summary is None:
            raise InputError(f"{self._where} has no summary section", topic=self._where,
                             field="(file)", rule="the file must be chunked and indexed (summary)")
        stats = summary.statistics
        if not summary.chunk_indexes and (stats is None or stats.message_count > 0):
            raise InputError(f"{self._where} has no chunk index", topic=self._where,
                             field="(file)", rule="the file must be chunked and indexed (summary)")
        return summary

    def _read_record(self, offset: int) -> object:
        try:
            self._stream.seek(offset)
            return next(StreamReader(self._stream, skip_magic=True).records)
        except _READ_ERRORS as e:
            raise InputError(f"{self._where}: record at {offset} does not read: {e}",
                             topic=self._where, field="(file)",
                             rule="indexed records must read") from None

    def _read_metadata(self) -> dict[str, str]:
        found = [m for m in self._summary.metadata_indexes if m.name == S.METADATA_NAME]
        if len(found) != 1:
            raise InputError(f"{self._where} has {len(found)} metadata records named "
                             f"{S.METADATA_NAME!r}", topic=S.METADATA_NAME, field="(record)",
                             rule=f"exactly one metadata record {S.METADATA_NAME}")
        meta = dict(getattr(self._read_record(found[0].offset), "metadata", {}))
        version = meta.get("format_version")
        if version != S.FORMAT_VERSION:
            raise InputError(f"unsupported recording format_version {version!r}",
                             topic=S.METADATA_NAME, field="format_version",
                             rule=f'format_version must be "{S.FORMAT_VERSION}"')
        if not meta.get("device"):
            raise InputError("the recording metadata has no device", topic=S.METADATA_NAME,
                             field="device", rule="required key missing")
        return meta

    def _read_calibration(self) -> RigCalibration:
        found = [a for a in self._summary.attachment_indexes if a.name == S.CALIBRATION_ATTACHMENT]
        if len(found) != 1:
            raise InputError(f"{self._where} has {len(found)} attachments named "
                             f"{S.CALIBRATION_ATTACHMENT!r}", topic=S.CALIBRATION_ATTACHMENT,
                             field="(attachment)",
                             rule=f"exactly one attachment {S.CALIBRATION_ATTACHMENT}")
        att = self._read_record(found[0].offset)
        if getattr(att, "media_type", None) != S.CALIBRATION_MEDIA_TYPE:
            raise InputError(f"calibration media type is {getattr(att, 'media_type', None)!r}",
                             topic=S.CALIBRATION_ATTACHMENT, field="media_type",
                             rule=f"media type must be {S.CALIBRATION_MEDIA_TYPE}")
        try:
            return RigCalibration.from_json(getattr(att, "data", b""),
                                            source=S.CALIBRATION_ATTACHMENT)
        except InputError as e:
            if e.field:
                raise
            raise InputError(e.message, topic=e.topic or S.CALIBRATION_ATTACHMENT,
                             field="(attachment)", rule=e.rule) from None

    def _check_channels(self) -> dict[str, int]:
        """Check the contract's topics; returns topic -> channel id for them."""
        by_topic: dict[str, int] = {}
        for cid, ch in self._summary.channels.items():
            if ch.topic not in S.TOPIC_CAMERAS and ch.topic != S.IMU_TOPIC:
                continue  # other topics are allowed and ignored
            if ch.topic in by_topic:
                raise InputError(f"topic {ch.topic} has two channels", topic=ch.topic,
                                 field="(topic)", rule="one channel per topic")
            self._check_schema(ch)
            by_topic[ch.topic] = cid
        self._channels = by_topic
        counts = {t: self.message_count(t) for t in by_topic}
        for name in self.calibration.names:
            topic = S.CAMERA_TOPICS[name]
            if counts.get(topic, 0) == 0:
                raise InputError(f"the calibration has camera {name} but {topic} has no images",
                                 topic=topic, field="(topic)",
                                 rule="every calibrated camera needs its image topic")
        for topic, name in S.TOPIC_CAMERAS.items():
            if counts.get(topic, 0) > 0 and name not in self.calibration.cameras:
                raise InputError(f"{topic} has images but the calibration has no camera {name}",
                                 topic=topic, field="cameras",
                                 rule="the camera topics present must equal the calibration's "
                                      "cameras")
        if counts.get(S.IMU_TOPIC, 0) > 0 and self.calibration.imu_from_rig is None:
            raise InputError(f"{S.IMU_TOPIC} has samples but the calibration has no imu block",
                             topic=S.IMU_TOPIC, field="imu",
                             rule="an /imu topic needs the calibration's imu.imu_from_rig")
        return by_topic

    def _check_schema(self, ch: Channel) -> None:
        schema = self._summary.schemas.get(ch.schema_id)
        if ch.topic == S.IMU_TOPIC:
            want = (S.IMU_SCHEMA_NAME, S.IMU_SCHEMA_ENCODING, S.IMU_MESSAGE_ENCODING)
        else:
            want = (S.IMAGE_SCHEMA_NAME, S.IMAGE_SCHEMA_ENCODING, S.IMAGE_MESSAGE_ENCODING)
        got = ((schema.name, schema.encoding) if schema else (None, None)) + (ch.message_encoding,)
        fields = ("schema.name", "schema.encoding", "message_encoding")
        for fieldname, w, g in zip(fields, want, got):
            if g != w:
                raise InputError(f"{ch.topic} has {fieldname} {g!r}", topic=ch.topic,
                                 field=fieldname, rule=f"{fieldname} must be {w!r}")
        if ch.topic == S.IMU_TOPIC:
            try:
                ok = isinstance(json.loads(schema.data), dict)  # type: ignore[union-attr]
            except (ValueError, UnicodeDecodeError):
                ok = False
            if not ok:
                raise InputError(f"{ch.topic}'s schema is not a JSON schema", topic=ch.topic,
                                 field="schema.data",
                                 rule="schema data must be a JSON schema object")

    def _index_log_times(self, cid: int, topic: str) -> np.ndarray:
        chunks = self._summary.chunk_indexes
        if chunks and all(ci.message_index_offsets for ci in chunks):
            parts = []
            for ci in chunks:
                offset = ci.message_index_offsets.get(cid)
                if offset is None:
                    continue
                self._stream.seek(offset)
                head = self._stream.read(15)
                if len(head) != 15:
                    raise self._index_error(topic)
                opcode, _, channel_id, nbytes = struct.unpack("<BQHI", head)
                if opcode != Opcode.MESSAGE_INDEX or channel_id != cid or nbytes % 16:
                    raise self._index_error(topic)
                buf = self._stream.read(nbytes)
                if len(buf) != nbytes:
                    raise self._index_error(topic)
                parts.append(np.frombuffer(buf, "<u8").reshape(-1, 2)[:, 0])
            times = np.concatenate(parts) if parts else np.zeros(0, np.uint64)
        else:  # chunked without message indexes: scan the topic
            scan = self.iter_messages([topic], file_order=True)
            times = np.fromiter((m.log_time for _, m in scan), dtype=np.uint64)
        return np.sort(times.astype(np.int64))

    def _index_error(self, topic: str) -> InputError:
        return InputError(f"{self._where}: the message index of {topic} does not read",
                          topic=topic, field="(index)", rule="message indexes must read")


def _rate(t: np.ndarray) -> float:
    if len(t) < 2:
        return float("nan")
    period = float(np.median(np.diff(t)))
    return 1e9 / period if period > 0 else float("nan")


def _open_checked(path: Path) -> IO[bytes]:
    """Open ``path`` after checking the leading magic and the footer with trailing magic."""
    where = path.name
    if not path.is_file():
        raise InputError(f"no recording at {path}", topic=where, field="(file)",
                         rule="the recording file must exist")
    size = path.stat().st_size
    stream = open(path, "rb")
    try:
        if stream.read(8) != _MAGIC:
            raise InputError(f"{where} is not an MCAP file", topic=where, field="(file)",
                             rule="must be an MCAP file (magic bytes)")
        tail = 8 + FOOTER_SIZE
        if size < 8 + tail:
            raise _truncated(where, size)
        stream.seek(size - tail)
        end = stream.read(tail)
        opcode, length = struct.unpack("<BQ", end[:9])
        if end[-8:] != _MAGIC or opcode != Opcode.FOOTER or length != FOOTER_SIZE - 9:
            raise _truncated(where, size)
        stream.seek(0, io.SEEK_SET)
        return _Bounded(stream, size)  # type: ignore[return-value]
    except BaseException:
        stream.close()
        raise


class _Bounded:
    """A file whose reads never ask for more than is left in it: a corrupt length field (a
    record of 2**40 bytes in a 1 MB file) then reads short and is reported as corrupt, instead
    of allocating the length it claims (found by tests/recording/test_fuzz.py)."""

    def __init__(self, stream: IO[bytes], size: int) -> None:
        self._stream, self._size = stream, size

    def read(self, n: int = -1) -> bytes:
        left = max(0, self._size - self._stream.tell())
        return self._stream.read(left if n is None or n < 0 else min(n, left))

    def __getattr__(self, name: str):  # seek, tell, close, seekable, ...
        return getattr(self._stream, name)


def _truncated(where: str, size: int) -> InputError:
    return InputError(f"{where} is truncated ({size} bytes, no footer): was its writer closed?",
                      topic=where, field="(file)",
                      rule="truncated: the file must end with an MCAP footer and magic")
