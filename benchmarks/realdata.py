"""The front end on real data, with the field's metrics: ``megovista bench --real DIR [--json FILE]``.

Reproducible with::

    megovista bench --real ../shared/realdata --json realdata.json [--out bench]
    python -m benchmarks.realdata ../shared/realdata [--json OUT] [--out DIR]

Every measurement reads the shared real-data folder (never copied); a folder that is absent
is reported as ``{"absent": PATH}`` and its figures as absent, never fatal. Figures carry
names scripts can read (``freihand.pck_0_2``, ``aria_gen2.matched``,
``hot3d_clips.two_hands_fraction``, ...: :func:`figure`), and :data:`TARGETS` holds the
must-reach column of issue 13 that the printed table and the real-data test both use.

* **PCK** on the 2D labels of FreiHAND, CMU Panoptic, OneHand10K (``hands/mmpose/tests/data``)
  and InterHand2.6M (the same folder's ``interhand2.6m``: its 3D world joints projected with
  its cameras, its joint order mapped to OpenPose's, :func:`load_interhand`): a predicted
  keypoint is correct within ``alpha · max(box w, box h)`` of the label (alpha 0.1 and 0.2),
  the box being the label's; MediaPipe (:class:`PerspectiveLandmarker`) on a square crop of
  3× the box around its centre, given the box as the field's keypoint benchmarks give it
  (``pck_0_1``, ``pck_0_2``: of the hands the detector finds centred on the box and the
  landmark model run on the box itself, the most present; no label chooses); beside it the
  detector alone finding the hand in the 3× crop (``detect_in_crop``) and the 2× crop
  (``crop_2x``).
  A hand not found counts its keypoints as wrong. FreiHAND and Panoptic also go through the
  whole backend on a synthetic fisheye (*fisheye*: the photograph warped into a 190° KB
  image, views, keypoints mapped back; :func:`fisheye_protocol`).
* **detection recall** on the COCO-WholeBody hand boxes (``coco/test_coco_wholebody.json``,
  valid boxes only): a box is found when a predicted hand's box overlaps it at IoU ≥ 0.3
  (the predicted box is the keypoints' extent plus 10 %) or, for boxes under 32 px, when a
  predicted wrist or hand centre lies inside it; on the whole image and on half-overlapping
  128-px tiles upsampled 3× — COCO's hands are 11–30 px, below the palm detector's reach.
* **Aria Gen2 fisheye clip** (``aria/data/gen2``): the four SLAM cameras' FISHEYE624 model is
  refitted to KB4 (:func:`fit_kb4`) and the backend runs in video mode (tracking, each
  camera's frames in order, the cameras in lockstep) on the raw fisheye frames; its hands are compared with the
  on-device hand tracker's 21 landmarks projected into the same camera (a reference, not
  ground truth): matched hands, mean keypoint distance and PCK@0.1 of the reference's box;
  each camera is also handed the boxes the other cameras' hands
  carry into it (cross-camera seeding; the figures without it beside, ``without_seeds``).
  A reference hand whose landmarks' centroid lies more than :data:`RIM_DEG` (70°) off the
  camera's optical axis is a *rim* hand — beyond the field the views cover, on the lens rim —
  counted in ``matched``/``pck_0_1`` and reported apart (``rim_hands``,
  ``matched_without_rim``, ``pck_0_1_without_rim``).
* **HOT3D clips** (``hot3d_clips/*.mp4``, 480×480, 5 s at 30 fps, no labels): each clip
  through ``megovista detect``'s code path (:func:`~megovista_core.detect.run.run_detect`,
  camera ``fisheye:130`` — the Aria RGB camera's field: f ≈ 610 px on its 1408-px frame is
  about 132° across, here downscaled to 480 px): the fraction of frames
  with at least one and with two wearer hands (in ``tracks.jsonl``, gap-filled hands
  included; without them beside), wearer tracks per hand (side) per clip, the detector's
  handedness changes along each wearer track (its per-frame labels, which the track's vote
  overrides), keypoint jitter (the median over wearer keypoints of ``|p(f+1) − 2p(f) +
  p(f−1)|``, px/frame², over three consecutive detected frames of one track), and ms per frame
  (decode, detection, ownership and tracking; wall time, and CPU time of all threads beside)
  with the load average; overlay sheets of the first :data:`HOT3D_SHEETS` clips go to the
  output folder (``hot3d_clips/{clip}/overlays.jpg``), the Aria clip's to
  ``aria_gen2_overlays.jpg``.
"""

from __future__ import annotations

import json
import os
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Mapping

import cv2
import numpy as np
from numpy.typing import NDArray

from megovista_core.camera.kannala_brandt import KannalaBrandt
from megovista_core.camera.views import ViewLayout, view_towards
from megovista_core.detect.mediapipe_backend import MediaPipeDetector, MediaPipeParams, PerspectiveLandmarker, ViewHand

Array = NDArray[np.float64]
MMPOSE = Path("hands/mmpose/tests/data")
ARIA_GEN2 = Path("aria/data/gen2/aria_gen2_unit_test_sequence_with_bluetooth.vrs")
HOT3D_CLIPS = Path("hot3d_clips")
HOT3D_CAMERA = "fisheye:130"
HOT3D_SHEETS = 2
RIM_DEG = 70.0
CROP_SCALE = 3.0

# The must-reach column of issue 13: figure -> (comparison, value). The table and the test use it.
# "detect stage, 40 s episode, 2 cores <= 60 s" is 25 ms per frame at 60 fps; measured here on
# the HOT3D clips (480², the real-footage path, decode to tracks).
TARGETS: dict[str, tuple[str, float]] = {
    "aria_gen2.matched": (">=", 32),
    "aria_gen2.pck_0_1": (">=", 0.60),
    "freihand.pck_0_2": (">=", 0.85),
    "panoptic.pck_0_2": (">=", 0.90),
    "hot3d_clips.two_hands_fraction": (">=", 0.75),
    "hot3d_clips.tracks_per_hand_max": ("<=", 2),
}


@dataclass
class Labelled:
    """One labelled hand: image, 21 keypoints (OpenPose order), visibility, box (x, y, w, h)."""

    image: Path
    keypoints: Array
    valid: NDArray[np.bool_]
    box: Array


