"""Detector failures the simulator can plant in its stand-in detections (DESIGN 4.6).

A real hand detector fails in a few recurring ways, each a *segment* of frames rather than a
single bad frame; these are what the pipeline's tracking, ownership, optimiser and QC must
survive (issue 14). Each :class:`PlantedFailure` alters the detections of one wearer hand over
``[start_s, start_s + duration_s)``:

* ``bystander`` — the hand's detection jumps to a bystander's hand: the wearer's hand is not
  reported, and the bystander hand nearest to it in the MID image (chosen at the segment's
  first frame, then kept) is reported with the wearer hand's handedness (0.3–1 s is typical);
* ``swap`` — identity swap: the hand is reported with the *other* wearer hand's keypoints (a
  second detection of that hand, its own noise, labelled with this hand's handedness);
* ``frozen`` — the detector repeats the segment's first detection of the hand, exactly, while
  the hand moves;
* ``offset`` — the whole skeleton (keypoints and box) shifted by ``offset_px`` (clipped to the
  image);
* ``missed`` — the hand is not reported at all (a long missed run).

What was planted is written beside the reference as ``reference/planted_failures.json``
(:data:`PLANTED_FILE`), only when something was planted; the reference files of DESIGN 4.3
are unchanged and no scorer reads it::

    {"format_version": 1,
     "failures": [{"kind", "hand", "start_s", "duration_s", "offset_px": [du, dv] | null,
                   "first_frame", "last_frame", "first_timestamp_ns", "last_timestamp_ns",
                   "altered_frames", "source"}]}

``first``/``last`` bound the segment on the recording's frames (MID ``sequence`` and
``log_time``); ``altered_frames`` counts the frames whose detections differ from the clean
detector's; ``source`` names the hand whose keypoints were reported (``bystander0_left``,
``wearer_left``), null for the other kinds. Everything is a deterministic function of the
simulator's seed and the plants.
"""

from __future__ import annotations

import copy
import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from megovista_core.camera.kannala_brandt import KannalaBrandt
from megovista_core.errors import InputError
from megovista_core.sim.detections import DetectorModel, detect_hand

PLANT_KINDS = ("bystander", "swap", "frozen", "offset", "missed")
PLANTED_FILE = "planted_failures.json"
WEARER = "wearer"
# A planted detection is never missed and never flipped on its own: the failure is the plant.
_FAITHFUL = DetectorModel(miss_rate=0.0, flip_rate=0.0)

Visibility = tuple[NDArray, NDArray, NDArray]  # (uv (21, 2), inside (21,), visible (21,))


@dataclass(frozen=True)
class PlantedFailure:
    """One planted detector failure of a wearer hand.

    Attributes:
        kind: one of :data:`PLANT_KINDS`.
        hand: the wearer hand, ``left`` or ``right``.
        start_s: segment start, seconds from the first frame.
        duration_s: segment length, seconds.
        offset_px: (du, dv) MID pixels, for ``offset`` only.
    """

    kind: str
    hand: str
    start_s: float
    duration_s: float
    offset_px: tuple[float, float] | None = None

    @classmethod
    def parse(cls, text: str) -> "PlantedFailure":
        """``KIND:HAND:START_S:DURATION_S[:DU,DV]`` (the CLI's ``--plant``), e.g.
        ``frozen:right:1.0:0.6`` or ``offset:right:1.0:0.6:20,0``.

        Raises:
            InputError: not that shape (``field`` ``plant``).
        """
        parts = text.strip().split(":")
        rule = "KIND:HAND:START_S:DURATION_S[:DU,DV]"
        if len(parts) not in (4, 5):
            raise InputError(f"a planted failure is {rule}, got {text!r}", field="plant", rule=rule)
        try:
            offset = None
            if len(parts) == 5:
                du, dv = (float(v) for v in parts[4].split(","))
                offset = (du, dv)
            return cls(parts[0], parts[1], float(parts[2]), float(parts[3]), offset)
        except ValueError:
            raise InputError(f"a planted failure is {rule} with numbers for the times and the "
                             f"offset, got {text!r}", field="plant", rule=rule) from None

    def validate(self, seconds: float, bystanders: int) -> None:
        """Raises InputError (``field`` ``plant``) when it cannot be planted in the episode."""
        def bad(message: str) -> InputError:
            return InputError(f"planted failure {self.kind}:{self.hand}: {message}", field="plant")
        if self.kind not in PLANT_KINDS:
            raise bad(f"kind must be one of {', '.join(PLANT_KINDS)}")
        if self.hand not in ("left", "right"):
            raise bad("hand must be left or right")
        if not (np.isfinite(self.start_s) and np.isfinite(self.duration_s)
                and self.start_s >= 0 and self.duration_s > 0):
            raise bad("start must be >= 0 and duration > 0 seconds")
        if self.start_s + self.duration_s > seconds + 1e-9:
            raise bad(f"ends at {self.start_s + self.duration_s:g} s, after the episode ({seconds:g} s)")
        if (self.kind == "offset") != (self.offset_px is not None):
            raise bad("an offset (DU,DV pixels) is given for, and only for, kind offset")
        if self.offset_px is not None and not (np.all(np.isfinite(self.offset_px)) and np.any(self.offset_px)):
            raise bad("the offset must be finite and not zero")
        if self.kind == "bystander" and bystanders < 1:
            raise bad("needs at least one bystander")

    def active(self, t: float) -> bool:
        return self.start_s - 1e-9 <= t < self.start_s + self.duration_s - 1e-9

    def to_text(self) -> str:
        base = f"{self.kind}:{self.hand}:{self.start_s:g}:{self.duration_s:g}"
        return base if self.offset_px is None else base + f":{self.offset_px[0]:g},{self.offset_px[1]:g}"


