"""Deterministic object keys (DESIGN 3): everything of an episode lives under ``episodes/{id}/``.

- ``episodes/{id}/recording.mcap`` — the committed recording;
- ``episodes/{id}/{stage}/{input_hash}/...`` — a stage's artifacts, ``manifest.json`` written last;
- ``episodes/{id}/labels/...`` — the published label folder (DESIGN 4.4);
- ``uploads/{id}/parts/{n:06d}`` — upload parts until commit;
- ``inputs/{id}/{name}`` — user inputs sent with the upload (external detections).
"""

from __future__ import annotations

from megovista_core.stage import MANIFEST


def episode_prefix(episode_id: str) -> str:
    return f"episodes/{episode_id}/"


def recording_key(episode_id: str) -> str:
    return f"episodes/{episode_id}/recording.mcap"


def part_key(episode_id: str, number: int) -> str:
    return f"uploads/{episode_id}/parts/{number:06d}"


def parts_prefix(episode_id: str) -> str:
    return f"uploads/{episode_id}/"


def inputs_prefix(episode_id: str) -> str:
    return f"inputs/{episode_id}/"


def input_key(episode_id: str, name: str) -> str:
    return f"inputs/{episode_id}/{name}"


def artifact_prefix(episode_id: str, stage: str, input_hash: str) -> str:
    return f"episodes/{episode_id}/{stage}/{input_hash}/"


def manifest_key(artifact_prefix_: str) -> str:
    return artifact_prefix_ + MANIFEST


def labels_prefix(episode_id: str) -> str:
    return f"episodes/{episode_id}/labels/"


def check_key(key: str) -> str:
    """Refuse keys that could escape a folder store (absolute, ``..``, empty parts)."""
    parts = key.split("/")
    if not key or key.startswith("/") or any(p in ("", ".", "..") for p in parts[:-1]) \
            or parts[-1] in (".", ".."):
        raise ValueError(f"invalid object key {key!r}")
    return key