def load_coco_hands(folder: Path, json_name: str) -> list[Labelled]:
    """Labelled hands of an mmpose-style COCO keypoint file (FreiHAND, Panoptic, OneHand10K)."""
    d = json.loads((folder / json_name).read_text())
    images = {im["id"]: im for im in d["images"]}
    out = []
    for a in d["annotations"]:
        kp = np.asarray(a["keypoints"], dtype=np.float64).reshape(21, 3)
        out.append(Labelled(folder / images[a["image_id"]]["file_name"], kp[:, :2], kp[:, 2] > 0,
                            np.asarray(a["bbox"], dtype=np.float64)))
    return out


def pck(pred: Array | None, gt: Labelled, alpha: float = 0.1) -> tuple[int, int]:
    """(correct, labelled) keypoints at threshold ``alpha · max(box w, h)``; no prediction: 0 correct."""
    n = int(gt.valid.sum())
    if pred is None:
        return 0, n
    thr = alpha * float(max(gt.box[2], gt.box[3]))
    d = np.linalg.norm(pred - gt.keypoints, axis=1)
    return int(((d <= thr) & gt.valid).sum()), n


def _closest(hands: list[ViewHand], gt: Labelled) -> ViewHand | None:
    """The prediction nearest the label (mean distance over labelled keypoints)."""
    if not hands:
        return None
    return min(hands, key=lambda h: float(np.linalg.norm(h.uv - gt.keypoints, axis=1)[gt.valid].mean()))


def crop_protocol(items: list[Labelled], landmarker: Callable[[NDArray[np.uint8]], list[ViewHand]],
                  scale: float = CROP_SCALE, size: int = 256, top_down: bool = False) -> dict[str, Any]:
    """PCK@0.1 and @0.2 with MediaPipe on a square crop of ``scale`` × the box around its centre.

    Args:
        items: the labelled hands.
        landmarker: an ordinary-image landmarker (:class:`PerspectiveLandmarker`).
        scale: the crop's side in units of the box's longer side.
        size: the crop is resampled to this many pixels a side.
        top_down: also score the label's box given (``landmarker.in_box(crop, box)`` beside
            the hands found centred on it: the field's top-down protocol); its figures are
            returned with the detector's own under ``detect_in_crop`` (one pass over the crops).
    """
    tallies = {"detect": _Tally(), "box": _Tally()}
    for gt in items:
        img = cv2.imread(str(gt.image))
        x, y, w, h = gt.box
        c = np.array([x + w / 2, y + h / 2])
        s = scale * max(w, h)
        x0, y0 = c - s / 2
        M = np.array([[size / s, 0, -x0 * size / s], [0, size / s, -y0 * size / s]])
        crop = cv2.warpAffine(img, M, (size, size), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)
        back = lambda hands: [ViewHand((hd.uv + 0.5) * s / size + np.array([x0, y0]) - 0.5,  # noqa: E731
                                       hd.handedness, hd.score) for hd in hands]
        hands = landmarker(crop)
        tallies["detect"].add(_closest(back(hands), gt), gt)
        if top_down:
            # the hands found whose keypoints centre on the box, and the landmark model given the
            # box; the most present one (no label chooses)
            half = 0.5 * np.array([w, h]) * size / s
            box = np.concatenate([size / 2 - half, size / 2 + half])
            cands = [hd for hd in hands if _centred_in(hd.uv, box)]
            hit = landmarker.in_box(crop, box)  # type: ignore[attr-defined]
            cands = sorted(cands + ([] if hit is None else [hit]), key=lambda hd: -hd.score)[:1]
            tallies["box"].add(_closest(back(cands), gt), gt)
    found = tallies["detect"].report(len(items), scale, "detect in the crop")
    if not top_down:
        return found
    rep = tallies["box"].report(len(items), scale, "top-down (label box given)")
    rep["detect_in_crop"] = found
    return rep


@dataclass
class _Tally:
    """PCK counts of one protocol."""

    correct: int = 0
    correct_0_2: int = 0
    total: int = 0
    found: int = 0

    def add(self, best: ViewHand | None, gt: Labelled) -> None:
        uv = None if best is None else best.uv
        self.found += best is not None
        a, b = pck(uv, gt)
        self.correct += a
        self.total += b
        self.correct_0_2 += pck(uv, gt, 0.2)[0]

    def report(self, hands: int, scale: float, protocol: str) -> dict[str, Any]:
        n = self.total
        return {"pck_0_1": self.correct / n if n else None, "pck_0_2": self.correct_0_2 / n if n else None,
                "hands": hands, "found": self.found, "keypoints": n, "crop_scale": scale, "protocol": protocol}


def _centred_in(uv: Array, box: Array) -> bool:
    c = 0.5 * (uv.min(0) + uv.max(0))
    return bool(box[0] <= c[0] <= box[2] and box[1] <= c[1] <= box[3])


def pck_report(items: list[Labelled], landmarker: Callable[[NDArray[np.uint8]], list[ViewHand]]) -> dict[str, Any]:
    """The field's protocol as the figures: the hand's box given in a 3× crop (top-down, where
    the landmarker takes a box); beside it the detector finding the hand in the 3× crop
    (``detect_in_crop``) and in the 2× crop (``crop_2x``)."""
    if hasattr(landmarker, "in_box"):
        rep = crop_protocol(items, landmarker, CROP_SCALE, top_down=True)
    else:
        rep = crop_protocol(items, landmarker, CROP_SCALE)
        rep["detect_in_crop"] = dict(rep)
    rep["crop_2x"] = crop_protocol(items, landmarker, 2.0)
    return rep


# InterHand2.6M's 21 joints per hand: thumb tip, IP, MCP, CMC (thumb4..thumb1), the same from the
# tip for index, middle, ring and little, then the wrist (20); right hand 0-20, left 21-41.
_INTERHAND_FOR_OPENPOSE = np.array([20, 3, 2, 1, 0, 7, 6, 5, 4, 11, 10, 9, 8, 15, 14, 13, 12, 19, 18, 17, 16])


