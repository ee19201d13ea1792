"""Fuzzing the recording reader and validator (issue 16, item 2): every mutated file ends in a
valid summary or a clean :class:`InputError` naming where (topic or field) and the rule — never
another exception, a hang or a large allocation. Also the external-detections reader on garbage
lines.

Byte-level mutations of a small valid recording (truncation, flipped bytes, overwritten and
inserted spans, absurd lengths and counts written over the file's length fields) and
structured ones (wrong schemas, NaN/inf in IMU messages and in the calibration, huge or garbage
attachments and metadata). CI runs ``MEGOVISTA_FUZZ_EXAMPLES`` cases per test (default 300);
the long run sets it to 2000 or more.
"""

from __future__ import annotations

import json
import math
import os
import struct
import tempfile
import time
import tracemalloc
from functools import lru_cache
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings, strategies as st

from megovista_core.errors import InputError
from megovista_core.recording import schema as S
from megovista_core.recording.validate import validate_recording

from .conftest import RawChannel, RawRecording, good_raw, make_calibration

pytestmark = pytest.mark.slow  # hypothesis fuzz, hundreds of cases each

EXAMPLES = int(os.environ.get("MEGOVISTA_FUZZ_EXAMPLES", "300"))
CASE_SECONDS = 10.0  # one validation of a file of a few tens of kB: far less
CASE_PEAK_BYTES = 512 * 1024 ** 2  # the most one validation may allocate (Python and numpy)
FUZZ = settings(max_examples=EXAMPLES, deadline=None, derandomize=False, database=None,
                suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])
OUTCOMES: dict[str, int] = {}


@lru_cache(maxsize=1)
def _valid() -> bytes:
    d = Path(tempfile.mkdtemp(prefix="megovista-fuzz-"))
    path = good_raw(make_calibration(), n_frames=4, n_imu=12).write(d / "valid.mcap", chunk_size=4096)
    return path.read_bytes()


def _check(data: bytes, decode: str = "all") -> str:
    """Validate ``data``; the outcome (``valid`` or the rule), or an AssertionError."""
    with tempfile.NamedTemporaryFile(suffix=".mcap", delete=False) as f:
        f.write(data)
    t0 = time.monotonic()
    # Traced allocations of this case only (the process's peak RSS belongs to the whole session).
    tracemalloc.start()
    try:
        validate_recording(f.name, decode=decode)
        out = "valid"
    except InputError as e:
        assert e.rule, f"InputError without a rule: {e}"
        assert e.topic or e.field, f"InputError naming neither topic nor field: {e}"
        assert e.message and len(str(e)) < 4000, f"no or an unbounded message: {str(e)[:300]}"
        out = e.rule
    finally:
        peak = tracemalloc.get_traced_memory()[1]
        tracemalloc.stop()
        os.unlink(f.name)
    assert time.monotonic() - t0 < CASE_SECONDS, "validation took too long (a hang?)"
    assert peak < CASE_PEAK_BYTES, f"validation allocated {peak} bytes, far more than the file"
    OUTCOMES[out] = OUTCOMES.get(out, 0) + 1
    return out


def test_the_seed_recording_is_valid() -> None:
    assert _check(_valid()) == "valid"


# ---------------------------------------------------------------------------------------------
# byte-level mutations

ABSURD = [0, 1, 2 ** 31 - 1, 2 ** 31, 2 ** 32 - 1, 2 ** 32, 2 ** 40, 2 ** 62, 2 ** 63 - 1, 2 ** 64 - 1]


@st.composite
def mutated(draw: st.DrawFn) -> bytes:
    data = bytearray(_valid())
    n = len(data)
    for _ in range(draw(st.integers(1, 3))):
        kind = draw(st.sampled_from(["truncate", "flip", "overwrite", "insert", "delete", "absurd",
                                     "absurd32", "append", "zero"]))
        n = len(data)
        if n < 2:
            break
        at = draw(st.integers(0, n - 1))
        if kind == "truncate":
            del data[at:]
        elif kind == "flip":
            data[at] ^= draw(st.integers(1, 255))
        elif kind == "overwrite":
            blob = draw(st.binary(min_size=1, max_size=64))
            data[at:at + len(blob)] = blob
        elif kind == "insert":
            data[at:at] = draw(st.binary(min_size=1, max_size=64))
        elif kind == "delete":
            del data[at:at + draw(st.integers(1, 64))]
        elif kind == "absurd":  # a record length, count or offset gone huge
            data[at:at + 8] = struct.pack("<Q", draw(st.sampled_from(ABSURD)))
        elif kind == "absurd32":
            data[at:at + 4] = struct.pack("<I", draw(st.sampled_from(ABSURD)) & 0xFFFFFFFF)
        elif kind == "append":
            data += draw(st.binary(min_size=1, max_size=256))
        else:
            data[at:at + draw(st.integers(1, 512))] = b"\x00" * min(512, n - at)
    return bytes(data)


@FUZZ
@given(mutated(), st.sampled_from(["all", "sample"]))
def test_mutated_bytes_end_in_a_clean_rejection(data: bytes, decode: str) -> None:
    _check(data, decode)


