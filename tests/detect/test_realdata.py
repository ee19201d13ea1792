"""The mediapipe backend on real hands: photographs (FreiHAND, Panoptic) and a real head-worn
fisheye clip (Aria Gen2). Reads ../shared/realdata; skipped when it is absent."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

ROOT = Path(os.environ.get("MEGOVISTA_REALDATA", Path(__file__).resolve().parents[3] / "shared" / "realdata"))
MM = ROOT / "hands" / "mmpose" / "tests" / "data"
VRS = ROOT / "aria" / "data" / "gen2" / "aria_gen2_unit_test_sequence_with_bluetooth.vrs"

pytestmark = [pytest.mark.realdata, pytest.mark.slow]  # MediaPipe on real photos and clips


@pytest.fixture(scope="module")
def landmarker():
    if not MM.is_dir():
        pytest.skip(f"real hand images absent ({MM})")
    from megovista_core.detect.mediapipe_backend import MediaPipeParams, PerspectiveLandmarker

    with PerspectiveLandmarker(MediaPipeParams(min_detection_confidence=0.3), max_hands=2) as lm:
        yield lm


def test_freihand_keypoints_and_handedness(landmarker) -> None:
    from benchmarks.realdata import crop_protocol, load_coco_hands

    items = load_coco_hands(MM / "freihand", "test_freihand.json")
    r = crop_protocol(items, landmarker)
    assert r["found"] >= 7 and r["pck@0.1"] >= 0.5 and r["pck@0.2"] >= 0.8, r
    # FreiHAND shows right hands: the selfie-convention label must come out swapped.
    import cv2

    sides = [h.handedness for it in items for h in landmarker(cv2.imread(str(it.image)))]
    assert sides and all(s == "right" for s in sides)


def test_panoptic_keypoints(landmarker) -> None:
    from benchmarks.realdata import crop_protocol, load_coco_hands

    r = crop_protocol(load_coco_hands(MM / "panoptic", "test_panoptic.json"), landmarker)
    assert r["found"] >= 3 and r["pck@0.1"] >= 0.4, r


def test_backend_through_a_fisheye_on_real_photos(mid_camera) -> None:
    """A real photograph warped into the 190° fisheye: views, MediaPipe, KB mapping back."""
    if not MM.is_dir():
        pytest.skip(f"real hand images absent ({MM})")
    from megovista_core.detect.mediapipe_backend import MediaPipeParams
    from benchmarks.realdata import fisheye_protocol, load_coco_hands

    items = load_coco_hands(MM / "freihand", "test_freihand.json")[:4]
    r = fisheye_protocol(items, mid_camera, MediaPipeParams(static_image_mode=True, min_detection_confidence=0.3),
                         [(0.0, 0.3, 1.0), (-0.6, 0.5, 0.8)], 60.0)
    assert r["found"] >= 4 and r["pck@0.1"] >= 0.35, r    # measured: 5 of 8 views, 0.42


def test_aria_fisheye_clip_against_the_device_tracker() -> None:
    if not VRS.is_file():
        pytest.skip(f"Aria Gen2 clip absent ({VRS})")
    pytest.importorskip("projectaria_tools")
    from benchmarks.realdata import aria_eval

    r = aria_eval(VRS, cameras=("slam-front-left", "slam-front-right"))
    for cam in r["cameras"].values():
        assert cam["kb4_fit_rms_px"] < 1.0          # FISHEYE624 refitted to KB4
    assert r["reference_hands"] >= 20
    assert r["matched"] >= 12 and r["mean_keypoint_distance_px"] < 15.0, r