def load_interhand(folder: Path, box_growth: float = 1.2) -> list[Labelled]:
    """InterHand2.6M crops as labelled hands (OpenPose order), one per valid hand.

    The 2D labels are the 3D world joints (``*_joint_3d.json``, mm) projected with each
    image's camera (``*_camera.json``: ``camrot`` R, ``campos`` C, ``focal``, ``princpt``;
    ``x_cam = R (X − C)``). A hand alone in its image keeps the annotation's box; each hand of an
    interacting pair (whose annotation box spans both) gets its keypoints' box grown by
    ``box_growth`` about its centre (the growth the single-hand boxes show over their keypoints).
    """
    d = json.loads((folder / "test_interhand2.6m_data.json").read_text())
    cams = json.loads((folder / "test_interhand2.6m_camera.json").read_text())
    joints = json.loads((folder / "test_interhand2.6m_joint_3d.json").read_text())
    images = {im["id"]: im for im in d["images"]}
    out: list[Labelled] = []
    for a in d["annotations"]:
        im = images[a["image_id"]]
        cap, cam, fr = str(im["capture"]), str(im["camera"]), str(im["frame_idx"])
        X = np.asarray(joints[cap][fr]["world_coord"], dtype=np.float64).reshape(42, 3)
        R = np.asarray(cams[cap]["camrot"][cam], dtype=np.float64)
        C = np.asarray(cams[cap]["campos"][cam], dtype=np.float64)
        f = np.asarray(cams[cap]["focal"][cam], dtype=np.float64)
        c = np.asarray(cams[cap]["princpt"][cam], dtype=np.float64)
        Xc = (X - C) @ R.T
        uv = f * Xc[:, :2] / Xc[:, 2:3] + c
        valid = (np.asarray(a["joint_valid"], dtype=np.float64).reshape(42) > 0) & (Xc[:, 2] > 0)
        hands = [(uv[k:k + 21][_INTERHAND_FOR_OPENPOSE], valid[k:k + 21][_INTERHAND_FOR_OPENPOSE])
                 for k in (0, 21) if valid[k:k + 21].sum() >= 10]
        for kp, ok in hands:
            if len(hands) == 1:
                box = np.asarray(a["bbox"], dtype=np.float64)
            else:
                lo, hi = kp[ok].min(0), kp[ok].max(0)
                mid, half = (lo + hi) / 2, box_growth * (hi - lo) / 2
                box = np.concatenate([mid - half, 2 * half])
            out.append(Labelled(folder / im["file_name"], kp, ok, box))
    return out


def photo_to_fisheye(img: NDArray[np.uint8], model: KannalaBrandt, direction: Array,
                     fov_deg: float) -> tuple[NDArray[np.uint8], Callable[[Array], Array]]:
    """Warp a photograph into a KB fisheye image as if a pinhole of ``fov_deg`` (horizontal)
    at the fisheye's centre looking along ``direction`` had taken it.

    Returns:
        (fisheye image, photo pixels (..., 2) -> fisheye pixels (..., 2)).
    """
    H, W = img.shape[:2]
    f = 0.5 * W / np.tan(np.radians(fov_deg / 2))
    view = view_towards(direction, fov_deg, W)   # rotation only; intrinsics below
    R = view.fish_from_view
    rays, ok = model.pixel_grid_rays()
    v = rays @ R
    z = v[..., 2]
    zs = np.where(z > 1e-6, z, 1.0)
    mx = (f * v[..., 0] / zs + (W - 1) / 2).astype(np.float32)
    my = (f * v[..., 1] / zs + (H - 1) / 2).astype(np.float32)
    bad = ~ok | (z <= 1e-6)
    mx[bad] = -1e4
    my[bad] = -1e4
    fish = cv2.remap(img, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0)

    def carry(uv: Array) -> Array:
        uv = np.asarray(uv, dtype=np.float64)
        r = np.stack([(uv[..., 0] - (W - 1) / 2) / f, (uv[..., 1] - (H - 1) / 2) / f, np.ones(uv.shape[:-1])], -1)
        return model.project(r @ R.T)[0]

    return fish, carry


def fisheye_protocol(items: list[Labelled], model: KannalaBrandt, params: MediaPipeParams,
                     directions: list[tuple[float, float, float]], fov_deg: float = 60.0) -> dict[str, Any]:
    """PCK@0.1 through the whole backend: photo warped into a fisheye, views, mapping back."""
    correct = total = found = 0
    for gt in items:
        img = cv2.imread(str(gt.image))
        for d in directions:
            fish, carry = photo_to_fisheye(img, model, np.asarray(d, float), fov_deg)
            with MediaPipeDetector(model, params) as det:
                hands = det.detect(fish, 0, 0)
            kp_f = carry(gt.keypoints)
            corners = carry(np.array([[gt.box[0], gt.box[1]], [gt.box[0] + gt.box[2], gt.box[1] + gt.box[3]],
                                      [gt.box[0], gt.box[1] + gt.box[3]], [gt.box[0] + gt.box[2], gt.box[1]]]))
            span = corners.max(0) - corners.min(0)
            gt_f = Labelled(gt.image, kp_f, gt.valid, np.array([0, 0, span[0], span[1]]))
            best = _closest([ViewHand(h.keypoints[:, :2], h.handedness, h.score) for h in hands], gt_f)
            found += best is not None
            a, b = pck(None if best is None else best.uv, gt_f)
            correct += a
            total += b
    return {"pck_0_1": correct / total if total else None, "views": len(items) * len(directions),
            "found": found, "keypoints": total, "fov_deg": fov_deg,
            "directions": [list(map(float, d)) for d in directions]}


def iou(a: Array, b: Array) -> float:
    """IoU of boxes (x0, y0, x1, y1)."""
    x0, y0 = max(a[0], b[0]), max(a[1], b[1])
    x1, y1 = min(a[2], b[2]), min(a[3], b[3])
    inter = max(0.0, x1 - x0) * max(0.0, y1 - y0)
    ua = (a[2] - a[0]) * (a[3] - a[1]) + (b[2] - b[0]) * (b[3] - b[1]) - inter
    return inter / ua if ua > 0 else 0.0


def _tiles(img: NDArray[np.uint8], zoom: float, landmarker: PerspectiveLandmarker, tile: int = 128) -> list[ViewHand]:
    """Hands found on half-overlapping ``tile``-pixel tiles upsampled by ``zoom`` (image pixels)."""
    H, W = img.shape[:2]
    step = tile // 2
    out: list[ViewHand] = []
    for y0 in range(0, max(H - tile, 0) + 1, step):
        for x0 in range(0, max(W - tile, 0) + 1, step):
            crop = img[y0:y0 + tile, x0:x0 + tile]
            big = cv2.resize(crop, None, fx=zoom, fy=zoom, interpolation=cv2.INTER_CUBIC)
            for h in landmarker(big):
                out.append(ViewHand((h.uv + 0.5) / zoom - 0.5 + np.array([x0, y0]), h.handedness, h.score))
    return out


