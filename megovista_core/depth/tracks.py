"""Reading the detect stage's ``tracks.jsonl`` (DESIGN 4.2 + 4.4) for the depth stage.

One JSON line per MID frame: ``{"timestamp_ns": int, "hands": [{"bbox": [u0, v0, u1, v1],
"score": s, "handedness": "left"|"right", "keypoints": [[u, v, conf] × 21], "track": int,
"owner": "wearer"|"other"}]}``. Only what depth needs is checked and kept.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path

from megovista_core.errors import InputError

TRACKS_FILE = "tracks.jsonl"


@dataclass(frozen=True)
class TrackedHand:
    """One tracked hand in one frame.

    Attributes:
        track: track id.
        bbox: ``(u0, v0, u1, v1)`` MID fisheye pixels.
        wrist: ``(u, v)`` MID pixel of keypoint 0, or None when the line has no keypoints.
        owner: ``wearer`` or ``other`` (as the detect stage decided; ``""`` if absent).
        handedness: ``left``, ``right`` (``""`` if absent).
    """

    track: int
    bbox: tuple[float, float, float, float]
    wrist: tuple[float, float] | None
    owner: str = ""
    handedness: str = ""


def _number(v: object) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(float(v))


def read_tracks(path: str | Path) -> dict[int, list[TrackedHand]]:
    """Tracked hands by frame timestamp.

    Args:
        path: the ``tracks.jsonl`` file.

    Returns:
        timestamp_ns -> hands of that frame (lines with no hands included, as empty lists).

    Raises:
        InputError: a line that is not JSON or lacks a valid ``timestamp_ns``, ``bbox`` or
            ``track`` (naming the file, the line and the field).
    """
    path = Path(path)
    out: dict[int, list[TrackedHand]] = {}
    with open(path) as f:
        for no, line in enumerate(f, 1):
            if not line.strip():
                continue

            def bad(fieldname: str, rule: str, no: int = no) -> InputError:
                return InputError(f"{path.name} line {no}: bad {fieldname}", topic=str(path),
                                  field=f"line {no}.{fieldname}", rule=rule)

            try:
                d = json.loads(line)
            except ValueError:
                raise bad("(line)", "each line is one JSON object") from None
            ts = d.get("timestamp_ns") if isinstance(d, dict) else None
            if not isinstance(ts, int) or isinstance(ts, bool):
                raise bad("timestamp_ns", "an integer, nanoseconds")
            hands_in = d.get("hands", [])
            if not isinstance(hands_in, list):
                raise bad("hands", "a list of hands")
            hands = out.setdefault(ts, [])
            for i, h in enumerate(hands_in):
                if not isinstance(h, dict):
                    raise bad(f"hands[{i}]", "a hand object")
                bbox = h.get("bbox")
                if not (isinstance(bbox, list) and len(bbox) == 4 and all(_number(v) for v in bbox)):
                    raise bad(f"hands[{i}].bbox", "[u0, v0, u1, v1], finite pixels")
                track = h.get("track")
                if not isinstance(track, int) or isinstance(track, bool):
                    raise bad(f"hands[{i}].track", "an integer track id")
                kp = h.get("keypoints")
                wrist = None
                if isinstance(kp, list) and kp and isinstance(kp[0], list) and len(kp[0]) >= 2 \
                        and _number(kp[0][0]) and _number(kp[0][1]):
                    wrist = (float(kp[0][0]), float(kp[0][1]))
                hands.append(TrackedHand(track, tuple(float(v) for v in bbox), wrist,  # type: ignore[arg-type]
                                         str(h.get("owner", "")), str(h.get("handedness", ""))))
    return out


def write_tracks(path: str | Path, frames: list[tuple[int, list[dict]]]) -> None:
    """Write a ``tracks.jsonl`` (tests and tools): ``(timestamp_ns, hands)`` per line."""
    with open(path, "w") as f:
        for ts, hands in frames:
            f.write(json.dumps({"timestamp_ns": int(ts), "hands": hands}) + "\n")
