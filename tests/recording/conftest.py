"""Fixtures for the recording tests: a small rig, tiny recordings, a raw MCAP builder.

``RawRecording`` writes any MCAP with the low-level ``mcap`` writer — good or deliberately
bad — so each validation rule can be broken on its own.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import cv2
import numpy as np
import pytest
from mcap.writer import CompressionType, IndexType, Writer

from megovista_core.camera.kannala_brandt import KannalaBrandt
from megovista_core.camera.rig import CameraCalibration, RigCalibration
from megovista_core.geometry.se3 import Rigid3
from megovista_core.recording import schema as S
from megovista_core.recording.writer import RecordingWriter

W, H = 64, 48
T0 = 1_700_000_000_000_000_000  # ns
FRAME_NS = 16_666_667
IMU_NS = 2_000_000


def make_calibration(names: tuple[str, ...] = ("mid", "left", "right"), width: int = W,
                     height: int = H, imu: bool = True) -> RigCalibration:
    """A small rig: Kannala–Brandt cameras 6 cm apart, IMU at the rig origin."""
    offsets = {"mid": 0.0, "left": 0.06, "right": -0.06}
    cams = {}
    for n in names:
        model = KannalaBrandt(width, height, 0.5 * width, 0.5 * width, width / 2 - 0.5,
                              height / 2 - 0.5, np.array([0.02, -0.01, 0.001, 0.0]))
        cams[n] = CameraCalibration(n, model, Rigid3(np.eye(3), [offsets[n], 0.0, 0.0]))
    imu_from_rig = Rigid3(np.eye(3), [0.0, 0.01, 0.0]) if imu else None
    return RigCalibration(cameras=cams, imu_from_rig=imu_from_rig, time_offset_ns=0)


def random_images(rng: np.random.Generator, names: list[str], width: int = W,
                  height: int = H) -> dict[str, np.ndarray]:
    """uint8 (H, W, 3) BGR noise per camera."""
    return {n: rng.integers(0, 256, (height, width, 3), dtype=np.uint8) for n in names}


def encode(img: np.ndarray, fmt: str = "jpeg") -> bytes:
    ok, buf = cv2.imencode(".jpg" if fmt == "jpeg" else ".png", img)
    assert ok
    return buf.tobytes()


@dataclass
class RawChannel:
    schema_name: str
    schema_encoding: str
    schema_data: bytes
    message_encoding: str


@dataclass
class RawMessage:
    topic: str
    log_time: int
    sequence: int
    data: bytes


def image_channel() -> RawChannel:
    return RawChannel(S.IMAGE_SCHEMA_NAME, S.IMAGE_SCHEMA_ENCODING, S.image_schema_data(),
                      S.IMAGE_MESSAGE_ENCODING)


def imu_channel() -> RawChannel:
    return RawChannel(S.IMU_SCHEMA_NAME, S.IMU_SCHEMA_ENCODING, S.imu_schema_data(),
                      S.IMU_MESSAGE_ENCODING)


@dataclass
class RawRecording:
    """Everything that goes into one MCAP, editable before :meth:`write`.

    ``messages`` are written in list order (the file order).
    """

    calibration: bytes | None
    metadata: dict[str, str] | None = field(
        default_factory=lambda: {"format_version": "1", "device": "raw-test"})
    metadata_name: str = S.METADATA_NAME
    calibration_name: str = S.CALIBRATION_ATTACHMENT
    calibration_media_type: str = S.CALIBRATION_MEDIA_TYPE
    channels: dict[str, RawChannel] = field(default_factory=dict)
    messages: list[RawMessage] = field(default_factory=list)

    @staticmethod
    def image_data(timestamp_ns: int, data: bytes, fmt: str = "jpeg", frame_id: str = "") -> bytes:
        return S.encode_image_message(timestamp_ns, frame_id, data, fmt)

    def on(self, topic: str) -> list[RawMessage]:
        """The messages of ``topic``, file order (the same objects: edit them in place)."""
        return [m for m in self.messages if m.topic == topic]

    def drop_topic(self, topic: str) -> None:
        self.messages = [m for m in self.messages if m.topic != topic]
        self.channels.pop(topic, None)

    def write(self, path: Path, chunk_size: int = 64 * 1024, **writer_kwargs: object) -> Path:
        """Write the file; ``writer_kwargs`` go to :class:`mcap.writer.Writer`."""
        with open(path, "wb") as f:
            opts: dict[str, object] = {"compression": CompressionType.ZSTD,
                                       "index_types": IndexType.ALL, **writer_kwargs}
            w = Writer(f, chunk_size=chunk_size, **opts)  # type: ignore[arg-type]
            w.start()
            if self.metadata is not None:
                w.add_metadata(self.metadata_name, self.metadata)
            if self.calibration is not None:
                w.add_attachment(0, 0, self.calibration_name, self.calibration_media_type,
                                 self.calibration)
            ids = {}
            for topic, ch in self.channels.items():
                sid = w.register_schema(ch.schema_name, ch.schema_encoding, ch.schema_data)
                ids[topic] = w.register_channel(topic, ch.message_encoding, sid)
            for m in self.messages:
                w.add_message(ids[m.topic], log_time=m.log_time, data=m.data,
                              publish_time=m.log_time, sequence=m.sequence)
            w.finish()
        return path


def good_raw(calibration: RigCalibration, n_frames: int = 4, n_imu: int = 12, fmt: str = "jpeg",
             seed: int = 0) -> RawRecording:
    """A valid recording as a :class:`RawRecording` (frames and IMU interleaved in time)."""
    rng = np.random.default_rng(seed)
    names = calibration.names
    raw = RawRecording(calibration=calibration.to_json().encode())
    for n in names:
        raw.channels[S.CAMERA_TOPICS[n]] = image_channel()
    if n_imu:
        raw.channels[S.IMU_TOPIC] = imu_channel()
    events = []
    for i in range(n_frames):
        t = T0 + i * FRAME_NS
        for n, img in random_images(rng, names).items():
            data = RawRecording.image_data(t, encode(img, fmt), fmt, n)
            events.append((t, 0, RawMessage(S.CAMERA_TOPICS[n], t, i, data)))
    for j in range(n_imu):
        t = T0 + j * IMU_NS + 1
        data = S.encode_imu_message(t, rng.normal(size=3), [0.0, 0.0, 9.81] + rng.normal(size=3))
        events.append((t, 1, RawMessage(S.IMU_TOPIC, t, j, data)))
    events.sort(key=lambda e: (e[0], e[1]))
    raw.messages = [e[2] for e in events]
    return raw


@pytest.fixture
def calib3() -> RigCalibration:
    return make_calibration()


@pytest.fixture
def calib2() -> RigCalibration:
    return make_calibration(("mid", "right"))


@pytest.fixture
def raw(calib3: RigCalibration) -> RawRecording:
    """A valid three-camera recording (4 frames, 12 IMU samples) to break."""
    return good_raw(calib3)


@pytest.fixture
def write_recording(tmp_path: Path) -> Callable[..., Path]:
    """Write a recording with :class:`RecordingWriter`; returns its path."""

    def write(calibration: RigCalibration, n_frames: int = 5, n_imu: int = 20,
              image_format: str = "jpeg", name: str = "rec.mcap", seed: int = 0,
              frame_ns: int = FRAME_NS, imu_ns: int = IMU_NS, **kwargs: object) -> Path:
        rng = np.random.default_rng(seed)
        path = tmp_path / name
        with RecordingWriter(path, calibration, {"device": "unit-test"}, image_format,
                             **kwargs) as w:  # type: ignore[arg-type]
            for i in range(n_frames):
                w.write_frame(i, T0 + i * frame_ns, random_images(rng, calibration.names))
            if n_imu:
                t = T0 + np.arange(n_imu, dtype=np.int64) * imu_ns
                w.write_imu(t, rng.normal(size=(n_imu, 3)), rng.normal(size=(n_imu, 3)))
        return path

    return write