def coco_recall(folder: Path) -> dict[str, Any]:
    """Detection recall / precision on COCO-WholeBody's valid hand boxes (see module docstring)."""
    d = json.loads((folder / "test_coco_wholebody.json").read_text())
    images = {im["id"]: im for im in d["images"]}
    boxes: dict[int, list[Array]] = {}
    for a in d["annotations"]:
        for s in ("left", "right"):
            if a[f"{s}hand_valid"]:
                x, y, w, h = a[f"{s}hand_box"]
                boxes.setdefault(a["image_id"], []).append(np.array([x, y, x + w, y + h]))
    res: dict[str, Any] = {"boxes": sum(len(v) for v in boxes.values())}
    with PerspectiveLandmarker(MediaPipeParams(min_detection_confidence=0.3), max_hands=8) as lm:
        for mode in ("full", "tiles128_zoom3"):
            tp = npred = 0
            for iid, bs in boxes.items():
                img = cv2.imread(str(folder / images[iid]["file_name"]))
                hands = lm(img) if mode == "full" else _dedup(_tiles(img, 3.0, lm, 128))
                npred += len(hands)
                used = set()
                for b in bs:
                    hit = None
                    for k, h in enumerate(hands):
                        if k in used:
                            continue
                        pb = np.concatenate([h.uv.min(0), h.uv.max(0)])
                        pad = 0.1 * (pb[2:] - pb[:2])
                        pb = np.concatenate([pb[:2] - pad, pb[2:] + pad])
                        small = max(b[2] - b[0], b[3] - b[1]) < 32
                        centre = h.uv.mean(0)
                        inside = any(b[0] <= p[0] <= b[2] and b[1] <= p[1] <= b[3] for p in (h.uv[0], centre))
                        if iou(pb, b) >= 0.3 or (small and inside):
                            hit = k
                            break
                    if hit is not None:
                        used.add(hit)
                        tp += 1
            res[mode] = {"recall": tp / res["boxes"] if res["boxes"] else None,
                         "precision": tp / npred if npred else None, "found": tp, "predicted": npred}
    return res


def _dedup(hands: list[ViewHand]) -> list[ViewHand]:
    kept: list[ViewHand] = []
    for h in sorted(hands, key=lambda h: -h.score):
        span = float(np.linalg.norm(h.uv.max(0) - h.uv.min(0)))
        if all(np.linalg.norm(h.uv - k.uv, axis=1).mean() > 0.25 * span for k in kept):
            kept.append(h)
    return kept


# --------------------------------------------------------------------------- Aria
def fit_kb4(project: Callable[[Array], Array | None], width: int, height: int, theta_max_deg: float,
            samples: int = 4000) -> tuple[KannalaBrandt, float]:
    """Least-squares KB4 fit to another camera model's projection.

    Args:
        project: camera-frame unit rays (3,) -> pixel (2,) or None where the model rejects it.
        width, height: image size.
        theta_max_deg: fit rays up to this angle from the optical axis.

    Returns:
        (model, RMS fit error in pixels over the sampled rays).
    """
    from scipy.optimize import least_squares

    rng = np.random.default_rng(0)
    th = np.sqrt(rng.uniform(0, 1, samples)) * np.radians(theta_max_deg)
    ph = rng.uniform(0, 2 * np.pi, samples)
    rays = np.stack([np.sin(th) * np.cos(ph), np.sin(th) * np.sin(ph), np.cos(th)], 1)
    uv, keep = [], []
    for i, r in enumerate(rays):
        p = project(r)
        if p is not None and np.all(np.isfinite(p)) and 0 <= p[0] < width and 0 <= p[1] < height:
            uv.append(p)
            keep.append(i)
    uv = np.asarray(uv)
    rays = rays[keep]

    def res(x: Array) -> Array:
        m = KannalaBrandt(width, height, x[0], x[1], x[2], x[3], x[4:8])
        return (m.project(rays)[0] - uv).ravel()

    # Start from the model's own centre and small-angle focal length.
    c = project(np.array([0.0, 0.0, 1.0]))
    c = np.array([width / 2, height / 2]) if c is None else np.asarray(c, float)
    px = project(np.array([np.sin(0.05), 0.0, np.cos(0.05)]))
    py = project(np.array([0.0, np.sin(0.05), np.cos(0.05)]))
    fx = width / np.pi if px is None else float(np.linalg.norm(np.asarray(px) - c)) / 0.05
    fy = fx if py is None else float(np.linalg.norm(np.asarray(py) - c)) / 0.05
    x0 = np.array([fx, fy, c[0], c[1], 0, 0, 0, 0])
    sol = least_squares(res, x0, method="lm")
    m = KannalaBrandt(width, height, *sol.x[:4], sol.x[4:8])
    return m, float(np.sqrt(np.mean(res(sol.x) ** 2) * 2))


ARIA_LAYOUT = ViewLayout(directions_deg=((0.0, 0.0), (-45.0, 35.0), (45.0, 35.0), (0.0, 50.0)), fov_deg=100.0,
                         size=320)


