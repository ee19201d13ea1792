"""The mediapipe backend on real hands: photographs (FreiHAND, Panoptic, InterHand2.6M), a real
head-worn fisheye clip (Aria Gen2), the HOT3D clips; and the whole real-data report against
issue 13's must-reach targets. Reads ../shared/realdata; skipped when it is absent."""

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
    r = crop_protocol(items, landmarker, scale=2.0)
    assert r["found"] >= 7 and r["pck_0_1"] >= 0.5 and r["pck_0_2"] >= 0.8, r
    # FreiHAND shows right hands: the selfie-convention label must come out swapped.
    import cv2

    sides = [h.handedness for it in items for h in landmarker(cv2.imread(str(it.image)))]
    assert sides and all(s == "right" for s in sides)


def test_panoptic_keypoints(landmarker) -> None:
    from benchmarks.realdata import crop_protocol, load_coco_hands

    r = crop_protocol(load_coco_hands(MM / "panoptic", "test_panoptic.json"), landmarker, scale=2.0)
    assert r["found"] >= 3 and r["pck_0_1"] >= 0.4, r


def test_backend_through_a_fisheye_on_real_photos(mid_camera) -> None:
    """A real photograph warped into the 190° fisheye: views, MediaPipe, KB mapping back."""
    if not MM.is_dir():
        pytest.skip(f"real hand images absent ({MM})")
    from megovista_core.detect.mediapipe_backend import MediaPipeParams
    from benchmarks.realdata import fisheye_protocol, load_coco_hands

    items = load_coco_hands(MM / "freihand", "test_freihand.json")[:4]
    r = fisheye_protocol(items, mid_camera, MediaPipeParams(static_image_mode=True, min_detection_confidence=0.3),
                         [(0.0, 0.3, 1.0), (-0.6, 0.5, 0.8)], 60.0)
    assert r["found"] >= 4 and r["pck_0_1"] >= 0.35, r    # measured: 5 of 8 views, 0.42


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


def test_a_hand_leaving_the_image_is_followed_while_enough_of_it_stays() -> None:
    """A real hand photograph slides out of the frame wrist first. Tracking only (the palm
    detector runs on the first frame alone): the track goes on after the wrist has left, placed
    by its keypoints beyond the edge, and its keypoints stay on the hand. (Before, a track ended
    with its wrist: 0 of these frames.)"""
    if not MM.is_dir():
        pytest.skip(f"real hand images absent ({MM})")
    import cv2
    import numpy as np

    from benchmarks.realdata import load_coco_hands
    from megovista_core.camera.pinhole import Pinhole
    from megovista_core.detect.mediapipe_backend import MediaPipeDetector, MediaPipeParams

    params = MediaPipeParams(min_detection_confidence=0.3, expected_hands=1, palm_views_per_s=0.0,
                             palm_interval_s=1e3)
    followed = 0
    items = load_coco_hands(MM / "freihand", "test_freihand.json")[:8]
    for it in items:
        img = cv2.resize(cv2.imread(str(it.image)), None, fx=2, fy=2)
        kp = it.keypoints[:, :2] * 2 + 0.5
        H, W = img.shape[:2]
        d = (kp[0] - kp.mean(0)) / np.linalg.norm(kp[0] - kp.mean(0))   # wrist first
        size = float(np.linalg.norm(kp.max(0) - kp.min(0)))
        det = MediaPipeDetector(Pinhole.from_fov(W, H, 60.0), params)
        good_after = 0
        after = 0
        for k, t in enumerate(np.arange(0.0, 400.0, 6.0)):
            frame = cv2.warpAffine(img, np.float32([[1, 0, t * d[0]], [0, 1, t * d[1]]]), (W, H),
                                   borderValue=(114, 114, 114))
            lab = kp + t * d
            inside = ((lab >= 0) & (lab < [W, H])).all(1)
            hands = det.detect(frame, int(k * 1e9 / 30), k)
            if inside[0]:
                continue
            after += 1
            err = min((float(np.linalg.norm(h.keypoints[inside, :2] - lab[inside], axis=1).mean()) for h in hands),
                      default=np.inf)
            good_after += err < 0.25 * size
            if after == 10:
                break
        followed += good_after >= 8
    assert followed >= 6, f"{followed} of {len(items)} hands followed out of the frame"


