"""The recording contract of DESIGN 4.1 on the wire: names, schemas and message codecs.

Everything the writer, the reader and the validator must agree on lives here: topic names,
schema names and encodings, the IMU JSON schema and the per-message codecs (one IMU message,
the magic bytes of one encoded image). Codec failures raise
:class:`~megovista_core.errors.InputError` naming the topic, the field and the rule.
"""

from __future__ import annotations

import json
import math
from typing import Any

from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
from mcap_protobuf.schema import build_file_descriptor_set

from megovista_core.errors import InputError

CAMERA_TOPICS: dict[str, str] = {"mid": "/cam/mid", "left": "/cam/left", "right": "/cam/right"}
TOPIC_CAMERAS: dict[str, str] = {t: n for n, t in CAMERA_TOPICS.items()}
IMU_TOPIC = "/imu"
IMU_SCHEMA_NAME = "megovista.Imu"
METADATA_NAME = "megovista.recording"
FORMAT_VERSION = "1"

IMAGE_SCHEMA_NAME = "foxglove.CompressedImage"
IMAGE_SCHEMA_ENCODING = "protobuf"
IMAGE_MESSAGE_ENCODING = "protobuf"
IMU_SCHEMA_ENCODING = "jsonschema"
IMU_MESSAGE_ENCODING = "json"
IMAGE_FORMATS = ("jpeg", "png")

CALIBRATION_ATTACHMENT = "calibration.json"
CALIBRATION_MEDIA_TYPE = "application/json"

IMU_JSON_SCHEMA: dict[str, Any] = {
    "$schema": "https://json-schema.org/draft/2020-12/schema",
    "$id": "megovista.Imu",
    "title": "megovista.Imu",
    "description": "One IMU sample in the IMU frame (DESIGN 4.1). A resting IMU reads "
                   "+9.81 m/s^2 along its up axis.",
    "type": "object",
    "properties": {
        "timestamp_ns": {"type": "integer", "minimum": 0,
                         "description": "sample time, ns, IMU clock; equals the message log_time"},
        "angular_velocity": {"type": "array", "items": {"type": "number"},
                             "minItems": 3, "maxItems": 3, "description": "[x, y, z], rad/s"},
        "linear_acceleration": {"type": "array", "items": {"type": "number"},
                                "minItems": 3, "maxItems": 3, "description": "[x, y, z], m/s^2"},
    },
    "required": ["timestamp_ns", "angular_velocity", "linear_acceleration"],
}

_JPEG_SOI = b"\xff\xd8"
_JPEG_EOI = b"\xff\xd9"
_PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
_PNG_IEND = b"\x00\x00\x00\x00IEND\xaeB`\x82"


def image_schema_data() -> bytes:
    """The ``foxglove.CompressedImage`` schema: a serialised protobuf ``FileDescriptorSet``."""
    return build_file_descriptor_set(CompressedImage).SerializeToString()


def imu_schema_data() -> bytes:
    """The ``megovista.Imu`` JSON schema, UTF-8 JSON."""
    return json.dumps(IMU_JSON_SCHEMA, indent=1, sort_keys=True).encode()


# ----------------------------------------------------------------------------- images
def encode_image_message(timestamp_ns: int, frame_id: str, data: bytes, fmt: str) -> bytes:
    """Serialise one ``foxglove.CompressedImage``.

    Args:
        timestamp_ns: capture time, ns (also the MCAP ``log_time``).
        frame_id: the camera name.
        data: encoded image bytes.
        fmt: ``jpeg`` or ``png``.
    """
    msg = CompressedImage(frame_id=frame_id, data=data, format=fmt)
    msg.timestamp.seconds, msg.timestamp.nanos = divmod(int(timestamp_ns), 1_000_000_000)
    return msg.SerializeToString()


def decode_image_message(data: bytes, topic: str, sequence: int) -> CompressedImage:
    """Parse one ``foxglove.CompressedImage``.

    Raises:
        InputError: the bytes are not a CompressedImage.
    """
    try:
        return CompressedImage.FromString(data)
    except Exception as e:  # protobuf raises DecodeError, and others on garbage
        raise InputError(f"image {sequence} on {topic} is not a foxglove.CompressedImage: {e}",
                         topic=topic, field="(message)",
                         rule="messages must be serialised foxglove.CompressedImage") from None