def aria_eval(vrs: Path, cameras: tuple[str, ...] = ("slam-front-left", "slam-front-right",
                                                        "slam-side-left", "slam-side-right"),
              layout: ViewLayout = ARIA_LAYOUT, clahe: bool = False, static_image_mode: bool = False,
              rim_deg: float = RIM_DEG, sheet: Path | None = None, cross_camera: bool = True) -> dict[str, Any]:
    """The backend on Aria Gen2 SLAM fisheye frames against the on-device hand tracker.

    Video mode by default (``static_image_mode=False``: one detector per camera, its frames in
    order; the cameras advance in lockstep). The SLAM cameras look forward and sideways rather
    than down: ``ARIA_LAYOUT`` adds a view straight down to the default three (where the
    backend still takes a layout). With ``cross_camera`` each camera's detector is also given the boxes where the other cameras' latest
    hands land in it (:func:`~megovista_core.detect.cross_camera.carry_box`, the calibrated
    extrinsics, a wearer's reach ranges). A reference hand whose landmark centroid lies more
    than ``rim_deg`` off the camera's axis is a rim hand (see the module docstring). With
    ``sheet``, an overlay sheet of each camera's first, middle and last frames goes there: the
    detections in the wearer's colours, the device tracker's hands (``ref``) in grey."""
    from projectaria_tools.core import data_provider
    from projectaria_tools.core.stream_id import StreamId

    from megovista_core.detect.detections import HandDetection
    from megovista_core.detect.overlay import COLOURS, UNOWNED, contact_sheet, draw_hands, write_sheet

    seeded = cross_camera
    p = data_provider.create_vrs_data_provider(str(vrs))
    dc = p.get_device_calibration()
    hand_sid = StreamId("371-1")
    n_hand = p.get_num_data(hand_sid)
    hand_ts = np.array([p.get_hand_pose_data_by_index(hand_sid, i).tracking_timestamp.total_seconds() * 1e9
                        for i in range(n_hand)])
    out: dict[str, Any] = {"cameras": {}}
    dists: list[float] = []
    times: list[float] = []
    rim_angles: list[float] = []
    # Counters over all reference hands and over those off the rim.
    tot = {"ref": 0, "found": 0, "pck_c": 0, "pck_n": 0}
    core = {"ref": 0, "found": 0, "pck_c": 0, "pck_n": 0}
    params = MediaPipeParams(layout=layout, static_image_mode=static_image_mode, clahe=clahe,
                              min_detection_confidence=0.3)
    tiles: list[tuple[str, NDArray[np.uint8]]] = []
    rig: dict[str, dict[str, Any]] = {}
    for cam in cameras:
        cc = dc.get_camera_calib(cam)
        W, H = (int(v) for v in cc.get_image_size())

        def project(r: Array, cc=cc) -> Array | None:
            q = cc.project(r)                     # None outside the lens' valid field
            return None if q is None else np.asarray(q, float)

        model, rms = fit_kb4(project, W, H, float(np.degrees(cc.get_max_solid_angle())))
        T_dc = cc.get_transform_device_camera().to_matrix()
        sid = p.get_stream_id_from_label(cam)
        rig[cam] = {"model": model, "W": W, "H": H, "T_dc": T_dc, "T_cd": np.linalg.inv(T_dc), "sid": sid,
                    "n": p.get_num_data(sid), "det": MediaPipeDetector(model, params), "last": [],
                    "ref": 0, "found": 0, "rim": 0}
        out["cameras"][cam] = {"kb4_fit_rms_px": rms}
    try:
        for i in range(max(c["n"] for c in rig.values())):
            for cam, c in rig.items():
                if i >= c["n"]:
                    continue
                model, W, H = c["model"], c["W"], c["H"]
                img, rec = p.get_image_data_by_index(c["sid"], i)
                frame = img.to_numpy_array()
                t_ns = rec.capture_timestamp_ns
                seeds = []
                if seeded:
                    from megovista_core.detect.cross_camera import carry_box

                    for other, o in rig.items():
                        if other == cam:
                            continue
                        b_from_a = c["T_cd"] @ o["T_dc"]
                        for h in o["last"]:
                            seeds += carry_box(h.keypoints[:, :2], h.keypoints[:, 2] > 0, o["model"], model, b_from_a)
                t0 = time.perf_counter()
                hands = c["det"].detect(frame, int(t_ns), i, seeds=seeds)
                times.append(time.perf_counter() - t0)
                c["last"] = hands
                k = int(np.argmin(np.abs(hand_ts - t_ns)))
                if abs(hand_ts[k] - t_ns) > 20e6:
                    continue
                hp = p.get_hand_pose_data_by_index(hand_sid, k)
                drawn: list[HandDetection] = [h.copy(owner="wearer") for h in hands]
                for side in ("left", "right"):
                    hand = getattr(hp, f"{side}_hand")
                    if hand is None:
                        continue
                    X = np.asarray(hand.landmark_positions_device, float)              # (21, 3) device
                    Xc = X @ c["T_cd"][:3, :3].T + c["T_cd"][:3, 3]
                    uv, ok = model.project(Xc)
                    ok &= model.in_image(uv)
                    if ok.sum() < 15:
                        continue
                    ref = _aria_to_openpose(uv)
                    okr = _aria_to_openpose(ok[:, None].astype(float))[:, 0] > 0.5
                    okr[1] = False  # Aria has no thumb CMC (its palm centre stands in): not compared
                    drawn.append(HandDetection(np.zeros(4), 1.0, side, np.concatenate([ref, okr[:, None]], 1),
                                               filled=True))
                    centre = Xc.mean(0)
                    off_axis = float(np.degrees(np.arccos(np.clip(centre[2] / np.linalg.norm(centre), -1, 1))))
                    rim = off_axis > rim_deg
                    c["ref"] += 1
                    c["rim"] += rim
                    if rim:
                        rim_angles.append(round(off_axis, 1))
                    box = np.concatenate([ref[okr].min(0), ref[okr].max(0)])
                    size = float(max(box[2] - box[0], box[3] - box[1]))
                    best = None
                    for h in hands:
                        dd = float(np.linalg.norm(h.keypoints[:, :2] - ref, axis=1)[okr].mean())
                        if best is None or dd < best[0]:
                            best = (dd, h)
                    matched = best is not None and best[0] < 0.5 * size
                    correct = 0
                    if matched:
                        c["found"] += 1
                        dists.append(best[0])
                        dd = np.linalg.norm(best[1].keypoints[:, :2] - ref, axis=1)[okr]
                        correct = int((dd <= 0.1 * size).sum())
                    for cnt in (tot, core) if not rim else (tot,):
                        cnt["ref"] += 1
                        cnt["found"] += matched
                        cnt["pck_c"] += correct
                        cnt["pck_n"] += int(okr.sum())
                if sheet is not None and i in {0, c["n"] // 2, c["n"] - 1}:
                    small = cv2.resize(frame, (320, round(320 * H / W)), interpolation=cv2.INTER_AREA)
                    labels = [f"{h.handedness[:1].upper()} {h.score:.2f}" if h.owner else f"ref {h.handedness[:1].upper()}"
                              for h in drawn]
                    tiles.append((f"{cam} {i}", draw_hands(small, drawn, 320 / W, labels=labels)))
    finally:
        for c in rig.values():
            c["det"].close()
    for cam, c in rig.items():
        out["cameras"][cam].update({"reference_hands": c["ref"], "matched": c["found"], "rim_hands": c["rim"]})
    if sheet is not None and tiles:
        order = {cam: k for k, cam in enumerate(cameras)}
        tiles.sort(key=lambda t: (order[t[0].rsplit(" ", 1)[0]], int(t[0].rsplit(" ", 1)[1])))
        legend = (("detected left", COLOURS[("wearer", "left")]), ("detected right", COLOURS[("wearer", "right")]),
                  ("device tracker (ref)", UNOWNED))
        write_sheet(str(sheet), contact_sheet(tiles, 3, legend))
        out["sheet"] = str(sheet)
    out.update({"reference_hands": tot["ref"], "matched": tot["found"],
                "recall_vs_device_tracker": tot["found"] / tot["ref"] if tot["ref"] else None,
                "pck_0_1": tot["pck_c"] / tot["pck_n"] if tot["pck_n"] else None,
                "rim_hands": tot["ref"] - core["ref"], "rim_angles_deg": sorted(rim_angles),
                "rim_rule": f"reference landmarks' centroid more than {rim_deg:g} deg off the camera axis",
                "reference_hands_without_rim": core["ref"], "matched_without_rim": core["found"],
                "pck_0_1_without_rim": core["pck_c"] / core["pck_n"] if core["pck_n"] else None,
                "mean_keypoint_distance_px": float(np.mean(dists)) if dists else None,
                "ms_per_frame": float(np.mean(times) * 1e3) if times else None,
                "frames": len(times), "mode": "photo" if static_image_mode else "video",
                "cross_camera_seeds": seeded, "views": len(layout.directions_deg), "clahe": clahe,
                "note": "the on-device tracker is a reference, not ground truth"})
    return out


# Aria's 21 hand landmarks: 0-4 fingertips (thumb..pinky), 5 wrist, 6-7 thumb intermediate/distal,
# 8-10 index proximal/intermediate/distal, 11-13 middle, 14-16 ring, 17-19 pinky, 20 palm centre.
# OpenPose (DESIGN 4.5): wrist, thumb CMC/MCP/IP/tip, index MCP/PIP/DIP/tip, ...
_ARIA_FOR_OPENPOSE = np.array([5, 20, 6, 7, 0, 8, 9, 10, 1, 11, 12, 13, 2, 14, 15, 16, 3, 17, 18, 19, 4])


def _aria_to_openpose(a: Array) -> Array:
    """Reorder Aria landmarks to OpenPose order (the thumb CMC slot holds Aria's palm centre,
    which does not correspond and is left out of comparisons; the other 20 correspond)."""
    return np.asarray(a)[_ARIA_FOR_OPENPOSE]


# --------------------------------------------------------------------------- HOT3D clips
def _raw_labels(run: Any) -> list[list[tuple[int, str]]]:
    """Per frame, (track, the detector's own handedness) of each detected (not filled) hand."""
    out = []
    for raw, fr in zip(run.raw, run.result.frames):
        labels = []
        for h in fr.hands:
            if h.filled:
                continue
            src = next((r for r in raw.hands if np.array_equal(r.keypoints, h.keypoints)), None)
            if src is not None:
                labels.append((h.track, src.handedness))
        out.append(labels)
    return out


def clip_figures(run: Any) -> dict[str, Any]:
    """The HOT3D figures of one clip's :class:`~megovista_core.detect.run.DetectRun`."""
    frames = run.result.frames
    wearer = [[h for h in fr.hands if h.owner == "wearer"] for fr in frames]
    detected = [[h for h in hs if not h.filled] for hs in wearer]
    sides = {s: sorted({h.track for hs in wearer for h in hs if h.handedness == s}) for s in ("left", "right")}
    tracks = sorted({h.track for hs in wearer for h in hs})
    # The detector's per-frame handedness along each wearer track.
    seq: dict[int, list[str]] = {t: [] for t in tracks}
    for labels in _raw_labels(run):
        for t, side in labels:
            if t in seq:
                seq[t].append(side)
    changes = [sum(a != b for a, b in zip(v, v[1:])) for v in seq.values() if v]
    # Second differences of each wearer track's keypoints over three consecutive detected frames.
    by_track: dict[int, dict[int, Array]] = {}
    for f, hs in enumerate(detected):
        for h in hs:
            by_track.setdefault(h.track, {})[f] = h.keypoints[:, :2]
    acc: list[Array] = []
    for pts in by_track.values():
        for f, p in pts.items():
            if f - 1 in pts and f + 1 in pts:
                acc.append(np.linalg.norm(pts[f + 1] - 2 * p + pts[f - 1], axis=1))
    n = len(frames)
    return {"frames": n,
            "one_hand_frames": sum(len(hs) >= 1 for hs in wearer),
            "two_hands_frames": sum(len(hs) >= 2 for hs in wearer),
            "one_hand_frames_detected": sum(len(hs) >= 1 for hs in detected),
            "two_hands_frames_detected": sum(len(hs) >= 2 for hs in detected),
            "wearer_tracks": len(tracks), "tracks_per_side": {s: len(v) for s, v in sides.items()},
            "other_hands": sum(h.owner == "other" for fr in frames for h in fr.hands),
            "handedness_changes": changes,
            "jitter": np.concatenate(acc) if acc else np.zeros(0),
            "fragments_per_side": dict(run.summary.get("wearer_fragments", {})),
            "wall_s": run.summary["wall_s"], "detect_ms_per_frame": run.summary["detect_ms_per_frame"],
            "cpu_ms_per_frame": run.summary["cpu_ms_per_frame"]}


def hot3d_eval(folder: Path, out: Path, camera: str = HOT3D_CAMERA, sheets: int = HOT3D_SHEETS,
               max_clips: int | None = None) -> dict[str, Any]:
    """The HOT3D clips through ``megovista detect``'s code path (see the module docstring).

    Args:
        folder: ``hot3d_clips`` (``clip-*.mp4``).
        out: each clip's ``tracks.jsonl``/``detect.json`` go to ``out/{clip}/``, the overlay
            sheets of the first ``sheets`` clips to ``out/{clip}/overlays.jpg``.
        camera: the clips' camera model (``megovista detect --camera``).
        max_clips: the first this many clips only (None: all).
    """
    from megovista_core.detect.run import DetectRunParams, run_detect

    clips = sorted(folder.glob("clip-*.mp4"))[:max_clips]
    load0 = os.getloadavg()
    per: dict[str, Any] = {}
    figs = []
    for k, clip in enumerate(clips):
        run = run_detect(clip, out / clip.stem, DetectRunParams(camera=camera, with_sheet=k < sheets))
        f = clip_figures(run)
        figs.append(f)
        per[clip.stem] = {"frames": f["frames"], "one_hand_frames": f["one_hand_frames"],
                          "two_hands_frames": f["two_hands_frames"], "wearer_tracks": f["wearer_tracks"],
                          "tracks_per_side": f["tracks_per_side"], "other_hands": f["other_hands"],
                          "ms_per_frame": run.summary["ms_per_frame"]}
    if not figs:
        return {"absent": f"no clip-*.mp4 in {folder}"}
    frames = sum(f["frames"] for f in figs)
    per_hand = [n for f in figs for n in f["tracks_per_side"].values() if n > 0]
    fragments = [n for f in figs for n in f["fragments_per_side"].values() if n > 0]
    changes = [c for f in figs for c in f["handedness_changes"]]
    jitter = np.concatenate([f["jitter"] for f in figs])
    wall = sum(f["wall_s"] for f in figs)
    return {
        "clips": len(figs), "frames": frames, "camera": camera,
        "one_hand_fraction": sum(f["one_hand_frames"] for f in figs) / frames,
        "two_hands_fraction": sum(f["two_hands_frames"] for f in figs) / frames,
        "one_hand_fraction_detected": sum(f["one_hand_frames_detected"] for f in figs) / frames,
        "two_hands_fraction_detected": sum(f["two_hands_frames_detected"] for f in figs) / frames,
        "tracks_per_hand_mean": float(np.mean(per_hand)) if per_hand else None,
        "tracks_per_hand_max": int(max(per_hand)) if per_hand else None,
        # the tracker's own fragments of each wearer hand, before they are joined into one track
        "tracker_fragments_per_hand_mean": float(np.mean(fragments)) if fragments else None,
        "tracker_fragments_per_hand_max": int(max(fragments)) if fragments else None,
        "wearer_tracks_per_clip_mean": float(np.mean([f["wearer_tracks"] for f in figs])),
        "handedness_changes_per_track": float(np.mean(changes)) if changes else None,
        "jitter_px_per_frame2": float(np.median(jitter)) if len(jitter) else None,
        "ms_per_frame": 1e3 * wall / frames,
        "detect_ms_per_frame": float(np.average([f["detect_ms_per_frame"] for f in figs],
                                                weights=[f["frames"] for f in figs])),
        "cpu_ms_per_frame": float(np.average([f["cpu_ms_per_frame"] for f in figs],
                                             weights=[f["frames"] for f in figs])),
        "load_average": {"start": [round(x, 2) for x in load0], "end": [round(x, 2) for x in os.getloadavg()]},
        "cpus": os.cpu_count(),
        "sheets": [str(out / c.stem / "overlays.jpg") for c in clips[:sheets]],
        "per_clip": per,
        "rules": "wearer hands of tracks.jsonl (filled included; *_detected without); tracks per hand: "
                 "distinct wearer tracks per side per clip, over (clip, side) pairs with any; handedness "
                 "changes: the detector's per-frame label along each wearer track; jitter over three "
                 "consecutive detected frames of one track",
    }


# --------------------------------------------------------------------------- the report
def _absent(path: Path) -> dict[str, str]:
    return {"absent": str(path)}


def run_all(root: Path, out: Path | None = None, hot3d_max_clips: int | None = None) -> dict[str, Any]:
    """Every measurement that the data present allows (a missing folder is reported, not fatal).

    Args:
        root: the shared real-data folder.
        out: where the HOT3D clips' outputs and overlay sheets go (None: a temporary folder,
            removed afterwards).
        hot3d_max_clips: the first this many HOT3D clips (None: all).
    """
    root = Path(root)
    out_ctx = tempfile.TemporaryDirectory() if out is None else None
    out_dir = Path(out_ctx.name) if out_ctx is not None else Path(out)
    rep: dict[str, Any] = {"environment": {"cpus": os.cpu_count(), "load_average_start": list(os.getloadavg())}}
    t0 = time.perf_counter()
    try:
        mm = root / MMPOSE
        sets = (("freihand", "freihand", "test_freihand.json"), ("panoptic", "panoptic", "test_panoptic.json"),
                ("onehand10k", "onehand10k", "test_onehand10k.json"), ("interhand", "interhand2.6m", None))
        with PerspectiveLandmarker(MediaPipeParams(min_detection_confidence=0.3), max_hands=2) as lm:
            for name, sub, js in sets:
                folder = mm / sub
                if not folder.is_dir():
                    rep[name] = _absent(folder)
                    continue
                items = load_coco_hands(folder, js) if js else load_interhand(folder)
                rep[name] = pck_report(items, lm)
        if (mm / "freihand").is_dir() or (mm / "panoptic").is_dir():
            from megovista_core.sim.rig_model import make_device

            fish = make_device(0, 800, 800, ("mid", "left", "right"), True).calibration.mid.model
            for name, sub, js in sets[:2]:
                if (mm / sub).is_dir():
                    rep[name]["fisheye"] = fisheye_protocol(
                        load_coco_hands(mm / sub, js), fish,
                        MediaPipeParams(static_image_mode=True, min_detection_confidence=0.3),
                        [(0.0, 0.3, 1.0), (-0.6, 0.5, 0.8)], 60.0)
        rep["coco_wholebody"] = coco_recall(mm / "coco") if (mm / "coco").is_dir() else _absent(mm / "coco")
        vrs = root / ARIA_GEN2
        try:
            import projectaria_tools  # noqa: F401  (the Aria clip's reader)
        except ImportError:
            rep["aria_gen2"] = {"absent": "projectaria_tools is not installed"}
        else:
            out_dir.mkdir(parents=True, exist_ok=True)
            if vrs.is_file():
                rep["aria_gen2"] = aria_eval(vrs, sheet=out_dir / "aria_gen2_overlays.jpg")
                plain = aria_eval(vrs, cross_camera=False)
                rep["aria_gen2"]["without_seeds"] = {k: plain[k] for k in (
                    "matched", "pck_0_1", "matched_without_rim", "pck_0_1_without_rim", "ms_per_frame")}
            else:
                rep["aria_gen2"] = _absent(vrs)
        clips = root / HOT3D_CLIPS
        rep["hot3d_clips"] = (hot3d_eval(clips, out_dir / "hot3d_clips", max_clips=hot3d_max_clips)
                              if clips.is_dir() else _absent(clips))
    finally:
        if out_ctx is not None:
            out_ctx.cleanup()
            if isinstance(rep.get("hot3d_clips"), dict):
                rep["hot3d_clips"]["sheets"] = []
    rep["environment"].update({"load_average_end": list(os.getloadavg()), "wall_s": time.perf_counter() - t0})
    rep["targets"] = check_targets(rep)
    return rep


def figure(report: Mapping[str, Any], name: str) -> Any:
    """A figure by its dotted name (``aria_gen2.matched``); None when it (or its folder) is absent."""
    node: Any = report
    for part in name.split("."):
        if not isinstance(node, Mapping) or part not in node:
            return None
        node = node[part]
    return node


def check_targets(report: Mapping[str, Any], targets: Mapping[str, tuple[str, float]] = TARGETS) -> dict[str, Any]:
    """Each target's value and whether it is met (``passed`` None where the figure is absent)."""
    out = {}
    for name, (op, target) in targets.items():
        v = figure(report, name)
        ok = None if v is None else (v >= target if op == ">=" else v <= target)
        out[name] = {"value": v, "op": op, "target": target, "passed": ok}
    return out


# Figures of the printed table, in order (the targets' among them).
TABLE_FIGURES = ("aria_gen2.matched", "aria_gen2.reference_hands", "aria_gen2.pck_0_1", "aria_gen2.rim_hands",
                 "aria_gen2.matched_without_rim", "aria_gen2.pck_0_1_without_rim", "aria_gen2.ms_per_frame",
                 "aria_gen2.without_seeds.matched", "aria_gen2.without_seeds.pck_0_1",
                 "freihand.pck_0_1", "freihand.pck_0_2", "panoptic.pck_0_1", "panoptic.pck_0_2",
                 "onehand10k.pck_0_1", "onehand10k.pck_0_2", "interhand.pck_0_1", "interhand.pck_0_2",
                 "freihand.crop_2x.pck_0_2", "panoptic.crop_2x.pck_0_2", "freihand.detect_in_crop.pck_0_2",
                 "panoptic.detect_in_crop.pck_0_2", "onehand10k.detect_in_crop.pck_0_2", "interhand.detect_in_crop.pck_0_2",
                 "hot3d_clips.one_hand_fraction", "hot3d_clips.two_hands_fraction",
                 "hot3d_clips.two_hands_fraction_detected", "hot3d_clips.tracks_per_hand_mean",
                 "hot3d_clips.tracks_per_hand_max", "hot3d_clips.tracker_fragments_per_hand_mean",
                 "hot3d_clips.tracker_fragments_per_hand_max", "hot3d_clips.handedness_changes_per_track",
                 "hot3d_clips.jitter_px_per_frame2", "hot3d_clips.ms_per_frame", "hot3d_clips.cpu_ms_per_frame")


def format_table(report: Mapping[str, Any]) -> str:
    """The report as a Markdown table: figure, value, must-reach target, met."""
    def fmt(v: Any) -> str:
        if v is None:
            return "absent"
        if isinstance(v, float):
            return f"{v:.3f}" if abs(v) < 10 else f"{v:.1f}"
        return str(v)

    rows = ["| figure | value | must reach | met |", "|---|---|---|---|"]
    names = list(TABLE_FIGURES) + [n for n in TARGETS if n not in TABLE_FIGURES]
    for name in names:
        v = figure(report, name)
        if name in TARGETS:
            op, t = TARGETS[name]
            met = "–" if v is None else ("yes" if (v >= t if op == ">=" else v <= t) else "**no**")
            target = f"{op} {t:g}"
        else:
            target, met = "", ""
        rows.append(f"| {name} | {fmt(v)} | {target} | {met} |")
    env = report.get("environment", {})
    l0 = figure(report, "hot3d_clips.load_average.start")
    l1 = figure(report, "hot3d_clips.load_average.end")
    rows.append("")
    rows.append(f"{env.get('cpus')} CPUs; load average (1, 5, 15 min) {l0} at the HOT3D start, {l1} at its end; "
                f"report {env.get('wall_s', 0):.0f} s")
    return "\n".join(rows)


def run_report(root: Path, out: Path, json_path: Path | None = None) -> dict[str, Any]:
    """``megovista bench --real``: :func:`run_all` into ``out``, the JSON to ``json_path`` (or
    ``out/realdata.json``) and the table to ``out/realdata.md``; prints the table."""
    out.mkdir(parents=True, exist_ok=True)
    rep = run_all(root, out)
    text = json.dumps(rep, indent=2, default=float)
    (Path(json_path) if json_path else out / "realdata.json").write_text(text + "\n")
    table = format_table(rep)
    (out / "realdata.md").write_text(table + "\n")
    print(table)
    return rep


def main() -> None:  # pragma: no cover
    import argparse

    ap = argparse.ArgumentParser(description="the front end on the shared real hand data")
    ap.add_argument("root", help="the shared realdata folder (../shared/realdata)")
    ap.add_argument("--json", help="also write the report here")
    ap.add_argument("--out", default="bench/realdata", help="HOT3D outputs and overlay sheets go here")
    a = ap.parse_args()
    run_report(Path(a.root), Path(a.out), Path(a.json) if a.json else None)


if __name__ == "__main__":  # pragma: no cover
    main()


__all__ = ["Labelled", "TARGETS", "aria_eval", "check_targets", "clip_figures", "coco_recall", "crop_protocol",
           "figure", "fisheye_protocol", "fit_kb4", "format_table", "hot3d_eval", "load_coco_hands",
           "load_interhand", "pck", "pck_report", "photo_to_fisheye", "run_all", "run_report"]
