"""One test per rule of DESIGN 4.1: each builds a small bad file and checks the InputError."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Callable

import numpy as np
import pytest
from mcap.reader import make_reader
from mcap.writer import IndexType, Writer

from megovista_core.camera.rig import RigCalibration
from megovista_core.errors import InputError
from megovista_core.recording import schema as S
from megovista_core.recording.validate import SAMPLE_FRAMES, validate_recording

from .conftest import (T0, RawChannel, RawMessage, RawRecording, encode, good_raw,
                       make_calibration)

LEFT, MID, RIGHT, IMU = "/cam/left", "/cam/mid", "/cam/right", "/imu"


def rejected(path: Path, topic: str, field: str, rule_part: str, decode: str = "all") -> InputError:
    """Validate ``path``: expect an InputError on ``topic``, ``field``, rule with ``rule_part``."""
    with pytest.raises(InputError) as info:
        validate_recording(path, decode=decode)
    e = info.value
    assert (e.topic, e.field) == (topic, field), str(e)
    assert e.rule and rule_part in e.rule, str(e)
    text = str(e)
    assert topic in text and field in text and e.rule in text
    return e


def set_image(m: RawMessage, data: bytes | None = None, fmt: str = "jpeg",
              stamp: int | None = None) -> None:
    """Re-serialise the CompressedImage of ``m`` with new bytes/format/timestamp."""
    old = S.decode_image_message(m.data, m.topic, m.sequence)
    m.data = RawRecording.image_data(m.log_time if stamp is None else stamp,
                                     old.data if data is None else data, fmt, old.frame_id)


def retime(m: RawMessage, t: int) -> None:
    """Move an image to log_time ``t`` keeping it self-consistent (timestamp = log_time)."""
    m.log_time = t
    set_image(m)


# ---------------------------------------------------------------------------- baseline
def test_raw_builder_output_is_valid(raw: RawRecording, tmp_path: Path) -> None:
    s = validate_recording(raw.write(tmp_path / "ok.mcap"))
    assert s.num_frames == 4 and s.imu_samples == 12 and s.cameras == ["mid", "left", "right"]


# ---------------------------------------------------------------------------- file
def test_missing_file(tmp_path: Path) -> None:
    rejected(tmp_path / "nope.mcap", "nope.mcap", "(file)", "must exist")


def test_not_an_mcap(tmp_path: Path) -> None:
    p = tmp_path / "text.mcap"
    p.write_bytes(b"this is not an mcap file\n" * 20)
    rejected(p, "text.mcap", "(file)", "MCAP file (magic")


@pytest.mark.parametrize("cut", [1, 8, 40, 0.5])
def test_truncated_file(raw: RawRecording, tmp_path: Path, cut: float) -> None:
    p = raw.write(tmp_path / "cut.mcap")
    data = p.read_bytes()
    n = int(len(data) * cut) if isinstance(cut, float) else cut
    p.write_bytes(data[:-n])
    rejected(p, "cut.mcap", "(file)", "truncated")


def test_appended_bytes_read_as_truncated(raw: RawRecording, tmp_path: Path) -> None:
    p = raw.write(tmp_path / "tail.mcap")
    p.write_bytes(p.read_bytes() + b"\0" * 7)
    rejected(p, "tail.mcap", "(file)", "truncated")


def test_unindexed_file(calib3: RigCalibration, tmp_path: Path) -> None:
    p = tmp_path / "flat.mcap"
    with open(p, "wb") as f:
        w = Writer(f, use_chunking=False, index_types=IndexType.NONE, repeat_channels=False,
                   repeat_schemas=False, use_statistics=False, use_summary_offsets=False)
        w.start()
        w.add_metadata(S.METADATA_NAME, {"format_version": "1", "device": "x"})
        w.finish()
    rejected(p, "flat.mcap", "(file)", "chunked and indexed")


def test_corrupt_chunk(raw: RawRecording, tmp_path: Path) -> None:
    p = raw.write(tmp_path / "chunk.mcap", chunk_size=1 << 20)
    with open(p, "rb") as f:
        ci = make_reader(f).get_summary().chunk_indexes[0]  # type: ignore[union-attr]
    data = bytearray(p.read_bytes())
    mid = ci.chunk_start_offset + ci.chunk_length // 2
    data[mid:mid + 64] = b"\x5a" * 64
    p.write_bytes(bytes(data))
    rejected(p, "chunk.mcap", "(chunk)", "decompress")


# ---------------------------------------------------------------------------- metadata
def test_missing_metadata_record(raw: RawRecording, tmp_path: Path) -> None:
    raw.metadata_name = "other.metadata"
    rejected(raw.write(tmp_path / "m.mcap"), S.METADATA_NAME, "(record)", "exactly one metadata")


def test_wrong_format_version(raw: RawRecording, tmp_path: Path) -> None:
    raw.metadata = {"format_version": "2", "device": "x"}
    rejected(raw.write(tmp_path / "m.mcap"), S.METADATA_NAME, "format_version", 'must be "1"')


def test_metadata_without_device(raw: RawRecording, tmp_path: Path) -> None:
    raw.metadata = {"format_version": "1"}
    rejected(raw.write(tmp_path / "m.mcap"), S.METADATA_NAME, "device", "required")


# ---------------------------------------------------------------------------- calibration
def test_missing_calibration_attachment(raw: RawRecording, tmp_path: Path) -> None:
    raw.calibration = None
    rejected(raw.write(tmp_path / "c.mcap"), "calibration.json", "(attachment)",
             "exactly one attachment")


def test_calibration_wrong_media_type(raw: RawRecording, tmp_path: Path) -> None:
    raw.calibration_media_type = "text/plain"
    rejected(raw.write(tmp_path / "c.mcap"), "calibration.json", "media_type", "application/json")


def test_calibration_invalid_json(raw: RawRecording, tmp_path: Path) -> None:
    raw.calibration = b'{"format_version": 1, "cameras": '
    rejected(raw.write(tmp_path / "c.mcap"), "calibration.json", "(attachment)", "JSON object")


def test_calibration_wrong_keys(raw: RawRecording, tmp_path: Path) -> None:
    d = json.loads(raw.calibration)  # type: ignore[arg-type]
    d["cameras"]["left"].pop("fx")
    raw.calibration = json.dumps(d).encode()
    rejected(raw.write(tmp_path / "c.mcap"), "calibration.json", "cameras.left.fx", "required key")


def test_camera_topic_not_in_calibration(raw: RawRecording, tmp_path: Path) -> None:
    raw.calibration = make_calibration(("mid", "right")).to_json().encode()
    rejected(raw.write(tmp_path / "c.mcap"), LEFT, "cameras",
             "must equal the calibration's cameras")


# ---------------------------------------------------------------------------- topics
@pytest.mark.parametrize("topic", [LEFT, MID])
@pytest.mark.parametrize("keep_channel", [False, True])
def test_missing_camera_topic(raw: RawRecording, tmp_path: Path, topic: str,
                              keep_channel: bool) -> None:
    if keep_channel:  # the channel is declared but carries no message
        raw.messages = [m for m in raw.messages if m.topic != topic]
    else:
        raw.drop_topic(topic)
    rejected(raw.write(tmp_path / "t.mcap"), topic, "(topic)", "every calibrated camera")


@pytest.mark.parametrize("topic, attr, value, field", [
    (LEFT, "schema_name", "foxglove.RawImage", "schema.name"),
    (MID, "schema_encoding", "jsonschema", "schema.encoding"),
    (RIGHT, "message_encoding", "json", "message_encoding"),
    (IMU, "schema_name", "sensor_msgs/Imu", "schema.name"),
    (IMU, "schema_encoding", "protobuf", "schema.encoding"),
    (IMU, "message_encoding", "cbor", "message_encoding"),
    (IMU, "schema_data", b"not a json schema", "schema.data"),
])
def test_wrong_schema(raw: RawRecording, tmp_path: Path, topic: str, attr: str, value: object,
                      field: str) -> None:
    setattr(raw.channels[topic], attr, value)
    rejected(raw.write(tmp_path / "s.mcap"), topic, field, "must be")


def test_two_channels_on_one_topic(raw: RawRecording, tmp_path: Path) -> None:
    p = tmp_path / "dup.mcap"
    with open(p, "wb") as f:
        w = Writer(f)
        w.start()
        w.add_metadata(S.METADATA_NAME, {"format_version": "1", "device": "x"})
        w.add_attachment(0, 0, S.CALIBRATION_ATTACHMENT, S.CALIBRATION_MEDIA_TYPE, raw.calibration)
        sid = w.register_schema(S.IMAGE_SCHEMA_NAME, "protobuf", S.image_schema_data())
        w.register_channel(LEFT, "protobuf", sid)
        w.register_channel(LEFT, "protobuf", sid)
        w.finish()
    rejected(p, LEFT, "(topic)", "one channel per topic")


# ---------------------------------------------------------------------------- ordering
def test_unsorted_log_time_in_topic(raw: RawRecording, tmp_path: Path) -> None:
    a, b = raw.on(LEFT)[1:3]
    i, j = raw.messages.index(a), raw.messages.index(b)
    raw.messages[i], raw.messages[j] = b, a
    rejected(raw.write(tmp_path / "o.mcap"), LEFT, "log_time", "sorted")


def test_duplicate_log_time_in_topic(raw: RawRecording, tmp_path: Path) -> None:
    left = raw.on(LEFT)
    retime(left[2], left[1].log_time)
    rejected(raw.write(tmp_path / "o.mcap"), LEFT, "log_time", "duplicate")


# ---------------------------------------------------------------------------- sequences
def test_sequence_missing_on_one_camera(raw: RawRecording, tmp_path: Path) -> None:
    raw.messages.remove(raw.on(LEFT)[2])
    e = rejected(raw.write(tmp_path / "q.mcap"), LEFT, "sequence", "every sequence")
    assert "sequence 2" in e.message and MID in e.message


def test_sequence_extra_at_end_of_one_camera(raw: RawRecording, tmp_path: Path) -> None:
    raw.messages.remove(raw.on(RIGHT)[-1])
    rejected(raw.write(tmp_path / "q.mcap"), RIGHT, "sequence", "every sequence")


@pytest.mark.parametrize("how", ["gap", "from_one"])
def test_sequences_not_contiguous(raw: RawRecording, tmp_path: Path, how: str) -> None:
    if how == "gap":  # a whole rig frame dropped: 0, 1, 3
        raw.messages = [m for m in raw.messages if m.topic == IMU or m.sequence != 2]
    else:
        for m in raw.messages:
            if m.topic != IMU:
                m.sequence += 1
    rejected(raw.write(tmp_path / "q.mcap"), MID, "sequence", "contiguous 0..N-1")


def test_sequence_against_log_time_order(raw: RawRecording, tmp_path: Path) -> None:
    for m in raw.messages:
        if m.topic != IMU and m.sequence in (1, 2):
            m.sequence = 3 - m.sequence
    rejected(raw.write(tmp_path / "q.mcap"), MID, "sequence", "increase with log_time")


def test_duplicate_sequence_in_topic(raw: RawRecording, tmp_path: Path) -> None:
    raw.on(LEFT)[2].sequence = 1
    rejected(raw.write(tmp_path / "q.mcap"), LEFT, "sequence", "unique")


def test_same_sequence_different_log_time(raw: RawRecording, tmp_path: Path) -> None:
    m = raw.on(LEFT)[2]
    retime(m, m.log_time + 1000)
    rejected(raw.write(tmp_path / "q.mcap"), LEFT, "log_time", "share log_time")


def test_image_timestamp_differs_from_log_time(raw: RawRecording, tmp_path: Path) -> None:
    m = raw.on(RIGHT)[1]
    set_image(m, stamp=m.log_time + 1)
    rejected(raw.write(tmp_path / "q.mcap"), RIGHT, "timestamp", "equal the message log_time")


# ---------------------------------------------------------------------------- images
def test_bad_image_format(raw: RawRecording, tmp_path: Path) -> None:
    set_image(raw.on(MID)[1], fmt="bmp")
    rejected(raw.write(tmp_path / "f.mcap"), MID, "format", "'jpeg' or 'png'")


def test_message_not_a_compressed_image(raw: RawRecording, tmp_path: Path) -> None:
    raw.on(MID)[0].data = b"\xff\xff\xff\xff"
    rejected(raw.write(tmp_path / "f.mcap"), MID, "(message)", "foxglove.CompressedImage")


def test_jpeg_without_eoi(raw: RawRecording, tmp_path: Path) -> None:
    m = raw.on(LEFT)[3]
    set_image(m, S.decode_image_message(m.data, LEFT, 3).data[:-100])
    rejected(raw.write(tmp_path / "j.mcap"), LEFT, "data", "EOI (FFD9)")


def test_jpeg_with_markers_that_does_not_decode(raw: RawRecording, tmp_path: Path) -> None:
    junk = b"\xff\xd8" + np.random.default_rng(1).bytes(500) + b"\xff\xd9"
    set_image(raw.on(LEFT)[1], junk)
    rejected(raw.write(tmp_path / "j.mcap"), LEFT, "data", "must decode")


def test_png_bad_signature(calib3: RigCalibration, tmp_path: Path) -> None:
    raw = good_raw(calib3, fmt="png")
    m = raw.on(RIGHT)[0]
    data = bytearray(S.decode_image_message(m.data, RIGHT, 0).data)
    data[1:4] = b"JPG"
    set_image(m, bytes(data), fmt="png")
    rejected(raw.write(tmp_path / "p.mcap"), RIGHT, "data", "PNG signature")


def test_png_corrupt_body(calib3: RigCalibration, tmp_path: Path) -> None:
    raw = good_raw(calib3, fmt="png")
    m = raw.on(RIGHT)[2]
    data = bytearray(S.decode_image_message(m.data, RIGHT, 2).data)
    data[60:400] = b"\x00" * 340
    set_image(m, bytes(data), fmt="png")
    rejected(raw.write(tmp_path / "p.mcap"), RIGHT, "data", "must decode")


def test_image_size_differs_from_calibration(raw: RawRecording, tmp_path: Path) -> None:
    small = np.zeros((24, 32, 3), np.uint8)
    set_image(raw.on(LEFT)[2], encode(small))
    rejected(raw.write(tmp_path / "z.mcap"), LEFT, "data", "calibration's 64x48")


def test_first_violation_wins(raw: RawRecording, tmp_path: Path) -> None:
    """An undecodable image comes before a later per-message violation."""
    junk = b"\xff\xd8" + b"\x00" * 300 + b"\xff\xd9"
    set_image(raw.on(LEFT)[0], junk)
    set_image(raw.on(MID)[3], fmt="bmp")
    rejected(raw.write(tmp_path / "w.mcap"), LEFT, "data", "must decode")


def test_sample_mode_decodes_a_sample_but_checks_every_marker(calib2: RigCalibration,
                                                              tmp_path: Path) -> None:
    n = 60
    raw = good_raw(calib2, n_frames=n, n_imu=0)
    sample = set(np.linspace(0, n - 1, SAMPLE_FRAMES).round().astype(int).tolist())
    k = min(set(range(n)) - sample)
    junk = b"\xff\xd8" + b"\x00" * 300 + b"\xff\xd9"
    set_image(raw.on(RIGHT)[k], junk)
    p = raw.write(tmp_path / "s.mcap")
    s = validate_recording(p, decode="sample")
    assert s.decoded_images == 2 * len(sample) < 2 * n
    rejected(p, RIGHT, "data", "must decode", decode="all")
    set_image(raw.on(RIGHT)[k], junk[:-2])  # markers are checked on every image
    rejected(raw.write(tmp_path / "s2.mcap"), RIGHT, "data", "EOI", decode="sample")


def test_decode_mode_is_checked(raw: RawRecording, tmp_path: Path) -> None:
    with pytest.raises(ValueError):
        validate_recording(raw.write(tmp_path / "ok.mcap"), decode="some")


def test_fewer_than_two_frames(calib3: RigCalibration, tmp_path: Path) -> None:
    rejected(good_raw(calib3, n_frames=1).write(tmp_path / "one.mcap"), MID, "(topic)",
             "at least 2 rig frames")


# ---------------------------------------------------------------------------- IMU
def imu_payload(t: int) -> bytes:
    return json.dumps({"timestamp_ns": t, "angular_velocity": [0.1, 0.2, 0.3],
                       "linear_acceleration": [0.0, 0.0, 9.81]}).encode()


W3 = '"angular_velocity": [0.1, 0.2, 0.3]'
A3 = '"linear_acceleration": [0, 0, 9.81]'


@pytest.mark.parametrize("template, field, rule", [
    ('{"timestamp_ns": {t}, ', "(message)", "JSON objects"),
    ("[{t}, 1, 2]", "(message)", "JSON objects"),
    ("{" + W3 + ", " + A3 + "}", "timestamp_ns", "required field"),
    ('{"timestamp_ns": {t}, ' + A3 + "}", "angular_velocity", "required field"),
    ('{"timestamp_ns": {t}, ' + W3 + "}", "linear_acceleration", "required field"),
    ('{"timestamp_ns": {t}, "angular_velocity": [0.1, 0.2], ' + A3 + "}",
     "angular_velocity", "list of 3 numbers"),
    ('{"timestamp_ns": {t}, ' + W3 + ', "linear_acceleration": [0, 0, 9.8, 1]}',
     "linear_acceleration", "list of 3 numbers"),
    ('{"timestamp_ns": {t}, "angular_velocity": [0, "x", 1], ' + A3 + "}",
     "angular_velocity", "list of 3 numbers"),
    ('{"timestamp_ns": {t}, "angular_velocity": [0, NaN, 1], ' + A3 + "}",
     "angular_velocity", "finite"),
    ('{"timestamp_ns": {t}, ' + W3 + ', "linear_acceleration": [0, 0, Infinity]}',
     "linear_acceleration", "finite"),
    ('{"timestamp_ns": 1.5, ' + W3 + ", " + A3 + "}", "timestamp_ns", "integer"),
    ('{"timestamp_ns": "{t}", ' + W3 + ", " + A3 + "}", "timestamp_ns", "integer"),
    ('{"timestamp_ns": true, ' + W3 + ", " + A3 + "}", "timestamp_ns", "integer"),
])
def test_bad_imu_message(raw: RawRecording, tmp_path: Path, template: str, field: str,
                         rule: str) -> None:
    m = raw.on(IMU)[5]
    m.data = template.replace("{t}", str(m.log_time)).encode()
    rejected(raw.write(tmp_path / "i.mcap"), IMU, field, rule)


def test_imu_timestamp_differs_from_log_time(raw: RawRecording, tmp_path: Path) -> None:
    m = raw.on(IMU)[4]
    m.data = imu_payload(m.log_time + 5)
    rejected(raw.write(tmp_path / "i.mcap"), IMU, "timestamp_ns", "equal the message log_time")


def test_imu_unsorted(raw: RawRecording, tmp_path: Path) -> None:
    a, b = raw.on(IMU)[3:5]
    i, j = raw.messages.index(a), raw.messages.index(b)
    raw.messages[i], raw.messages[j] = b, a
    rejected(raw.write(tmp_path / "i.mcap"), IMU, "timestamp_ns", "sorted")


def test_imu_duplicate_timestamp(raw: RawRecording, tmp_path: Path) -> None:
    a, b = raw.on(IMU)[3:5]
    b.log_time = a.log_time
    b.data = imu_payload(a.log_time)
    rejected(raw.write(tmp_path / "i.mcap"), IMU, "timestamp_ns", "duplicate")


def test_imu_without_calibration_imu_block(raw: RawRecording, tmp_path: Path) -> None:
    raw.calibration = make_calibration(imu=False).to_json().encode()
    rejected(raw.write(tmp_path / "i.mcap"), IMU, "imu", "imu_from_rig")


# ---------------------------------------------------------------------------- valid variants
def test_absent_imu_is_valid(calib3: RigCalibration, tmp_path: Path,
                             write_recording: Callable[..., Path]) -> None:
    for p in (good_raw(calib3, n_imu=0).write(tmp_path / "raw.mcap"),
              write_recording(calib3, n_imu=0)):
        s = validate_recording(p)
        assert s.imu_samples == 0 and s.imu_rate_hz is None
        assert "imu      none" in s.text()


def test_rig_without_imu_block_and_topic_is_valid(write_recording: Callable[..., Path]) -> None:
    s = validate_recording(write_recording(make_calibration(imu=False), n_imu=0))
    assert s.imu_samples == 0


def test_two_camera_rig_is_valid(calib2: RigCalibration, tmp_path: Path,
                                 write_recording: Callable[..., Path]) -> None:
    s = validate_recording(write_recording(calib2))
    assert s.cameras == ["mid", "right"] and set(s.image_size) == {"mid", "right"}
    s = validate_recording(good_raw(calib2).write(tmp_path / "raw2.mcap"))
    assert s.cameras == ["mid", "right"]


def test_other_topics_are_ignored(raw: RawRecording, tmp_path: Path) -> None:
    raw.channels["/debug"] = RawChannel("", "", b"", "json")
    raw.messages.append(RawMessage("/debug", T0, 0, b'{"note": "hello"}'))
    assert validate_recording(raw.write(tmp_path / "extra.mcap")).num_frames == 4


def test_summary_of_a_valid_recording(calib3: RigCalibration, write_recording: Callable[...,
                                      Path]) -> None:
    p = write_recording(calib3, n_frames=6, n_imu=30, frame_ns=33_333_333, imu_ns=5_000_000)
    s = validate_recording(p)
    assert s.path == str(p) and s.device == "unit-test" and s.image_format == "jpeg"
    assert s.num_frames == 6 and s.fps == pytest.approx(30.0, rel=1e-6)
    assert s.duration_s == pytest.approx(5 * 33_333_333 / 1e9)
    assert s.imu_samples == 30 and s.imu_rate_hz == pytest.approx(200.0)
    assert s.image_size == {"mid": (64, 48), "left": (64, 48), "right": (64, 48)}
    assert s.file_size_bytes == p.stat().st_size and s.decoded_images == 18
    d = json.loads(json.dumps(s.to_dict()))
    assert d["image_size"]["left"] == [64, 48] and d["num_frames"] == 6
    text = s.text()
    assert "30.00 fps" in text and "200.0 Hz" in text and "unit-test" in text
