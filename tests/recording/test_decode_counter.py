"""The decode counter (what a stage's manifest reports as its decode time) and lazy frame images."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from megovista_core.recording.reader import DECODES, Recording
from megovista_core.recording.validate import validate_recording


def test_every_decode_is_counted_once_and_frame_images_decode_only_what_is_read(tiny_episode: Path) -> None:
    with Recording(tiny_episode / "recording.mcap") as rec:
        frame = rec.frame(3)
        n0, t0 = DECODES.snapshot()
        images = frame.images(["mid", "left"])
        assert list(images) == ["mid", "left"] and len(images) == 2
        assert DECODES.snapshot()[0] == n0  # nothing decoded yet
        mid = images["mid"]
        assert mid.shape[:2] == (rec.calibration.mid.model.height, rec.calibration.mid.model.width)
        assert images["mid"] is mid  # decoded once, cached by the frame
        n1, t1 = DECODES.snapshot()
        assert n1 == n0 + 1 and t1 >= t0
        assert "right" not in images
        # Grey on request: straight from the bytes to (H, W), counted, cached apart.
        grey = frame.images(["mid"], grey=True)["mid"]
        assert grey.ndim == 2 and grey.shape == mid.shape[:2]
        assert np.array_equal(grey, cv2.imdecode(np.frombuffer(frame.encoded("mid"), np.uint8),
                                                 cv2.IMREAD_GRAYSCALE))
        assert frame.images(["mid"], grey=True)["mid"] is grey and images["mid"] is mid
        assert DECODES.snapshot()[0] == n1 + 1


def test_validation_decodes_every_image_and_counts_them(tiny_episode: Path) -> None:
    n0, _ = DECODES.snapshot()
    summary = validate_recording(tiny_episode / "recording.mcap", decode="all")
    assert summary.decoded_images == 3 * summary.num_frames
    assert DECODES.snapshot()[0] - n0 == summary.decoded_images
