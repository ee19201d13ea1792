"""RecordingWriter and Recording: round trips, the plain MCAP reader, random access, memory."""

from __future__ import annotations

import json
import tracemalloc
from pathlib import Path
from typing import Any, Callable

import cv2
import numpy as np
import pytest
from mcap.reader import make_reader
from mcap.records import Chunk
from mcap.writer import CompressionType, IndexType
from mcap_protobuf.decoder import DecoderFactory

from megovista_core.camera.rig import RigCalibration
from megovista_core.errors import InputError
from megovista_core.recording import (CAMERA_TOPICS, IMU_SCHEMA_NAME, IMU_TOPIC, METADATA_NAME,
                                      ImuData, Recording, RecordingWriter, validate_recording)
from megovista_core.recording import schema as S

from .conftest import FRAME_NS, IMU_NS, T0, good_raw, make_calibration, random_images


def smooth_images(rng: np.random.Generator, names: list[str], w: int = 64,
                  h: int = 48) -> dict[str, np.ndarray]:
    """Low-frequency textures (JPEG-friendly), uint8 (H, W, 3)."""
    return {n: cv2.resize(rng.integers(0, 256, (h // 8, w // 8, 3), dtype=np.uint8), (w, h),
                          interpolation=cv2.INTER_LINEAR) for n in names}


# ---------------------------------------------------------------------------- round trips
def test_png_round_trip_is_bit_exact(calib3: RigCalibration, tmp_path: Path) -> None:
    rng = np.random.default_rng(3)
    frames = []
    p = tmp_path / "png.mcap"
    with RecordingWriter(p, calib3, image_format="png") as w:
        for i in range(4):
            imgs = random_images(rng, calib3.names)
            imgs["left"] = imgs["left"][:, :, 0].copy()  # a gray camera
            frames.append(imgs)
            w.write_frame(i, T0 + i * FRAME_NS, imgs)
    with Recording(p) as rec:
        got = list(rec.iter_frames())
        assert [f.sequence for f in got] == [0, 1, 2, 3]
        for f, imgs in zip(got, frames):
            assert f.cameras == ["mid", "left", "right"]
            for n in f.cameras:
                assert f.image_format(n) == "png"
                img = f.image(n)
                assert img.dtype == np.uint8 and img.shape == imgs[n].shape
                np.testing.assert_array_equal(img, imgs[n])
                assert f.image(n) is img  # cached


def test_jpeg_round_trip_and_encoded_bytes_pass_through(calib2: RigCalibration,
                                                        tmp_path: Path) -> None:
    rng = np.random.default_rng(4)
    imgs = smooth_images(rng, calib2.names)
    raw_jpeg = cv2.imencode(".jpg", imgs["right"])[1].tobytes()
    p = tmp_path / "jpeg.mcap"
    with RecordingWriter(p, calib2, jpeg_quality=95) as w:
        w.write_frame(0, T0, imgs)
        w.write_frame(1, T0 + FRAME_NS, {"mid": imgs["mid"], "right": raw_jpeg})
    with Recording(p) as rec:
        f0, f1 = rec.iter_frames()
        err = np.abs(f0.image("mid").astype(int) - imgs["mid"]).mean()
        assert err < 3.0
        assert f1.encoded("right") == raw_jpeg
        assert f0.timestamp_ns == T0 and f1.timestamp_ns == T0 + FRAME_NS


def test_imu_round_trip_is_exact(calib3: RigCalibration, tmp_path: Path) -> None:
    rng = np.random.default_rng(5)
    t = T0 + np.cumsum(rng.integers(1_900_000, 2_100_000, 50)).astype(np.int64)
    gyro, acc = rng.normal(size=(50, 3)), rng.normal(size=(50, 3)) * 1e-7 + 9.81
    p = tmp_path / "imu.mcap"
    with RecordingWriter(p, calib3) as w:  # batches interleaved with frames
        for i in range(5):
            w.write_imu(t[i * 10:(i + 1) * 10], gyro[i * 10:(i + 1) * 10], acc[i * 10:(i + 1) * 10])
            w.write_frame(i, int(t[i * 10]) + 1, random_images(rng, calib3.names))
    with Recording(p) as rec:
        assert rec.has_imu
        imu = rec.imu()
        assert isinstance(imu, ImuData) and len(imu) == 50
        assert imu.timestamps_ns.dtype == np.int64
        np.testing.assert_array_equal(imu.timestamps_ns, t)
        np.testing.assert_array_equal(imu.angular_velocity, gyro)
        np.testing.assert_array_equal(imu.linear_acceleration, acc)
        assert rec.imu() is imu
        shifted = imu.on_camera_clock(-1234)
        np.testing.assert_array_equal(shifted.timestamps_ns, t - 1234)
        np.testing.assert_array_equal(imu.timestamps_ns, t)  # the original is untouched
        assert rec.imu_rate_hz() == pytest.approx(1e9 / np.median(np.diff(t)))
    assert validate_recording(p).imu_samples == 50


def test_plain_mcap_reader_reads_the_file(calib3: RigCalibration, write_recording: Callable[...,
                                          Path]) -> None:
    p = write_recording(calib3, n_frames=4, n_imu=10)
    with open(p, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        msgs = list(reader.iter_messages())
        assert len(msgs) == 3 * 4 + 10
        topics = {ch.topic: (sc.name, sc.encoding, ch.message_encoding) for sc, ch, _ in msgs}
        assert topics["/cam/mid"] == ("foxglove.CompressedImage", "protobuf", "protobuf")
        assert topics[IMU_TOPIC] == (IMU_SCHEMA_NAME, "jsonschema", "json")
        by_seq: dict[int, set[int]] = {}
        for _, ch, m in msgs:
            if ch.topic in CAMERA_TOPICS.values():
                by_seq.setdefault(m.sequence, set()).add(m.log_time)
        assert sorted(by_seq) == [0, 1, 2, 3] and all(len(v) == 1 for v in by_seq.values())
        for _, ch, m, decoded in reader.iter_decoded_messages(topics=["/cam/left"]):
            assert decoded.format == "jpeg" and decoded.frame_id == "left"
            assert decoded.timestamp.seconds * 10**9 + decoded.timestamp.nanos == m.log_time
        schema = next(sc for sc, ch, _ in msgs if ch.topic == IMU_TOPIC)
        imu_schema = json.loads(schema.data)
        for _, ch, m in msgs:
            if ch.topic == IMU_TOPIC:
                d = json.loads(m.data)
                assert set(imu_schema["required"]) <= set(d) and d["timestamp_ns"] == m.log_time
        meta = [r for r in reader.iter_metadata() if r.name == METADATA_NAME]
        assert meta[0].metadata == {"format_version": "1", "device": "unit-test"}
        att = [a for a in reader.iter_attachments()]
        assert [(a.name, a.media_type) for a in att] == [("calibration.json", "application/json")]
        summary = reader.get_summary()
        assert summary is not None and summary.chunk_indexes
        assert all(ci.compression in ("zstd", "lz4") for ci in summary.chunk_indexes)
        assert all(ci.message_index_offsets for ci in summary.chunk_indexes)


def test_recording_properties(calib3: RigCalibration, write_recording: Callable[..., Path]) -> None:
    p = write_recording(calib3, n_frames=7, n_imu=25, frame_ns=40_000_000, imu_ns=1_000_000)
    with Recording(p) as rec:
        assert rec.path == p and rec.camera_names == ["mid", "left", "right"]
        assert rec.metadata["device"] == "unit-test" and rec.metadata["format_version"] == "1"
        assert rec.calibration.to_dict() == calib3.to_dict()
        assert rec.num_frames == 7
        ts = rec.frame_timestamps_ns
        assert ts.dtype == np.int64
        np.testing.assert_array_equal(ts, T0 + np.arange(7) * 40_000_000)
        assert rec.frame_timestamps_ns is ts
        assert rec.fps == pytest.approx(25.0)
        assert rec.has_imu and rec.imu_rate_hz() == pytest.approx(1000.0)


def test_no_imu(calib2: RigCalibration, write_recording: Callable[..., Path]) -> None:
    with Recording(write_recording(calib2, n_imu=0)) as rec:
        assert not rec.has_imu and rec.imu() is None and rec.imu_rate_hz() is None


def test_iter_frames_ranges_and_camera_subsets(calib3: RigCalibration,
                                               write_recording: Callable[..., Path]) -> None:
    with Recording(write_recording(calib3, n_frames=8, n_imu=30)) as rec:
        assert [f.sequence for f in rec.iter_frames(2, 5)] == [2, 3, 4]
        assert [f.sequence for f in rec.iter_frames(6, 100)] == [6, 7]
        assert list(rec.iter_frames(5, 5)) == []
        fs = list(rec.iter_frames(cameras=["right", "mid"]))
        assert len(fs) == 8 and all(f.cameras == ["mid", "right"] for f in fs)
        assert [f.timestamp_ns for f in fs] == rec.frame_timestamps_ns.tolist()
        with pytest.raises(ValueError):
            list(rec.iter_frames(cameras=["top"]))


def test_random_access_seeks_through_the_index(calib3: RigCalibration,
                                               write_recording: Callable[..., Path],
                                               monkeypatch: pytest.MonkeyPatch) -> None:
    p = write_recording(calib3, n_frames=40, n_imu=0, chunk_size=16 * 1024)
    reads: list[int] = []
    real = Chunk.read
    monkeypatch.setattr(Chunk, "read", staticmethod(lambda s: reads.append(1) or real(s)))
    with Recording(p) as rec:
        every = {f.sequence: f for f in rec.iter_frames()}
        n_chunks = len(reads)
        assert n_chunks >= 20
        for k in (0, 17, 39, 23):
            reads.clear()
            f = rec.frame(k)
            assert len(reads) <= 2
            assert f.sequence == k and f.timestamp_ns == int(rec.frame_timestamps_ns[k])
            for n in f.cameras:
                assert f.encoded(n) == every[k].encoded(n)
        assert rec.frame(5, cameras=["left"]).cameras == ["left"]
        with pytest.raises(IndexError):
            rec.frame(40)


def test_iterating_is_memory_bounded(tmp_path: Path) -> None:
    calib = make_calibration(width=320, height=240)
    rng = np.random.default_rng(6)
    sets = [{n: cv2.imencode(".jpg", img)[1].tobytes()
             for n, img in smooth_images(rng, calib.names, 320, 240).items()} for _ in range(10)]
    p = tmp_path / "long.mcap"
    with RecordingWriter(p, calib, chunk_size=1 << 20) as w:
        for i in range(300):
            w.write_frame(i, T0 + i * FRAME_NS, sets[i % 10])
    decoded_bytes = 300 * 3 * 320 * 240 * 3
    with Recording(p) as rec:
        tracemalloc.start()
        try:
            n = 0
            for f in rec.iter_frames():
                for c in f.cameras:
                    n += f.image(c).size
            _, peak = tracemalloc.get_traced_memory()
        finally:
            tracemalloc.stop()
    assert n == decoded_bytes
    assert peak < decoded_bytes / 20 and peak < p.stat().st_size / 2, (peak, p.stat().st_size)


# ---------------------------------------------------------------------------- the writer's guards
def test_writer_refuses_what_the_contract_forbids(calib3: RigCalibration, tmp_path: Path) -> None:
    rng = np.random.default_rng(7)
    imgs = random_images(rng, calib3.names)
    with pytest.raises(ValueError):
        RecordingWriter(tmp_path / "a.mcap", calib3, image_format="webp")
    with pytest.raises(ValueError):
        RecordingWriter(tmp_path / "b.mcap", calib3, metadata={"format_version": "2"})
    with pytest.raises(ValueError):
        RecordingWriter(tmp_path / "c.mcap", calib3,
                        metadata={"fps": 60})  # type: ignore[dict-item]
    with pytest.raises(ValueError):
        RecordingWriter(tmp_path / "d.mcap", make_calibration(("mid",)))
    with RecordingWriter(tmp_path / "e.mcap", calib3) as w:
        with pytest.raises(ValueError, match="cameras"):
            w.write_frame(0, T0, {"mid": imgs["mid"], "left": imgs["left"]})
        with pytest.raises(ValueError, match="sequence"):
            w.write_frame(1, T0, imgs)
        with pytest.raises(ValueError, match="calibration says"):
            w.write_frame(0, T0, {**imgs, "left": np.zeros((10, 10, 3), np.uint8)})
        with pytest.raises(ValueError, match="uint8"):
            w.write_frame(0, T0, {**imgs, "left": imgs["left"].astype(np.float32)})
        with pytest.raises(ValueError, match="integer"):
            w.write_frame(0, 1.5, imgs)  # type: ignore[arg-type]
        with pytest.raises(ValueError, match="EOI"):
            w.write_frame(0, T0, {**imgs, "mid": b"\xff\xd8 not a jpeg at all"})
        w.write_frame(0, T0, imgs)
        with pytest.raises(ValueError, match="increase"):
            w.write_frame(1, T0, imgs)
        w.write_frame(1, T0 + FRAME_NS, imgs)
        z = np.zeros((2, 3))
        with pytest.raises(ValueError, match="integer"):
            w.write_imu(np.array([1.0, 2.0]), z, z)
        with pytest.raises(ValueError, match="shapes"):
            w.write_imu(np.array([1, 2]), np.zeros((2, 2)), z)
        with pytest.raises(ValueError, match="finite"):
            w.write_imu(np.array([T0, T0 + 1]), np.full((2, 3), np.nan), z)
        w.write_imu(np.array([T0, T0 + IMU_NS]), z, z)
        with pytest.raises(ValueError, match="increasing"):
            w.write_imu(np.array([T0 + IMU_NS, T0 + 2 * IMU_NS]), z, z)
    with pytest.raises(ValueError, match="closed"):
        w.write_frame(2, T0 + 2 * FRAME_NS, imgs)
    assert validate_recording(tmp_path / "e.mcap").num_frames == 2


def test_writer_failing_midway_leaves_a_truncated_file(calib3: RigCalibration,
                                                       tmp_path: Path) -> None:
    p = tmp_path / "crash.mcap"
    rng = np.random.default_rng(8)
    with pytest.raises(RuntimeError):
        with RecordingWriter(p, calib3) as w:
            w.write_frame(0, T0, random_images(rng, calib3.names))
            raise RuntimeError("camera unplugged")
    with pytest.raises(InputError) as info:
        Recording(p)
    assert info.value.rule and "truncated" in info.value.rule


def test_writer_output_is_deterministic(calib3: RigCalibration, tmp_path: Path) -> None:
    def write(name: str) -> bytes:
        rng = np.random.default_rng(9)
        with RecordingWriter(tmp_path / name, calib3, {"device": "d"}) as w:
            for i in range(3):
                w.write_frame(i, T0 + i * FRAME_NS, random_images(rng, calib3.names))
            w.write_imu(T0 + np.arange(5), rng.normal(size=(5, 3)), rng.normal(size=(5, 3)))
        return (tmp_path / name).read_bytes()

    assert write("a.mcap") == write("b.mcap")


# ---------------------------------------------------------------------------- other MCAP producers
@pytest.mark.parametrize("writer_kwargs", [
    # no message indexes
    {"index_types": IndexType.CHUNK | IndexType.ATTACHMENT | IndexType.METADATA},
    {"use_statistics": False},
    {"compression": CompressionType.LZ4},
])
def test_files_from_other_writer_settings(calib3: RigCalibration, tmp_path: Path,
                                          writer_kwargs: dict[str, Any]) -> None:
    p = good_raw(calib3, n_frames=5, n_imu=8).write(tmp_path / "other.mcap", chunk_size=4096,
                                                    **writer_kwargs)
    with Recording(p) as rec:
        assert rec.num_frames == 5 and rec.message_count(IMU_TOPIC) == 8
        np.testing.assert_array_equal(rec.frame_timestamps_ns, T0 + np.arange(5) * FRAME_NS)
        assert [f.sequence for f in rec.iter_frames()] == list(range(5))
        assert rec.frame(3).timestamp_ns == T0 + 3 * FRAME_NS
        assert len(rec.imu()) == 8  # type: ignore[arg-type]
    assert validate_recording(p).num_frames == 5


def test_reader_rejects_frames_that_do_not_group(calib3: RigCalibration, tmp_path: Path) -> None:
    """The reader does not trust the file: a missing image raises instead of a short frame."""
    raw = good_raw(calib3, n_frames=4, n_imu=0)
    raw.messages.remove(raw.on(S.CAMERA_TOPICS["left"])[1])
    with Recording(raw.write(tmp_path / "gap.mcap")) as rec:
        with pytest.raises(InputError) as info:
            list(rec.iter_frames())
        assert info.value.topic == "/cam/left" and info.value.field == "sequence"
        with pytest.raises(InputError):
            rec.frame(1)
        assert rec.frame(2).sequence == 2