def _key(person: str, side: str) -> str:
    return f"{person}:{side}"


def _other(side: str) -> str:
    return "left" if side == "right" else "right"


def _centre(vis: Visibility) -> NDArray | None:
    uv, inside, _ = vis
    return uv[inside].mean(axis=0) if inside.any() else None


def _shifted(det: dict, offset: tuple[float, float], width: int, height: int) -> dict:
    d = copy.deepcopy(det)
    du, dv = offset
    lim = (width - 1, height - 1)
    d["keypoints"] = [[round(float(np.clip(u + du, 0, lim[0])), 2), round(float(np.clip(v + dv, 0, lim[1])), 2), c]
                      for u, v, c in d["keypoints"]]
    u0, v0, u1, v1 = d["bbox"]
    d["bbox"] = [round(float(np.clip(x, 0, lim[i % 2])), 2) for i, x in enumerate((u0 + du, v0 + dv, u1 + du, v1 + dv))]
    return d


class DetectionPlanter:
    """Applies planted failures to the stand-in detector's output, frame after frame (in
    order: a frozen detector remembers), and records what it altered.

    Args:
        plants: the failures.
        frame_times: (T,) seconds from the first frame; timestamps_ns: (T,) the frames' times.
        model: the MID camera (image bounds, for the re-detections).
        seed: the episode's seed (the re-detections' noise).
    """

    def __init__(self, plants: tuple[PlantedFailure, ...], frame_times: NDArray, timestamps_ns: NDArray,
                 model: KannalaBrandt, seed: int) -> None:
        self.plants = tuple(plants)
        self.frame_times = np.asarray(frame_times, dtype=np.float64)
        self.timestamps_ns = np.asarray(timestamps_ns, dtype=np.int64)
        self.model = model
        self.seed = int(seed)
        self._frozen: dict[int, dict] = {}
        self._source: dict[int, str] = {}
        self._altered = [0] * len(self.plants)

    def apply(self, index: int, detections: dict[str, dict | None], vis: dict[str, Visibility]
              ) -> dict[str, dict | None]:
        """The frame's detections after the plants active at it.

        Args:
            index: frame index.
            detections: ``person:side`` -> the clean detector's detection (DESIGN 4.2 hand
                dict) or None, for every hand the simulator has.
            vis: ``person:side`` -> what the MID camera sees of that hand.

        Returns:
            The same mapping, altered (the input is not modified).
        """
        out = dict(detections)
        t = float(self.frame_times[index])
        for k, p in enumerate(self.plants):
            if not p.active(t):
                continue
            before = json.dumps([out.get(key) for key in sorted(out)], sort_keys=True)
            self._plant(k, p, index, out, vis)
            if json.dumps([out.get(key) for key in sorted(out)], sort_keys=True) != before:
                self._altered[k] += 1
        return out

    def _redetect(self, index: int, k: int, vis: Visibility, handedness: str) -> dict | None:
        rng = np.random.default_rng([self.seed, 4242, index, k])
        return detect_hand(rng, *vis, handedness, self.model, _FAITHFUL)

    def _plant(self, k: int, p: PlantedFailure, index: int, out: dict[str, dict | None],
               vis: dict[str, Visibility]) -> None:
        me = _key(WEARER, p.hand)
        if p.kind == "missed":
            out[me] = None
        elif p.kind == "offset":
            if out.get(me) is not None:
                out[me] = _shifted(out[me], p.offset_px or (0.0, 0.0), self.model.width, self.model.height)
        elif p.kind == "frozen":
            if k in self._frozen:
                out[me] = copy.deepcopy(self._frozen[k])
            elif out.get(me) is not None:
                self._frozen[k] = copy.deepcopy(out[me])
        elif p.kind == "swap":
            other = _key(WEARER, _other(p.hand))
            self._source[k] = other.replace(":", "_")
            out[me] = self._redetect(index, k, vis[other], p.hand) if other in vis else None
        elif p.kind == "bystander":
            if k not in self._source:
                self._source[k] = self._nearest_bystander(me, vis)
            src = self._source[k].replace("_", ":", 1)
            out[me] = None
            if src in vis:
                jumped = self._redetect(index, k, vis[src], p.hand)
                out[src] = jumped  # the bystander's hand now carries the wearer hand's label
        else:  # validated
            raise InputError(f"unknown planted failure kind {p.kind!r}", field="plant")

    @staticmethod
    def _nearest_bystander(me: str, vis: dict[str, Visibility]) -> str:
        """The bystander hand nearest to the wearer's hand in the MID image (the most visible
        one when either is out of view)."""
        keys = sorted(k for k in vis if not k.startswith(WEARER + ":"))
        if not keys:
            raise InputError("a bystander failure needs a bystander", field="plant")
        c = _centre(vis[me]) if me in vis else None
        def score(key: str) -> tuple[float, float]:
            cb = _centre(vis[key])
            dist = float(np.linalg.norm(cb - c)) if (c is not None and cb is not None) else np.inf
            return (dist, -float(vis[key][1].mean()))
        return min(keys, key=score).replace(":", "_")

    def records(self) -> list[dict[str, Any]]:
        """What was planted, for ``reference/planted_failures.json``."""
        out = []
        for k, p in enumerate(self.plants):
            frames = np.nonzero([p.active(float(t)) for t in self.frame_times])[0]
            a, b = (int(frames[0]), int(frames[-1])) if len(frames) else (None, None)
            out.append({"kind": p.kind, "hand": p.hand, "start_s": p.start_s, "duration_s": p.duration_s,
                        "offset_px": None if p.offset_px is None else [float(v) for v in p.offset_px],
                        "first_frame": a, "last_frame": b,
                        "first_timestamp_ns": None if a is None else int(self.timestamps_ns[a]),
                        "last_timestamp_ns": None if b is None else int(self.timestamps_ns[b]),
                        "altered_frames": int(self._altered[k]), "source": self._source.get(k)})
        return out

    def write(self, reference_dir: Path) -> Path:
        """Write :data:`PLANTED_FILE` into the reference folder; returns its path."""
        path = Path(reference_dir) / PLANTED_FILE
        path.write_text(json.dumps({"format_version": 1, "failures": self.records()}, indent=2) + "\n")
        return path


def read_planted(reference_dir: str | Path) -> list[dict[str, Any]]:
    """The planted failures of a simulated episode (empty when none were planted)."""
    path = Path(reference_dir) / PLANTED_FILE
    if not path.is_file():
        return []
    try:
        data = json.loads(path.read_text())
        failures = data["failures"]
    except (OSError, ValueError, KeyError, TypeError) as e:
        raise InputError(f"cannot read {path}: {e}", topic=str(path), rule="planted_failures.json") from None
    return list(failures)