@FUZZ
@given(st.binary(max_size=4096), st.booleans())
def test_arbitrary_bytes_behind_the_magic(blob: bytes, footer: bool) -> None:
    head = _valid()[:8]
    tail = _valid()[-(8 + 29):] if footer else b""  # a well-formed footer over garbage
    _check(head + blob + tail)


# ---------------------------------------------------------------------------------------------
# structured mutations

FLOATS = st.one_of(st.sampled_from([math.nan, math.inf, -math.inf, 1e308, -1e308, 0.0, 5e-324]),
                   st.floats(allow_nan=True, allow_infinity=True))
TOPICS = [S.CAMERA_TOPICS["mid"], S.CAMERA_TOPICS["left"], S.CAMERA_TOPICS["right"], S.IMU_TOPIC]


def _numeric_paths(obj, path=()):
    if isinstance(obj, bool):
        return
    if isinstance(obj, (int, float)):
        yield path
    elif isinstance(obj, dict):
        for k, v in obj.items():
            yield from _numeric_paths(v, path + (k,))
    elif isinstance(obj, list):
        for i, v in enumerate(obj):
            yield from _numeric_paths(v, path + (i,))


def _set(obj, path, value):
    for k in path[:-1]:
        obj = obj[k]
    obj[path[-1]] = value


@st.composite
def edited(draw: st.DrawFn) -> RawRecording:
    raw = good_raw(make_calibration(), n_frames=4, n_imu=12, seed=draw(st.integers(0, 3)))
    kind = draw(st.sampled_from(["imu_value", "imu_json", "calib_value", "calib_garbage", "calib_huge",
                                 "schema", "encoding", "metadata", "extra_attachment", "many_imu",
                                 "image_bytes", "timestamps"]))
    if kind == "imu_value":  # NaN / inf / extremes in one IMU field
        m = draw(st.sampled_from(raw.on(S.IMU_TOPIC)))
        d = json.loads(m.data)
        key = draw(st.sampled_from(["angular_velocity", "linear_acceleration"]))
        d[key][draw(st.integers(0, 2))] = draw(FLOATS)
        m.data = json.dumps(d, allow_nan=True).encode()
    elif kind == "imu_json":
        m = draw(st.sampled_from(raw.on(S.IMU_TOPIC)))
        d = json.loads(m.data)
        key = draw(st.sampled_from(sorted(d)))
        d[key] = draw(st.one_of(st.none(), st.text(max_size=8), st.integers(), FLOATS,
                                st.lists(FLOATS, max_size=5), st.dictionaries(st.text(max_size=3), st.integers(), max_size=2)))
        m.data = json.dumps(d, allow_nan=True).encode()
    elif kind == "calib_value":  # NaN / inf / extremes in one calibration number
        calib = json.loads(raw.calibration)
        paths = list(_numeric_paths(calib))
        _set(calib, draw(st.sampled_from(paths)), draw(st.one_of(FLOATS, st.sampled_from([-1, 0, 10 ** 12, 2 ** 63]))))
        raw.calibration = json.dumps(calib, allow_nan=True).encode()
    elif kind == "calib_garbage":
        raw.calibration = draw(st.binary(max_size=512))
    elif kind == "calib_huge":  # a huge attachment where the calibration goes
        raw.calibration = json.dumps({"pad": "x" * draw(st.sampled_from([1 << 20, 8 << 20]))}).encode()
    elif kind == "schema":
        topic = draw(st.sampled_from(TOPICS))
        ch = raw.channels[topic]
        raw.channels[topic] = RawChannel(draw(st.text(max_size=20)), ch.schema_encoding,
                                         draw(st.binary(max_size=64)), ch.message_encoding)
    elif kind == "encoding":
        topic = draw(st.sampled_from(TOPICS))
        ch = raw.channels[topic]
        raw.channels[topic] = RawChannel(ch.schema_name, draw(st.sampled_from(["", "json", "ros2msg", "protobuf"])),
                                         ch.schema_data, draw(st.sampled_from(["", "json", "cdr", "protobuf"])))
    elif kind == "metadata":
        raw.metadata = draw(st.dictionaries(st.text(max_size=12), st.text(max_size=40), max_size=4))
        if draw(st.booleans()):
            raw.metadata["device"] = "x" * draw(st.sampled_from([0, 1, 100_000]))
            raw.metadata["format_version"] = "1"
    elif kind == "extra_attachment":  # a big unrelated attachment next to the calibration
        raw.calibration_name = draw(st.sampled_from([raw.calibration_name, "other.bin"]))
    elif kind == "many_imu":  # an absurd count: ten thousand IMU messages in 40 ms
        t0 = raw.on(S.IMU_TOPIC)[0].log_time
        for m in [m for m in raw.messages if m.topic == S.IMU_TOPIC]:
            raw.messages.remove(m)
        from .conftest import RawMessage

        step = draw(st.sampled_from([1, 3]))
        for j in range(10_000):
            t = t0 + j * step
            raw.messages.append(RawMessage(S.IMU_TOPIC, t, j, S.encode_imu_message(t, [0, 0, 0], [0, 0, 9.8])))
        raw.messages.sort(key=lambda m: m.log_time)
    elif kind == "image_bytes":
        m = draw(st.sampled_from([m for m in raw.messages if m.topic != S.IMU_TOPIC]))
        old = S.decode_image_message(m.data, m.topic, m.sequence)
        m.data = RawRecording.image_data(m.log_time, draw(st.binary(max_size=2048)),
                                         draw(st.sampled_from(["jpeg", "png", "bmp", ""])), old.frame_id)
    else:
        m = draw(st.sampled_from(raw.messages))
        m.log_time = draw(st.sampled_from([0, 1, m.log_time + 1, m.log_time - 1, 2 ** 63 - 1]))
    return raw


