"""Hand detections and tracks: the records, the external-detections file (DESIGN 4.2) and
``hands/tracks.jsonl`` (DESIGN 4.4).

A :class:`HandDetection` is one hand in one MID frame: box, score, handedness and 21
keypoints ``(u, v, confidence)`` in MID fisheye pixels, joint order of DESIGN 4.5. A
detection backend may add ``wearer_prob`` (an ego-aware detector's ownership output); the
tracker adds ``track``, ``owner`` and the final ``handedness``. External detections are
validated line by line: an :class:`~megovista_core.errors.InputError` names the line and the
field, and the file must hold exactly one line per MID frame, in order, with the recording's
MID timestamps.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Iterable, Sequence

import numpy as np
from numpy.typing import NDArray

from megovista_core.errors import InputError

NUM_KEYPOINTS = 21
TRACKS_FILE = "tracks.jsonl"  # the detect stage's output, published as hands/tracks.jsonl
HANDEDNESS = ("left", "right")
OWNERS = ("wearer", "other")
DETECTIONS_RULE = ('one JSON line per MID frame: {"timestamp_ns": int, "hands": [{"bbox": '
                   '[u0,v0,u1,v1], "score": s, "handedness": "left"|"right", "keypoints": '
                   '[[u,v,conf] x 21]}]} (DESIGN 4.2)')


@dataclass
class HandDetection:
    """One hand in one MID frame.

    Attributes:
        bbox: (4,) ``u0, v0, u1, v1``, MID pixels.
        score: detector confidence in [0, 1].
        handedness: ``left`` or ``right`` (per frame from a detector; per track after tracking).
        keypoints: (21, 3) ``u, v`` MID pixels and confidence in [0, 1], DESIGN 4.5 order.
        wearer_prob: an ego-aware detector's probability that the hand is the wearer's, or None.
        track: track id after tracking (-1 before).
        owner: ``wearer`` / ``other`` after ownership (None before).
        filled: True for a hand the tracker interpolated across a short detection gap.
    """

    bbox: NDArray[np.float64]
    score: float
    handedness: str
    keypoints: NDArray[np.float64]
    wearer_prob: float | None = None
    track: int = -1
    owner: str | None = None
    filled: bool = False

    def __post_init__(self) -> None:
        self.bbox = np.asarray(self.bbox, dtype=np.float64).reshape(4)
        self.keypoints = np.asarray(self.keypoints, dtype=np.float64).reshape(NUM_KEYPOINTS, 3)
        self.score = float(self.score)

    @property
    def wrist(self) -> NDArray[np.float64]:
        """(2,) wrist pixel."""
        return self.keypoints[0, :2]

    @property
    def diagonal(self) -> float:
        """Box diagonal, pixels."""
        return float(np.hypot(self.bbox[2] - self.bbox[0], self.bbox[3] - self.bbox[1]))

    def copy(self, **changes: Any) -> "HandDetection":
        return replace(self, bbox=self.bbox.copy(), keypoints=self.keypoints.copy(), **changes)

    def to_dict(self, with_tracking: bool = False) -> dict[str, Any]:
        """The JSON record (DESIGN 4.2; with ``track``/``owner``/``filled`` for 4.4)."""
        d: dict[str, Any] = {
            "bbox": [round(float(v), 2) for v in self.bbox],
            "score": round(float(self.score), 4),
            "handedness": self.handedness,
            "keypoints": [[round(float(u), 2), round(float(v), 2), round(float(c), 4)]
                          for u, v, c in self.keypoints],
        }
        if with_tracking:
            d["track"] = int(self.track)
            d["owner"] = self.owner
            if self.filled:
                d["filled"] = True
        return d


@dataclass
class FrameDetections:
    """The hands of one MID frame.

    Attributes:
        timestamp_ns: the MID frame's capture time, ns.
        hands: its detections.
    """

    timestamp_ns: int
    hands: list[HandDetection] = field(default_factory=list)

    def to_json(self, with_tracking: bool = False) -> str:
        return json.dumps({"timestamp_ns": int(self.timestamp_ns),
                           "hands": [h.to_dict(with_tracking) for h in self.hands]})


# --------------------------------------------------------------------------- validation
def _fail(path: str, line: int, fieldname: str, msg: str) -> InputError:
    return InputError(f"{path} line {line}: {msg}", topic=f"{path}:{line}", field=fieldname,
                      rule=DETECTIONS_RULE)


def _num(v: Any) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


def parse_hand(d: Any, path: str, line: int, index: int, tracked: bool = False) -> HandDetection:
    """Validate and parse one hand record.

    Args:
        d: the decoded JSON object.
        path, line, index: where it is (for the error message).
        tracked: also require ``track`` and ``owner`` (``hands/tracks.jsonl``).

    Raises:
        InputError: naming the line and the field (``hands[i].keypoints[j]`` etc.).
    """
    where = f"hands[{index}]"
    if not isinstance(d, dict):
        raise _fail(path, line, where, f"{where} must be an object")

    def need(key: str) -> Any:
        if key not in d:
            raise _fail(path, line, f"{where}.{key}", f"{where} has no '{key}'")
        return d[key]

    # Each field is checked as it is read, in the record's order: the error names the first bad one.
    bbox = need("bbox")
    if not isinstance(bbox, list) or len(bbox) != 4 or not all(_num(v) for v in bbox):
        raise _fail(path, line, f"{where}.bbox", "bbox must be 4 finite numbers [u0, v0, u1, v1]")
    if not (bbox[2] >= bbox[0] and bbox[3] >= bbox[1]):
        raise _fail(path, line, f"{where}.bbox", "bbox must have u1 >= u0 and v1 >= v0")
    score = need("score")
    if not _num(score) or not 0.0 <= score <= 1.0:
        raise _fail(path, line, f"{where}.score", "score must be a number in [0, 1]")
    hd = need("handedness")
    if hd not in HANDEDNESS:
        raise _fail(path, line, f"{where}.handedness", f"handedness must be 'left' or 'right', got {hd!r}")
    kp = need("keypoints")
    if not isinstance(kp, list) or len(kp) != NUM_KEYPOINTS:
        raise _fail(path, line, f"{where}.keypoints", f"keypoints must be a list of {NUM_KEYPOINTS} [u, v, conf]")
    for j, k in enumerate(kp):
        if not isinstance(k, list) or len(k) != 3 or not all(_num(v) for v in k):
            raise _fail(path, line, f"{where}.keypoints[{j}]", f"keypoint {j} must be 3 finite numbers [u, v, conf]")
        if not 0.0 <= k[2] <= 1.0:
            raise _fail(path, line, f"{where}.keypoints[{j}]", f"keypoint {j} confidence must be in [0, 1]")
    # Any ownership a file claims ("owner", "wearer_prob", ...) is ignored: deciding it is the
    # pipeline's job (DESIGN 4.2), so it never enters from the input.
    h = HandDetection(np.asarray(bbox, float), float(score), hd, np.asarray(kp, float))
    if tracked:
        if not isinstance(d.get("track"), int) or isinstance(d.get("track"), bool):
            raise _fail(path, line, f"{where}.track", "track must be an integer")
        if d.get("owner") not in OWNERS:
            raise _fail(path, line, f"{where}.owner", "owner must be 'wearer' or 'other'")
        h.track = int(d["track"])
        h.owner = str(d["owner"])
        h.filled = bool(d.get("filled", False))
    return h


def parse_lines(lines: Iterable[str], path: str, frame_timestamps_ns: Sequence[int] | NDArray[np.int64],
                tracked: bool = False) -> list[FrameDetections]:
    """Validate a detections (or tracks) file against the recording's MID frames.

    Args:
        lines: the file's lines.
        path: its name, for messages.
        frame_timestamps_ns: (F,) the recording's MID frame timestamps, ns.
        tracked: the file is ``hands/tracks.jsonl`` (``track`` and ``owner`` required).

    Returns:
        (F,) frames, in the recording's order.

    Raises:
        InputError: naming the line and field; also a missing, extra, duplicated or
        misordered frame.
    """
    frames = np.asarray(frame_timestamps_ns, dtype=np.int64).reshape(-1)
    out: list[FrameDetections] = []
    n = 0
    for lineno, text in enumerate(lines, 1):
        if not text.strip():
            continue
        try:
            d = json.loads(text)
        except ValueError as e:
            raise _fail(path, lineno, "(line)", f"not JSON: {e}") from None
        if not isinstance(d, dict):
            raise _fail(path, lineno, "(line)", "each line must be a JSON object")
        ts = d.get("timestamp_ns")
        if not isinstance(ts, int) or isinstance(ts, bool):
            raise _fail(path, lineno, "timestamp_ns", "timestamp_ns must be an integer (ns)")
        if n >= len(frames):
            raise _fail(path, lineno, "timestamp_ns",
                        f"more lines than the recording's {len(frames)} MID frames")
        if ts != int(frames[n]):
            hit = np.nonzero(frames == ts)[0]
            what = (f"is MID frame {int(hit[0])}, expected frame {n} ({int(frames[n])})" if len(hit)
                    else f"matches no MID frame (expected {int(frames[n])} for frame {n})")
            raise _fail(path, lineno, "timestamp_ns", f"timestamp_ns {ts} {what}")
        hands = d.get("hands")
        if not isinstance(hands, list):
            raise _fail(path, lineno, "hands", "hands must be a list (empty when no hand is seen)")
        out.append(FrameDetections(ts, [parse_hand(h, path, lineno, i, tracked) for i, h in enumerate(hands)]))
        n += 1
    if n != len(frames):
        raise InputError(f"{path}: {n} lines for {len(frames)} MID frames; the first missing frame is "
                         f"{n} ({int(frames[n])})", topic=path, field="timestamp_ns", rule=DETECTIONS_RULE)
    return out


def read_detections(path: str | Path, frame_timestamps_ns: Sequence[int] | NDArray[np.int64]) -> list[FrameDetections]:
    """Read and validate external detections (DESIGN 4.2) for a recording's MID frames.

    Raises:
        InputError: see :func:`parse_lines`; an unreadable file.
    """
    p = Path(path)
    try:
        with open(p) as f:
            return parse_lines(f, str(p), frame_timestamps_ns)
    except OSError as e:
        raise InputError(f"cannot read detections {p}: {e}", topic=str(p)) from None
    except UnicodeDecodeError as e:
        raise InputError(f"{p} is not UTF-8 text: {e}", topic=str(p), rule=DETECTIONS_RULE) from None


def read_tracks(path: str | Path, frame_timestamps_ns: Sequence[int] | NDArray[np.int64] | None = None) -> list[FrameDetections]:
    """Read the detect stage's ``tracks.jsonl`` (DESIGN 4.4; every hand with ``track`` and
    ``owner``), the one parser of that file (the ``mano`` and ``depth`` stages read it here).

    Args:
        path: the file.
        frame_timestamps_ns: the MID frames to check against (one line per frame, in order);
            None takes the file's own timestamps.

    Raises:
        InputError: a malformed file (the line and field named, as :func:`parse_lines`).
    """
    p = Path(path)
    with open(p) as f:
        lines = f.readlines()
    if frame_timestamps_ns is None:
        # The file's own frames; a line without a readable timestamp is left for
        # parse_lines to report (it stops there, so the frames before it stay aligned).
        ts = []
        for text in lines:
            if text.strip():
                try:
                    t = json.loads(text)["timestamp_ns"]
                except (ValueError, KeyError, TypeError):
                    break
                if not isinstance(t, int) or isinstance(t, bool):
                    break
                ts.append(t)
        frame_timestamps_ns = ts
    return parse_lines(lines, str(p), frame_timestamps_ns, tracked=True)


def tracks_by_timestamp(frames: Sequence[FrameDetections]) -> dict[int, list[HandDetection]]:
    """The tracked hands of :func:`read_tracks` keyed by frame timestamp (ns)."""
    out: dict[int, list[HandDetection]] = {}
    for fr in frames:
        out.setdefault(int(fr.timestamp_ns), []).extend(fr.hands)
    return out


def write_frames(path: str | Path, frames: Sequence[FrameDetections], with_tracking: bool) -> None:
    """Write one JSON line per frame: detections (DESIGN 4.2), or with tracking the
    ``tracks.jsonl`` of DESIGN 4.4 (the one writer of that file)."""
    with open(path, "w") as f:
        for fr in frames:
            f.write(fr.to_json(with_tracking) + "\n")


__all__ = ["DETECTIONS_RULE", "FrameDetections", "HANDEDNESS", "HandDetection", "NUM_KEYPOINTS",
           "OWNERS", "TRACKS_FILE", "parse_hand", "parse_lines", "read_detections", "read_tracks",
           "tracks_by_timestamp", "write_frames"]
