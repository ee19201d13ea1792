"""The recording contract of DESIGN 4.1: MCAP writer, reader and validator."""

from megovista_core.recording.reader import ImuData, Recording, RigFrame
from megovista_core.recording.schema import (CAMERA_TOPICS, FORMAT_VERSION, IMU_SCHEMA_NAME,
                                             IMU_TOPIC, METADATA_NAME)
from megovista_core.recording.validate import ValidationSummary, validate_recording
from megovista_core.recording.writer import RecordingWriter

__all__ = ["CAMERA_TOPICS", "FORMAT_VERSION", "IMU_SCHEMA_NAME", "IMU_TOPIC", "METADATA_NAME",
           "ImuData", "Recording", "RecordingWriter", "RigFrame", "ValidationSummary",
           "validate_recording"]
