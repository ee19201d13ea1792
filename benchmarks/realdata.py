"""The ``mediapipe`` backend on real hand images: PCK, detection recall, and a real fisheye clip.

Reproducible with::

    python -m benchmarks.realdata ../shared/realdata [--json OUT]

Three measurements, each on data read from the shared real-data folder (never copied):

* **PCK@0.1** against the FreiHAND and CMU Panoptic 2D labels (``hands/mmpose/tests/data``):
  a predicted keypoint is correct when it lies within 0.1 · max(box width, box height) of
  the label; the box is the label's own ``bbox``. Two protocols: *crop* (top-down, the usual
  one for keypoint accuracy: MediaPipe on a square crop of twice the box around its centre)
  and *fisheye* (the backend as it runs on footage: the photograph is warped into a synthetic
  190° KB fisheye image, seen through the backend's virtual views, keypoints mapped back
  through the KB model and compared with the labels carried into the fisheye the same way).
  A hand not found counts its keypoints as wrong.
* **detection recall** on the COCO-WholeBody hand boxes (``coco/test_coco_wholebody.json``,
  valid boxes only): a box is found when a predicted hand's box overlaps it at IoU ≥ 0.3
  (the predicted box is the keypoints' extent plus 10 %) or, for boxes under 32 px, when a
  predicted wrist or hand centre lies inside it; on the whole image and on half-overlapping
  128-px tiles upsampled 3× — COCO's hands are 11–30 px, below the palm detector's reach.
* **Aria Gen2 fisheye clip** (``aria/data/gen2``): the four SLAM cameras' FISHEYE624 model is
  refitted to KB4 (:func:`fit_kb4`) and the backend runs on the raw fisheye frames; its
  hands are compared with the on-device hand tracker's 21 landmarks projected into the same
  camera (a reference, not ground truth): matched hands, mean keypoint distance in pixels
  and PCK@0.1 of the reference's box.
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

import cv2
import numpy as np
from numpy.typing import NDArray

from megovista_core.camera.kannala_brandt import KannalaBrandt
from megovista_core.camera.views import ViewLayout, view_towards
from megovista_core.detect.mediapipe_backend import MediaPipeDetector, MediaPipeParams, PerspectiveLandmarker, ViewHand

Array = NDArray[np.float64]
MMPOSE = Path("hands/mmpose/tests/data")
ARIA_GEN2 = Path("aria/data/gen2/aria_gen2_unit_test_sequence_with_bluetooth.vrs")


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
                  scale: float = 2.0) -> dict[str, Any]:
    """PCK@0.1 (and @0.2) with MediaPipe on a square crop of ``scale`` × the box around its centre."""
    correct = total = found = c2 = 0
    for gt in items:
        img = cv2.imread(str(gt.image))
        x, y, w, h = gt.box
        c = np.array([x + w / 2, y + h / 2])
        s = scale * max(w, h)
        x0, y0 = c - s / 2
        size = 256
        M = np.array([[size / s, 0, -x0 * size / s], [0, size / s, -y0 * size / s]])
        crop = cv2.warpAffine(img, M, (size, size), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)
        hands = landmarker(crop)
        best = _closest([ViewHand((hd.uv + 0.5) * s / size + np.array([x0, y0]) - 0.5, hd.handedness, hd.score)
                         for hd in hands], gt)
        found += best is not None
        a, b = pck(None if best is None else best.uv, gt)
        c2 += pck(None if best is None else best.uv, gt, 0.2)[0]
        correct += a
        total += b
    return {"pck@0.1": correct / total if total else None, "pck@0.2": c2 / total if total else None,
            "hands": len(items), "found": found, "keypoints": total}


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
                hands = det.detect(fish)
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
    return {"pck@0.1": correct / total if total else None, "views": len(items) * len(directions),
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
              layout: ViewLayout = ARIA_LAYOUT, clahe: bool = False) -> dict[str, Any]:
    """The backend on Aria Gen2 SLAM fisheye frames against the on-device hand tracker.

    The SLAM cameras look forward and sideways rather than down: ``ARIA_LAYOUT`` adds a view
    straight down to the default three (a six-view layout covering the whole field and
    CLAHE on these dim frames were tried and found no more hands)."""
    from projectaria_tools.core import data_provider
    from projectaria_tools.core.stream_id import StreamId

    p = data_provider.create_vrs_data_provider(str(vrs))
    dc = p.get_device_calibration()
    hand_sid = StreamId("371-1")
    n_hand = p.get_num_data(hand_sid)
    hand_ts = np.array([p.get_hand_pose_data_by_index(hand_sid, i).tracking_timestamp.total_seconds() * 1e9
                        for i in range(n_hand)])
    out: dict[str, Any] = {"cameras": {}}
    tot_ref = tot_found = 0
    dists: list[float] = []
    pck_c = pck_n = 0
    times: list[float] = []
    for cam in cameras:
        cc = dc.get_camera_calib(cam)
        W, H = (int(v) for v in cc.get_image_size())

        def project(r: Array, cc=cc) -> Array | None:
            q = cc.project(r)                     # None outside the lens' valid field
            return None if q is None else np.asarray(q, float)

        model, rms = fit_kb4(project, W, H, float(np.degrees(cc.get_max_solid_angle())))
        T_dc = cc.get_transform_device_camera().to_matrix()
        T_cd = np.linalg.inv(T_dc)
        sid = p.get_stream_id_from_label(cam)
        cam_ref = cam_found = 0
        with MediaPipeDetector(model, MediaPipeParams(layout=layout, static_image_mode=True, clahe=clahe,
                                                      min_detection_confidence=0.3)) as det:
            for i in range(p.get_num_data(sid)):
                img, rec = p.get_image_data_by_index(sid, i)
                frame = img.to_numpy_array()
                t_ns = rec.capture_timestamp_ns
                t0 = time.perf_counter()
                hands = det.detect(frame)
                times.append(time.perf_counter() - t0)
                k = int(np.argmin(np.abs(hand_ts - t_ns)))
                if abs(hand_ts[k] - t_ns) > 20e6:
                    continue
                hp = p.get_hand_pose_data_by_index(hand_sid, k)
                for side in ("left", "right"):
                    hand = getattr(hp, f"{side}_hand")
                    if hand is None:
                        continue
                    X = np.asarray(hand.landmark_positions_device, float)              # (21, 3) device
                    Xc = X @ T_cd[:3, :3].T + T_cd[:3, 3]
                    uv, ok = model.project(Xc)
                    ok &= model.in_image(uv)
                    if ok.sum() < 15:
                        continue
                    ref = _aria_to_openpose(uv)
                    okr = _aria_to_openpose(ok[:, None].astype(float))[:, 0] > 0.5
                    okr[1] = False  # Aria has no thumb CMC (its palm centre stands in): not compared
                    cam_ref += 1
                    box = np.concatenate([ref[okr].min(0), ref[okr].max(0)])
                    size = float(max(box[2] - box[0], box[3] - box[1]))
                    best = None
                    for h in hands:
                        dd = float(np.linalg.norm(h.keypoints[:, :2] - ref, axis=1)[okr].mean())
                        if best is None or dd < best[0]:
                            best = (dd, h)
                    if best is not None and best[0] < 0.5 * size:
                        cam_found += 1
                        dists.append(best[0])
                        dd = np.linalg.norm(best[1].keypoints[:, :2] - ref, axis=1)[okr]
                        pck_c += int((dd <= 0.1 * size).sum())
                    pck_n += int(okr.sum())
        out["cameras"][cam] = {"kb4_fit_rms_px": rms, "reference_hands": cam_ref, "matched": cam_found}
        tot_ref += cam_ref
        tot_found += cam_found
    out.update({"reference_hands": tot_ref, "matched": tot_found,
                "recall_vs_device_tracker": tot_found / tot_ref if tot_ref else None,
                "mean_keypoint_distance_px": float(np.mean(dists)) if dists else None,
                "pck@0.1_vs_device_tracker": pck_c / pck_n if pck_n else None,
                "ms_per_frame_static": float(np.mean(times) * 1e3) if times else None,
                "views": len(layout.directions_deg), "clahe": clahe,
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


def run_all(root: Path) -> dict[str, Any]:
    """Every measurement that the data present allows (a missing folder is reported, not fatal)."""
    root = Path(root)
    out: dict[str, Any] = {}
    mm = root / MMPOSE
    if mm.is_dir():
        from megovista_core.sim.rig_model import make_device

        fish = make_device(0, 800, 800, ("mid", "left", "right"), True).calibration.mid.model
        with PerspectiveLandmarker(MediaPipeParams(min_detection_confidence=0.3), max_hands=2) as lm:
            for name, sub, js in (("freihand", "freihand", "test_freihand.json"),
                                  ("panoptic", "panoptic", "test_panoptic.json")):
                items = load_coco_hands(mm / sub, js)
                out[name] = {"crop": crop_protocol(items, lm)}
                out[name]["fisheye"] = fisheye_protocol(
                    items, fish, MediaPipeParams(static_image_mode=True, min_detection_confidence=0.3),
                    [(0.0, 0.3, 1.0), (-0.6, 0.5, 0.8)], 60.0)
        out["coco_wholebody"] = coco_recall(mm / "coco")
    else:
        out["hands"] = f"absent: {mm}"
    vrs = root / ARIA_GEN2
    out["aria_gen2"] = aria_eval(vrs) if vrs.is_file() else f"absent: {vrs}"
    return out


def main() -> None:  # pragma: no cover
    import argparse

    ap = argparse.ArgumentParser(description="MediaPipe backend on the shared real hand data")
    ap.add_argument("root", help="the shared realdata folder (../shared/realdata)")
    ap.add_argument("--json", help="also write the report here")
    a = ap.parse_args()
    rep = run_all(Path(a.root))
    text = json.dumps(rep, indent=2, default=float)
    if a.json:
        Path(a.json).write_text(text + "\n")
    print(text)


if __name__ == "__main__":  # pragma: no cover
    main()


__all__ = ["Labelled", "aria_eval", "coco_recall", "crop_protocol", "fisheye_protocol", "fit_kb4",
           "load_coco_hands", "pck", "photo_to_fisheye", "run_all"]
