"""The decode counter (what a stage's manifest reports as its decode time) and lazy frame images."""

from __future__ import annotations

from pathlib import Path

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


def test_validation_decodes_every_image_and_counts_them(tiny_episode: Path) -> None:
    n0, _ = DECODES.snapshot()
    summary = validate_recording(tiny_episode / "recording.mcap", decode="all")
    assert summary.decoded_images == 3 * summary.num_frames
    assert DECODES.snapshot()[0] - n0 == summary.decoded_images