def test_interhand_labels_are_the_projected_3d_joints_in_openpose_order() -> None:
    if not (MM / "interhand2.6m").is_dir():
        pytest.skip(f"InterHand2.6M crops absent ({MM / 'interhand2.6m'})")
    import numpy as np

    from benchmarks.realdata import load_interhand

    items = load_interhand(MM / "interhand2.6m")
    assert len(items) == 6                               # two interacting pairs and two single hands
    for it in items:
        kp = it.keypoints[it.valid]
        x, y, w, h = it.box
        inside = (kp[:, 0] >= x - 2) & (kp[:, 0] <= x + w + 2) & (kp[:, 1] >= y - 2) & (kp[:, 1] <= y + h + 2)
        assert inside.all() and it.valid.sum() >= 20
        # OpenPose order: the thumb's CMC and the four MCPs lie nearer the wrist than the fingertips.
        d = np.linalg.norm(it.keypoints - it.keypoints[0], axis=1)
        assert d[[1, 5, 9, 13, 17]].mean() < d[[4, 8, 12, 16, 20]].mean()


# Folders the must-reach targets read.
TARGET_FOLDERS = (MM / "freihand", MM / "panoptic", VRS, ROOT / "hot3d_clips")


# Must-reach figures not reached yet (issue 13 stays open for them): a strict xfail, so the
# test fails the day one is met and the name must come off this list.
OPEN_TARGETS = ("hot3d_clips.two_hands_fraction",)


@pytest.fixture(scope="module")
def real_report(tmp_path_factory: pytest.TempPathFactory) -> dict:
    """The whole ``megovista bench --real`` report (about 5 minutes on two cores)."""
    missing = [str(p) for p in TARGET_FOLDERS if not p.exists()]
    if missing:
        pytest.skip(f"real data absent: {', '.join(missing)}")
    pytest.importorskip("projectaria_tools")
    from benchmarks.realdata import run_all

    return run_all(ROOT, tmp_path_factory.mktemp("real_report"))


def test_real_report_names_its_figures_and_writes_its_sheets(real_report: dict) -> None:
    from benchmarks.realdata import TARGETS, figure, format_table

    rep = real_report
    named = ("aria_gen2.matched", "aria_gen2.reference_hands", "aria_gen2.pck_0_1", "aria_gen2.rim_hands",
             "freihand.pck_0_1", "freihand.pck_0_2", "panoptic.pck_0_1", "panoptic.pck_0_2", "onehand10k.pck_0_2",
             "interhand.pck_0_2", "freihand.detect_in_crop.pck_0_2", "hot3d_clips.one_hand_fraction",
             "hot3d_clips.two_hands_fraction", "hot3d_clips.tracks_per_hand_max", "hot3d_clips.tracks_per_hand_mean",
             "hot3d_clips.tracker_fragments_per_hand_max", "hot3d_clips.handedness_changes_per_track",
             "hot3d_clips.jitter_px_per_frame2", "hot3d_clips.ms_per_frame", "aria_gen2.ms_per_frame")
    assert [n for n in named if figure(rep, n) is None] == [], format_table(rep)
    assert len(rep["hot3d_clips"]["sheets"]) == 2 and all(Path(p).is_file() for p in rep["hot3d_clips"]["sheets"])
    assert Path(rep["aria_gen2"]["sheet"]).is_file()
    assert set(rep["targets"]) == set(TARGETS) and set(OPEN_TARGETS) <= set(TARGETS)


def test_real_report_reaches_the_issue_13_targets(real_report: dict) -> None:
    """Every must-reach figure of :data:`TARGETS` but the open ones is met."""
    from benchmarks.realdata import format_table

    failed = [f"{n} = {t['value']} (must be {t['op']} {t['target']:g})" for n, t in real_report["targets"].items()
              if t["passed"] is not True and n not in OPEN_TARGETS]
    assert not failed, "\n".join(failed) + "\n" + format_table(real_report)


@pytest.mark.xfail(strict=True, reason="issue 13 open: HOT3D frames with two wearer hands below 0.75")
def test_real_report_reaches_the_open_issue_13_targets(real_report: dict) -> None:
    failed = [n for n in OPEN_TARGETS if real_report["targets"][n]["passed"] is not True]
    assert not failed, failed