def image_timestamp_ns(msg: CompressedImage) -> int:
    """``CompressedImage.timestamp`` in ns."""
    return int(msg.timestamp.seconds) * 1_000_000_000 + int(msg.timestamp.nanos)


def check_image_format(fmt: str, topic: str, sequence: int) -> None:
    """Raise unless ``fmt`` is one of :data:`IMAGE_FORMATS`."""
    if fmt not in IMAGE_FORMATS:
        raise InputError(f"image {sequence} on {topic} has format {fmt!r}", topic=topic,
                         field="format", rule="format must be 'jpeg' or 'png'")


def check_image_markers(data: bytes, fmt: str, topic: str, sequence: int) -> None:
    """Check the magic bytes of an encoded image (cheap; no decoding).

    JPEG must start with SOI ``FFD8`` and end with EOI ``FFD9`` (trailing zero padding is
    tolerated); PNG must start with the PNG signature and end with the ``IEND`` chunk.

    Raises:
        InputError: on ``topic``, field ``data``.
    """
    if fmt == "jpeg":
        ok = data[:2] == _JPEG_SOI and (data[-2:] == _JPEG_EOI
                                        or data.rstrip(b"\x00")[-2:] == _JPEG_EOI)
        rule = "jpeg data must start with SOI (FFD8) and end with EOI (FFD9)"
    else:
        ok = data[:8] == _PNG_SIGNATURE and data[-12:] == _PNG_IEND
        rule = "png data must start with the PNG signature and end with IEND"
    if not ok or len(data) < 16:
        raise InputError(f"image {sequence} on {topic} is not a complete {fmt} "
                         f"({len(data)} bytes)", topic=topic, field="data", rule=rule)


# ----------------------------------------------------------------------------- IMU
def encode_imu_message(timestamp_ns: int, angular_velocity: Any, linear_acceleration: Any) -> bytes:
    """Serialise one IMU sample as JSON (floats round-trip exactly).

    Args:
        timestamp_ns: sample time, ns.
        angular_velocity: (3,) rad/s.
        linear_acceleration: (3,) m/s².
    """
    return json.dumps({"timestamp_ns": int(timestamp_ns),
                       "angular_velocity": [float(v) for v in angular_velocity],
                       "linear_acceleration": [float(v) for v in linear_acceleration]},
                      separators=(",", ":")).encode()


def decode_imu_message(data: bytes, topic: str = IMU_TOPIC,
                       index: int | None = None) -> tuple[int, list[float], list[float]]:
    """Parse and check one IMU message.

    Args:
        data: the message bytes (JSON).
        topic: for error messages.
        index: the message's position on the topic, for error messages.

    Returns:
        ``(timestamp_ns, angular_velocity (3,), linear_acceleration (3,))``.

    Raises:
        InputError: bad JSON, a missing field, a wrong type or length, a non-finite value.
    """
    where = f"IMU message {index} on {topic}" if index is not None else f"IMU message on {topic}"
    try:
        d = json.loads(data)
    except (ValueError, UnicodeDecodeError) as e:
        raise InputError(f"{where} is not valid JSON: {e}", topic=topic, field="(message)",
                         rule="messages must be JSON objects (megovista.Imu)") from None
    if not isinstance(d, dict):
        raise InputError(f"{where} is not a JSON object", topic=topic, field="(message)",
                         rule="messages must be JSON objects (megovista.Imu)")
    for key in IMU_JSON_SCHEMA["required"]:
        if key not in d:
            raise InputError(f"{where} has no {key!r}", topic=topic, field=key,
                             rule="required field missing")
    t = d["timestamp_ns"]
    if not isinstance(t, int) or isinstance(t, bool) or t < 0:
        raise InputError(f"{where} has timestamp_ns {t!r}", topic=topic, field="timestamp_ns",
                         rule="timestamp_ns must be a non-negative integer (ns)")
    vecs = []
    for key in ("angular_velocity", "linear_acceleration"):
        v = d[key]
        if (not isinstance(v, list) or len(v) != 3
                or not all(isinstance(x, (int, float)) and not isinstance(x, bool) for x in v)):
            raise InputError(f"{where} has {key} {v!r}", topic=topic, field=key,
                             rule=f"{key} must be a list of 3 numbers")
        if not all(math.isfinite(x) for x in v):
            raise InputError(f"{where} has non-finite {key} {v!r}", topic=topic, field=key,
                             rule=f"{key} values must be finite")
        vecs.append([float(x) for x in v])
    return t, vecs[0], vecs[1]
