"""Planted detector failures (megovista_core.sim.planted) on synthetic detections."""

from __future__ import annotations

import numpy as np
import pytest

from megovista_core.errors import InputError
from megovista_core.sim.planted import DetectionPlanter, PlantedFailure
from megovista_core.sim.rig_model import make_device

MODEL = make_device(0, 256, 256, ("mid", "left", "right"), True).calibration.mid.model
TIMES = np.arange(30) / 30.0
TS = 10**12 + np.round(TIMES * 1e9).astype(np.int64)


def _vis(u: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    uv = np.stack([u + np.linspace(-10, 10, 21), 128 + np.linspace(-8, 8, 21)], axis=1)
    return uv, np.ones(21, bool), np.ones(21, bool)


def _det(u: float, side: str) -> dict:
    uv = _vis(u)[0]
    return {"bbox": [u - 12, 118, u + 12, 138], "score": 0.9, "handedness": side,
            "keypoints": [[float(a), float(b), 0.9] for a, b in uv]}


def _frames(plants: tuple[PlantedFailure, ...]) -> list[dict]:
    planter = DetectionPlanter(plants, TIMES, TS, MODEL, seed=3)
    out = []
    for i in range(len(TIMES)):
        u = 80 + i  # the wearer's hands move right 1 px/frame
        vis = {"wearer:left": _vis(u), "wearer:right": _vis(u + 60), "bystander0:left": _vis(230),
               "bystander0:right": _vis(200)}
        dets = {"wearer:left": _det(u, "left"), "wearer:right": _det(u + 60, "right"),
                "bystander0:left": None, "bystander0:right": _det(200, "right")}
        out.append(planter.apply(i, dets, vis))
    return out, planter.records()


def test_parse_and_validate() -> None:
    p = PlantedFailure.parse("offset:right:0.2:0.3:20,-5")
    assert p == PlantedFailure("offset", "right", 0.2, 0.3, (20.0, -5.0)) and p.to_text() == "offset:right:0.2:0.3:20,-5"
    for bad in ("frozen:right:0.2", "frozen:right:a:0.3", "offset:right:0.1:0.2:x"):
        with pytest.raises(InputError):
            PlantedFailure.parse(bad)
    for bad, seconds, by in (("wobble:right:0:0.5", 1, 1), ("frozen:middle:0:0.5", 1, 1),
                             ("frozen:right:0.8:0.5", 1, 1), ("offset:right:0:0.5", 1, 1),
                             ("frozen:right:0:0.5:3,0", 1, 1), ("bystander:right:0:0.5", 1, 0)):
        with pytest.raises(InputError):
            PlantedFailure.parse(bad).validate(seconds, by)


def test_each_kind_alters_only_its_segment_and_is_recorded() -> None:
    plants = tuple(PlantedFailure.parse(t) for t in ("frozen:left:0.1:0.2", "offset:right:0.1:0.2:20,0",
                                                      "missed:left:0.5:0.2", "swap:right:0.5:0.2",
                                                      "bystander:left:0.8:0.1"))
    frames, records = _frames(plants)
    assert frames[3]["wearer:left"] == frames[8]["wearer:left"] == _det(83, "left")   # frozen from frame 3
    assert frames[3]["wearer:right"]["keypoints"][0][0] == pytest.approx(_det(143, "right")["keypoints"][0][0] + 20)
    assert frames[15]["wearer:left"] is None                                          # missed
    sw = frames[15]["wearer:right"]                                                   # the left hand, as right
    assert sw["handedness"] == "right" and abs(np.mean([k[0] for k in sw["keypoints"]]) - 95) < 3
    assert frames[24]["wearer:left"] is None and frames[24]["bystander0:right"]["handedness"] == "left"
    assert frames[2] == _frames(())[0][2] and frames[27] == _frames(())[0][27]        # outside: clean
    assert [(r["kind"], r["first_frame"], r["last_frame"]) for r in records] == [
        ("frozen", 3, 8), ("offset", 3, 8), ("missed", 15, 20), ("swap", 15, 20), ("bystander", 24, 26)]
    assert records[3]["source"] == "wearer_left" and records[4]["source"] == "bystander0_right"
    assert records[0]["altered_frames"] == 5 and records[0]["first_timestamp_ns"] == int(TS[3])
    assert _frames(plants) == (frames, records)                                       # deterministic