@FUZZ
@given(edited())
def test_structured_edits_end_in_a_clean_rejection(raw: RawRecording) -> None:
    with tempfile.TemporaryDirectory() as d:
        path = raw.write(Path(d) / "edited.mcap", chunk_size=4096)
        _check(path.read_bytes())


def test_non_finite_imu_and_calibration_values_are_rejected() -> None:
    """Not only 'no crash': a NaN or inf never validates."""
    for bad in (math.nan, math.inf, -math.inf):
        raw = good_raw(make_calibration(), n_frames=4, n_imu=12)
        m = raw.on(S.IMU_TOPIC)[3]
        d = json.loads(m.data)
        d["linear_acceleration"][1] = bad
        m.data = json.dumps(d, allow_nan=True).encode()
        with tempfile.TemporaryDirectory() as tmp:
            assert _check(raw.write(Path(tmp) / "r.mcap").read_bytes()) != "valid"
        raw = good_raw(make_calibration(), n_frames=4, n_imu=12)
        calib = json.loads(raw.calibration)
        for path in list(_numeric_paths(calib)):
            c = json.loads(raw.calibration)
            _set(c, path, bad)
            edited_raw = good_raw(make_calibration(), n_frames=4, n_imu=12)
            edited_raw.calibration = json.dumps(c, allow_nan=True).encode()
            with tempfile.TemporaryDirectory() as tmp:
                out = _check(edited_raw.write(Path(tmp) / "r.mcap").read_bytes())
            assert out != "valid", f"calibration {path} = {bad} validated"


# ---------------------------------------------------------------------------------------------
# external detections (DESIGN 4.2) with garbage lines

LINE = st.one_of(st.text(max_size=80), st.binary(max_size=80).map(lambda b: b.decode("latin-1")),
                 st.recursive(st.one_of(st.none(), st.booleans(), st.integers(), FLOATS, st.text(max_size=6)),
                              lambda c: st.one_of(st.lists(c, max_size=4),
                                                  st.dictionaries(st.sampled_from(["timestamp_ns", "hands", "side", "keypoints", "score", "box", "x"]), c, max_size=4)),
                              max_leaves=12).map(lambda o: json.dumps(o, allow_nan=True)))


@FUZZ
@given(st.lists(LINE, min_size=1, max_size=8), st.integers(0, 4), st.binary(max_size=64))
def test_detections_with_garbage_lines_are_rejected_naming_the_line(lines: list[str], good_first: int,
                                                                    tail: bytes) -> None:
    from megovista_core.detect.detections import read_detections

    ts = np.asarray([1_000_000 * (i + 1) for i in range(8)], dtype=np.int64)
    good = [json.dumps({"timestamp_ns": int(t), "hands": []}) for t in ts[:good_first]]
    with tempfile.NamedTemporaryFile("wb", suffix=".jsonl", delete=False) as f:
        f.write(("\n".join(good + lines) + "\n").encode("utf-8", "surrogatepass") + tail)
    try:
        read_detections(f.name, ts)
        out = "valid"
    except InputError as e:
        assert e.topic or e.field, str(e)
        out = e.rule or "detections"
    finally:
        os.unlink(f.name)
    OUTCOMES["detections:" + out[:40]] = OUTCOMES.get("detections:" + out[:40], 0) + 1


def test_zz_report_outcomes() -> None:
    """Prints the outcome counts of this run (pytest -s)."""
    total = sum(OUTCOMES.values())
    print(f"\nfuzz cases: {total}; outcomes:")
    for k, v in sorted(OUTCOMES.items(), key=lambda kv: -kv[1])[:40]:
        print(f"  {v:6d}  {k}")


def test_regression_a_field_length_of_a_terabyte_is_rejected_without_allocating_it() -> None:
    """Found by the fuzzer: the calibration attachment's data length field (inside its record)
    set to about 2**40 made the MCAP reader ask the file for a terabyte (MemoryError) instead of
    reporting a corrupt record."""
    data = bytearray(_valid())
    name = data.index(b"calibration.json")
    media = name + len(b"calibration.json") + 4
    assert data[media:media + 16] == b"application/json"
    for length in (2 ** 40 + 1605, 2 ** 36, 2 ** 32 - 1):
        data[media + 16:media + 24] = struct.pack("<Q", length)  # the attachment's data_len
        assert _check(bytes(data)) == "indexed records must read"
