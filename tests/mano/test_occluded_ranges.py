"""The mano stage flags wrist ranges measured where another hand covers the wrist."""

from __future__ import annotations

import numpy as np
import pytest

from megovista_core.detect.detections import FrameDetections, HandDetection
from megovista_core.errors import InputError
from megovista_core.mano.frame_init import WristRanges
from megovista_core.mano.stage import ManoParams, covered_ranges


def _hand(track: int, owner: str, wrist: tuple[float, float], box: tuple[float, float, float, float]) -> HandDetection:
    kp = np.zeros((21, 3))
    kp[:, :2] = wrist
    kp[:, 2] = 0.9
    return HandDetection(np.array(box, float), 0.9, "right", kp, track=track, owner=owner)


def test_a_wrist_behind_another_hand_is_covered_and_one_in_front_is_not() -> None:
    covered = FrameDetections(1, [_hand(1, "wearer", (100, 100), (80, 80, 120, 120)),
                                  _hand(2, "wearer", (150, 150), (90, 90, 160, 160))])
    apart = FrameDetections(2, [_hand(1, "wearer", (100, 100), (80, 80, 120, 120)),
                                _hand(2, "wearer", (300, 300), (250, 250, 320, 320))])
    ranges = WristRanges({(1, 1): (0.50, 0.9), (1, 2): (0.44, 0.8),    # the other hand nearer
                          (2, 1): (0.50, 0.9), (2, 2): (0.44, 0.8)})
    assert covered_ranges([covered, apart], ranges, 0.05) == {(1, 1)}   # not (1, 2) nor frame 2
    # in front of the other hand by more than the margin: its own surface
    ranges.table[(1, 1)] = (0.40, 0.9)
    assert covered_ranges([covered], ranges, 0.05) == set()
    # a covering hand without a range of its own: nobody knows which is in front
    del ranges.table[(1, 2)]
    assert covered_ranges([covered], ranges, 0.05) == {(1, 1)}


def test_a_bystander_far_behind_covers_nothing_and_the_margin_is_checked() -> None:
    fr = FrameDetections(1, [_hand(1, "wearer", (100, 100), (80, 80, 120, 120)),
                             _hand(7, "other", (110, 110), (60, 60, 140, 140))])
    assert covered_ranges([fr], WristRanges({(1, 1): (0.45, 0.9), (1, 7): (1.2, 0.7)}), 0.05) == set()
    with pytest.raises(InputError):
        ManoParams.from_dict({"occluded_range_margin": 1.5})
    assert ManoParams.from_dict({"occluded_range_margin": None}).occluded_range_margin is None
