"""The ``mediapipe`` detection backend: MediaPipe's hand networks, tracking first.

The networks are the ones the ``mediapipe`` 0.10.21 wheel ships (palm detector and
21-landmark model), run directly with LiteRT (:mod:`~megovista_core.detect.hand_models`)
rather than through ``mp.solutions.hands``: that graph chooses its own crops on the image it
is given and cannot be handed one, while tracking on a fisheye needs exactly that.

Per frame, in order:

1. **Follow every live track.** Its crop is predicted from its previous landmarks as
   MediaPipe predicts it (the box of the palm and knuckle landmarks, turned so the wrist →
   middle-knuckle direction points up, doubled and shifted towards the fingers), the rays first
   turned by the camera's rotation since the last frame where the gyroscope gives it, and
   taken as a perspective view of the camera (:class:`Crop`): an upright, undistorted 224²
   patch sampled straight from the fisheye at the lens' own resolution, wherever the hand is.
   The landmark model alone answers for it: landmarks, presence, handedness. A track whose
   presence falls below ``min_tracking_confidence`` ends.
2. **Seeds, then new hands.** Boxes handed in (another camera's hands carried over,
   :mod:`~megovista_core.detect.cross_camera`) are tried with the landmark model alone. The
   palm detector looks through virtual views of the lower and central field
   (:func:`~megovista_core.camera.views.lower_field_views`, 192² each, or one view of a whole
   pinhole image) and zoomed tiles: all views every ``palm_interval_s``, and while fewer than
   ``expected_hands`` tracks live, ``palm_views_per_s`` views a second in turn. A palm not on a
   live track's hand starts a track once the landmark model confirms it.
3. Tracks that converge on one hand are merged (the older one stays); at most ``max_hands``.

Keypoints come back through the same rays into the camera's pixels; a hand's ``score`` is its
presence, each keypoint's confidence that score (halved outside the crop, zero outside the
image or lens). A hand's handedness is that frame's evidence — the network's probability plus
the seen-from-behind chirality of the knuckles (:meth:`MediaPipeDetector._right_evidence`) —
and the tracker's vote along the track decides it. In ``static_image_mode`` (photographs)
every call starts afresh and runs the palm detector.
The camera may be any model with the KB interface (``project``, ``unproject``, ``in_image``):
a recording's :class:`~megovista_core.camera.kannala_brandt.KannalaBrandt` or a
:class:`~megovista_core.camera.pinhole.Pinhole` for plain video and photographs.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray

from megovista_core.camera.views import PerspectiveView, ViewLayout, frame_towards, lower_field_views, view_towards
from megovista_core.detect.detections import HandDetection
from megovista_core.detect.hand_models import LANDMARK_SIZE, PALM_SIZE, HandLandmarkModel, Landmarks, Palm, PalmDetector
from megovista_core.geometry.boxes import keypoint_box
from megovista_core.params import Params, bad

Array = NDArray[np.float64]
# Landmarks MediaPipe's landmarks-to-rect step uses (wrist, thumb CMC/MCP/IP, index MCP/PIP,
# middle MCP/PIP, ring MCP/PIP, pinky MCP/PIP) and the knuckles that set the hand's direction.
_PALM_SET = np.array([0, 1, 2, 3, 5, 6, 9, 10, 13, 14, 17, 18])
# Keypoints a new hand needs inside the image (a live track goes on with fewer).
_NEW_HAND_KEYPOINTS = 11


@dataclass(frozen=True, kw_only=True)
class MediaPipeParams(Params):
    """Settings of the MediaPipe backend.

    Attributes:
        layout: the virtual views the palm detector looks through (fisheye cameras; a pinhole
            camera is seen through one view of its whole image).
        model_complexity: 0 (lite) or 1 (full) landmark model.
        static_image_mode: photographs — every call starts afresh (no tracking).
        min_detection_confidence: palm-detector threshold.
        min_tracking_confidence: landmark presence below which a track ends (and a new palm is
            not confirmed).
        min_tracked_keypoints: a track ends when fewer of its keypoints lie in the image (a new
            hand needs 11); its crop is placed by those beyond the image's edge too, as long as
            they lie in the lens' field.
        max_hands: live tracks at most (the wearer's two hands and bystanders').
        palm_interval_s: the palm detector sweeps every view (and one zoomed tile) this often.
        expected_hands: while fewer tracks live, it also looks through ``palm_views_per_s``
            views and tiles a second in between, in turn, frame by frame (the wearer's two
            hands are in view most of the time, and a lost one is found again within a few
            frames, whatever the frame rate).
        dorsal_weight: weight (log-odds) of the seen-from-behind chirality in handedness; 0
            leaves handedness to the network (photographs of palms).
        track_handedness: report each hand with its track's summed evidence so far instead of
            the frame's own (the tracker votes along the track either way).
        zoom_tiles: besides the views, one zoomed tile (0.6× the field) per palm run, in turn.
        palm_rotations_deg: the views are also seen turned by these angles (the palm detector
            misses hands that enter the image sideways).
        duplicate_radius: two hands whose mean keypoint distance is below this fraction of
            the larger box diagonal are one hand.
        box_margin: the box around the keypoints grows by this fraction of its size.
        clahe: equalise contrast (CLAHE on luminance) of views and crops — dim footage such as
            headset SLAM cameras.
        threads: LiteRT interpreter threads per network.
        landmark_model, palm_model: paths of ``.tflite`` files replacing the wheel's.
    """

    layout: ViewLayout = field(default_factory=lambda: ViewLayout(size=PALM_SIZE))
    model_complexity: int = 1
    static_image_mode: bool = False
    min_detection_confidence: float = 0.5
    min_tracking_confidence: float = 0.5
    min_tracked_keypoints: int = 6
    max_hands: int = 4
    expected_hands: int = 2
    palm_views_per_s: float = 60.0
    zoom_tiles: bool = True
    dorsal_weight: float = 3.0
    track_handedness: bool = False
    palm_rotations_deg: tuple[int, ...] = ()
    palm_interval_s: float = 0.2
    duplicate_radius: float = 0.25
    box_margin: float = 0.1
    clahe: bool = False
    threads: int = 1
    landmark_model: str | None = None
    palm_model: str | None = None

    def validate(self) -> None:
        if self.model_complexity not in (0, 1):
            raise bad("model_complexity", f"0 (lite) or 1 (full), got {self.model_complexity}")
        for name in ("max_hands", "threads"):
            if getattr(self, name) < 1:
                raise bad(name, f"must be >= 1, got {getattr(self, name)}")
        if self.palm_interval_s < 0:
            raise bad("palm_interval_s", f"must be >= 0, got {self.palm_interval_s}")


@dataclass
class ViewHand:
    """One hand as found in one ordinary (perspective) image.

    Attributes:
        uv: (21, 2) pixels of that image (pixel centres at integers).
        handedness: ``left``/``right`` for the un-mirrored image.
        score: the hand's presence score.
    """

    uv: Array
    handedness: str
    score: float


_CLAHE = cv2.createCLAHE(clipLimit=2.0, tileGridSize=(4, 4))


def equalize(img: NDArray[np.uint8]) -> NDArray[np.uint8]:
    """Contrast-limited histogram equalisation of the luminance (gray or BGR in, same out)."""
    if img.ndim == 2:
        return _CLAHE.apply(img)
    lab = cv2.cvtColor(img, cv2.COLOR_BGR2LAB)
    lab[..., 0] = _CLAHE.apply(lab[..., 0])
    return cv2.cvtColor(lab, cv2.COLOR_LAB2BGR)


@dataclass
class Crop:
    """An upright square patch around a hand: a pinhole view of the camera.

    Attributes:
        cam_from_crop: (3, 3) rotation; the crop's z axis looks at the patch centre, its -y
            axis is the hand's wrist → fingers direction.
        half_tan: tangent of half the patch's field of view.
    """

    cam_from_crop: Array
    half_tan: float

    @property
    def focal(self) -> float:
        return 0.5 * LANDMARK_SIZE / self.half_tan

    def _rays(self, uv: Array) -> Array:
        c = 0.5 * (LANDMARK_SIZE - 1)
        v = np.stack([(uv[..., 0] - c) / self.focal, (uv[..., 1] - c) / self.focal, np.ones(uv.shape[:-1])], -1)
        return v @ self.cam_from_crop.T

    def render(self, image: NDArray[np.uint8], model: Any) -> NDArray[np.uint8]:
        """The patch (224², bilinear) from a camera image."""
        g = np.arange(LANDMARK_SIZE, dtype=np.float64)
        uu, vv = np.meshgrid(g, g)
        uv, ok = model.project(self._rays(np.stack([uu, vv], -1)))
        uv[~ok] = -1e4
        return cv2.remap(image, uv[..., 0].astype(np.float32), uv[..., 1].astype(np.float32),
                         cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0)

    def to_image(self, uv_crop: Array, model: Any) -> tuple[Array, NDArray[np.bool_]]:
        """Crop pixels -> camera pixels and the model's validity."""
        return model.project(self._rays(uv_crop))

    @staticmethod
    def around(rays: Array, start: Array, end: Array, scale: float, shift_up: float) -> "Crop":
        """MediaPipe's rect rule on rays: the box of ``rays`` in the tangent plane, turned so
        ``start`` → ``end`` points up, centred, ``scale`` × its longer side, moved ``shift_up``
        × its height towards the fingers.

        Args:
            rays: (N, 3) unit rays of the points that span the hand.
            start, end: (3,) rays setting the hand's direction (wrist, knuckles).
        """
        c = rays.mean(0)
        R = frame_towards(c, end - start)
        t = rays @ R
        p = t[:, :2] / t[:, 2:3]
        lo, hi = p.min(0), p.max(0)
        mid = 0.5 * (lo + hi)
        w, h = hi - lo
        mid = mid + np.array([0.0, -shift_up * h])
        centre = R @ np.array([mid[0], mid[1], 1.0])
        up_cam = R @ np.array([0.0, -1.0, 0.0])
        R2 = frame_towards(centre, up_cam)
        return Crop(R2, max(0.5 * scale * max(w, h), 1e-3))


@dataclass
class _Hit:
    """The landmark model's answer on one crop: its landmarks, the keypoints in camera pixels,
    which of them lie inside the image (``ok``) and inside the lens' field (``lens``; beyond
    the image's edge they are projections still)."""

    crop: Crop
    lm: Landmarks
    uv: Array
    ok: NDArray[np.bool_]
    lens: NDArray[np.bool_]

    @property
    def in_crop(self) -> NDArray[np.bool_]:
        return np.all((self.lm.uv >= -0.5) & (self.lm.uv < LANDMARK_SIZE - 0.5), axis=1)


@dataclass
class _Track:
    """A live hand: the landmark model's last answer on it, and its handedness log-odds summed
    over its frames and of the last frame."""

    hit: _Hit
    right_evidence: float
    last_evidence: float
    frames: int


class MediaPipeDetector:
    """MediaPipe's hand networks over a camera's frames, tracking first.

    Args:
        model: the camera (KB fisheye or pinhole).
        params: settings.
    """

    name = "mediapipe"
    needs_images = True

    def __init__(self, model: Any, params: MediaPipeParams = MediaPipeParams()) -> None:
        self.model = model
        self.params = params
        lm_path = params.landmark_model
        if lm_path is None:
            from megovista_core.detect.hand_models import mediapipe_model

            lm_path = str(mediapipe_model("hand_landmark_full" if params.model_complexity else "hand_landmark_lite"))
        self.landmarks = HandLandmarkModel(lm_path, threads=params.threads)
        self.palms = PalmDetector(params.palm_model, threads=params.threads,
                                  min_score=params.min_detection_confidence)
        self.views, self.tiles = self._palm_views()
        for v in self.views + self.tiles:
            v.maps(model)
        self._next_tile = 0
        self._next_view = 0
        self._credit = 0.0
        self._last_ns: int | None = None
        self._tracks: list[_Track] = []
        self._last_palm_ns: int | None = None
        self.stats = {"frames": 0, "palm_runs": 0, "landmark_runs": 0}

    def _palm_views(self) -> tuple[list[PerspectiveView], list[PerspectiveView]]:
        """The views the palm detector always looks through, and the zoomed tiles it looks
        through one per run, in turn (a hand too small for the whole view is found in a tile)."""
        from megovista_core.camera.pinhole import Pinhole

        m = self.model
        p = self.params
        if isinstance(m, Pinhole):
            half = max(m.width, m.height) / 2.0
            fov = 2.0 * np.degrees(np.arctan(half / min(m.fx, m.fy)))
            axis, _ = m.unproject(np.array([(m.width - 1) / 2.0, (m.height - 1) / 2.0]))
            views = [view_towards(axis, fov, PALM_SIZE)]
            tiles = []
            if p.zoom_tiles and not p.static_image_mode:
                for fx in (0.3, 0.7):
                    for fy in (0.3, 0.7):
                        d, _ = m.unproject(np.array([fx * (m.width - 1), fy * (m.height - 1)]))
                        tiles.append(view_towards(d, 2.0 * np.degrees(np.arctan(0.6 * half / m.fx)), PALM_SIZE))
        else:
            lay = p.layout
            views = lower_field_views(ViewLayout(directions_deg=lay.directions_deg, fov_deg=lay.fov_deg,
                                                 size=PALM_SIZE))
            tiles = []
            if p.zoom_tiles and not p.static_image_mode:
                tiles = lower_field_views(ViewLayout(directions_deg=lay.directions_deg, fov_deg=0.6 * lay.fov_deg,
                                                     size=PALM_SIZE))
        turned = []
        for deg in p.palm_rotations_deg:
            if deg % 360:
                c, s_ = np.cos(np.radians(deg)), np.sin(np.radians(deg))
                Rz = np.array([[c, -s_, 0.0], [s_, c, 0.0], [0.0, 0.0, 1.0]])
                turned += [PerspectiveView(v.fish_from_view @ Rz, v.size, v.fov_deg, f"{v.name}_rot{deg}")
                           for v in views]
        return views + turned, tiles

    def close(self) -> None:
        self._tracks = []

    def __enter__(self) -> "MediaPipeDetector":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # ------------------------------------------------------------------ steps
    def _landmark(self, image: NDArray[np.uint8], crop: Crop) -> _Hit:
        patch = crop.render(image, self.model)
        if self.params.clahe:
            patch = equalize(patch)
        self.stats["landmark_runs"] += 1
        lm = self.landmarks(cv2.cvtColor(patch, cv2.COLOR_BGR2RGB))
        uv, lens = crop.to_image(lm.uv, self.model)
        return _Hit(crop, lm, uv, lens & self.model.in_image(uv), lens)

    def _crop_from_landmarks(self, uv: Array, ok: NDArray[np.bool_], turn: Array | None = None) -> Crop | None:
        rays, valid = self.model.unproject(uv)
        if turn is not None:
            rays = rays @ np.asarray(turn, dtype=np.float64).T
        good = ok & valid
        sel = _PALM_SET[good[_PALM_SET]]
        if len(sel) < 5 or not good[0]:
            return None
        knuckles = [k for k in (5, 9, 13) if good[k]]
        if not knuckles:
            return None
        end = rays[knuckles].mean(0)
        end = 0.5 * (end + rays[9]) if good[9] else end
        return Crop.around(rays[sel], rays[0], end, scale=2.0, shift_up=0.1)

    def _crop_from_palm(self, view: PerspectiveView, palm: Palm) -> Crop:
        corners = palm.center + 0.5 * np.array([[-1, -1], [1, -1], [1, 1], [-1, 1]]) * palm.size
        pts = np.vstack([corners, palm.keypoints[[0, 2]]])
        rays = view.view_rays(pts) @ view.fish_from_view.T
        return Crop.around(rays[:4], rays[4], rays[5], scale=2.6, shift_up=0.5)

    def _is_tracked(self, uv_center: Array) -> bool:
        for tr in self._tracks:
            box = keypoint_box(tr.hit.uv, tr.hit.ok, 10**9, 10**9, 0.1)
            if box[0] <= uv_center[0] <= box[2] and box[1] <= uv_center[1] <= box[3]:
                return True
        return False

    def _same_hand(self, a: Array, a_ok: NDArray[np.bool_], b: Array, b_ok: NDArray[np.bool_]) -> bool:
        both = a_ok & b_ok
        if both.sum() < 5:
            return False
        d = float(np.linalg.norm(a[both] - b[both], axis=1).mean())
        diag = max(float(np.linalg.norm(a[both].max(0) - a[both].min(0))),
                   float(np.linalg.norm(b[both].max(0) - b[both].min(0))), 1.0)
        return d < self.params.duplicate_radius * diag

    def _right_evidence(self, lm: Landmarks) -> float:
        """Log-odds that a crop's hand is a right hand: the network's handedness plus, with
        weight ``dorsal_weight``, the chirality of its keypoints seen from the back.

        Seen from behind the knuckles (the wearer's own view of their hands) a right hand's
        index → pinky knuckles turn clockwise about the wrist in the image, a left hand's
        anticlockwise; the network, trained mostly on palms facing the camera, often says
        the opposite on head-worn footage. The cue is the normalised cross product of
        wrist → index knuckle and wrist → little-finger knuckle (image y down), in [-1, 1].
        """
        q = min(max(lm.right, 1e-4), 1 - 1e-4)
        v1, v2 = lm.uv[5] - lm.uv[0], lm.uv[17] - lm.uv[0]
        cross = (v1[0] * v2[1] - v1[1] * v2[0]) / max(float(np.linalg.norm(v1) * np.linalg.norm(v2)), 1e-9)
        return float(np.log(q / (1 - q))) + self.params.dorsal_weight * cross

    def _new_track(self, hit: _Hit) -> _Track:
        e = self._right_evidence(hit.lm)
        return _Track(hit, e, e, 1)

    def detect(self, image: NDArray[np.uint8] | None, timestamp_ns: int = 0, index: int = 0,
               seeds: list[Array] | None = None, turn: Array | None = None) -> list[HandDetection]:
        """Hands in one frame (frames in order unless ``static_image_mode``).

        Args:
            image: (H, W, 3) BGR or (H, W) gray image of the camera's size.
            timestamp_ns: capture time (paces the palm detector).
            index: the frame's index.
            seeds: boxes ``(u0, v0, u1, v1)`` in this camera's pixels where a hand is expected
                (another camera's hand carried over, a hand just lost): each one no live track
                covers is tried with the landmark model before the palm detector.
            turn: (3, 3) ``cam_now_from_cam_prev``, the camera's rotation since the previous
                frame (:func:`~megovista_core.detect.head_motion.camera_turns`): each track's
                crop is predicted from its landmarks turned by it.

        Returns:
            Detections in the camera's pixels.
        """
        if image is None:
            raise ValueError("the mediapipe backend needs the image")
        img = image if image.ndim == 3 else cv2.cvtColor(image, cv2.COLOR_GRAY2BGR)
        p = self.params
        self.stats["frames"] += 1
        if p.static_image_mode:
            self._tracks = []
        # 1. follow the live tracks
        kept: list[_Track] = []
        for tr in self._tracks:
            # Keypoints beyond the image's edge but inside the lens' field still place the crop:
            # a hand that leaves the image partly is followed while enough of it stays in view.
            crop = self._crop_from_landmarks(tr.hit.uv, tr.hit.lens, turn)
            if crop is None:
                continue
            hit = self._landmark(img, crop)
            if hit.lm.presence < p.min_tracking_confidence or hit.ok.sum() < p.min_tracked_keypoints:
                continue
            tr.hit = hit
            tr.last_evidence = self._right_evidence(hit.lm)
            tr.right_evidence += tr.last_evidence
            tr.frames += 1
            if any(self._same_hand(hit.uv, hit.ok, k.hit.uv, k.hit.ok) for k in kept):
                continue
            kept.append(tr)
        self._tracks = kept
        # 2. seeded hands, then new ones
        for box in seeds or ():
            if len(self._tracks) >= p.max_hands:
                break
            box = np.asarray(box, dtype=np.float64)
            if self._is_tracked(0.5 * (box[:2] + box[2:])):
                continue
            hit = self.in_box(img, box)
            if hit is not None and not any(self._same_hand(hit.uv, hit.ok, t.hit.uv, t.hit.ok) for t in self._tracks):
                self._tracks.append(self._new_track(hit))
        if len(self._tracks) < p.max_hands:
            sweep = (p.static_image_mode or self._last_palm_ns is None
                     or timestamp_ns - self._last_palm_ns >= p.palm_interval_s * 1e9)
            if sweep:
                self._last_palm_ns = int(timestamp_ns)
                views = list(self.views)
                if self.tiles:
                    views.append(self.tiles[self._next_tile % len(self.tiles)])
                    self._next_tile += 1
                self._find_new(img, views)
            elif len(self._tracks) < p.expected_hands:
                dt = 0.0 if self._last_ns is None else max(0.0, (timestamp_ns - self._last_ns) * 1e-9)
                self._credit = min(self._credit + p.palm_views_per_s * dt, 4.0)
                cycle = self.views + self.tiles
                k = min(int(self._credit), len(cycle))
                if k:
                    self._credit -= k
                    views = [cycle[(self._next_view + j) % len(cycle)] for j in range(k)]
                    self._next_view += k
                    self._find_new(img, views)
        self._last_ns = int(timestamp_ns)
        return [self._detection(tr) for tr in self._tracks]

    def _confirm(self, img: NDArray[np.uint8], crop: Crop) -> _Hit | None:
        """The landmark model on a candidate crop, then once more on the crop its own landmarks
        predict (the crop tracking will see); None when no hand is present."""
        p = self.params
        hit = self._landmark(img, crop)
        if hit.lm.presence < p.min_tracking_confidence or hit.ok.sum() < _NEW_HAND_KEYPOINTS:
            return None
        refined = self._crop_from_landmarks(hit.uv, hit.ok)
        if refined is not None:
            again = self._landmark(img, refined)
            if again.lm.presence >= p.min_tracking_confidence and again.ok.sum() >= _NEW_HAND_KEYPOINTS:
                return again
        return hit

    def in_box(self, image: NDArray[np.uint8], box: Array) -> _Hit | None:
        """The hand in a box of this camera's pixels, by the landmark model alone (top-down).

        The box's orientation is unknown: the crop (twice the box, square) is tried upright and
        turned by 90°, 180° and 270°, and the most present answer kept.

        Returns:
            The most present answer, or None.
        """
        img = image if image.ndim == 3 else cv2.cvtColor(image, cv2.COLOR_GRAY2BGR)
        box = np.asarray(box, dtype=np.float64)
        corners = np.array([[box[0], box[1]], [box[2], box[1]], [box[2], box[3]], [box[0], box[3]]])
        rays, ok = self.model.unproject(corners)
        c_ray, c_ok = self.model.unproject(0.5 * (box[:2] + box[2:]))
        if not (ok.all() and c_ok):
            return None
        best = None
        base = frame_towards(c_ray, np.array([0.0, -1.0, 0.0]))
        for k in range(4):
            a = 0.5 * np.pi * k
            up = base @ np.array([np.sin(a), -np.cos(a), 0.0])
            R = frame_towards(c_ray, up)
            t = rays @ R
            half = float(np.abs(t[:, :2] / t[:, 2:3]).max())
            hit = self._confirm(img, Crop(R, max(half * 2.0, 1e-3)))
            if hit is not None and (best is None or hit.lm.presence > best.lm.presence):
                best = hit
        return best

    def _find_new(self, img: NDArray[np.uint8], views: list[PerspectiveView]) -> None:
        p = self.params
        found: list[tuple[float, PerspectiveView, Palm]] = []
        for view in views:
            self.stats["palm_runs"] += 1
            v = view.render(img, self.model)
            if p.clahe:
                v = equalize(v)
            for palm in self.palms(cv2.cvtColor(v, cv2.COLOR_BGR2RGB)):
                found.append((palm.score, view, palm))
        found.sort(key=lambda f: -f[0])
        for _, view, palm in found:
            if len(self._tracks) >= p.max_hands:
                break
            centre, ok = view.to_fisheye(palm.center, self.model)
            if not ok or self._is_tracked(centre):
                continue
            hit = self._confirm(img, self._crop_from_palm(view, palm))
            if hit is None or any(self._same_hand(hit.uv, hit.ok, t.hit.uv, t.hit.ok) for t in self._tracks):
                continue
            self._tracks.append(self._new_track(hit))

    def _detection(self, tr: _Track) -> HandDetection:
        m, hit = self.model, tr.hit
        presence = hit.lm.presence
        conf = np.where(hit.ok & hit.in_crop, presence, np.where(hit.ok, 0.5 * presence, 0.0))
        kp = np.concatenate([hit.uv, conf[:, None]], 1)
        box = keypoint_box(hit.uv, hit.ok, m.width, m.height, self.params.box_margin)
        side = "right" if (tr.right_evidence if self.params.track_handedness else tr.last_evidence) >= 0.0 else "left"
        return HandDetection(box, presence, side, kp)


class PerspectiveLandmarker:
    """The backend on one ordinary photograph (a pinhole camera of the image, no tracking)."""

    def __init__(self, params: MediaPipeParams = MediaPipeParams(), max_hands: int = 4) -> None:
        # photographs: no tracking, and no seen-from-behind prior on handedness
        self.params = params.replace({"static_image_mode": True, "max_hands": max_hands, "dorsal_weight": 0.0})
        self._det: dict[tuple[int, int], MediaPipeDetector] = {}

    def _detector(self, image_bgr: NDArray[np.uint8]) -> MediaPipeDetector:
        from megovista_core.camera.pinhole import Pinhole

        H, W = image_bgr.shape[:2]
        det = self._det.get((W, H))
        if det is None:
            # the image's own field of view does not matter for a pinhole seen whole: any focal
            # gives the same view and crops; 60° keeps the tangent plane well conditioned.
            det = self._det[(W, H)] = MediaPipeDetector(Pinhole.from_fov(W, H, 60.0), self.params)
        return det

    def __call__(self, image_bgr: NDArray[np.uint8]) -> list[ViewHand]:
        det = self._detector(image_bgr)
        return [ViewHand(d.keypoints[:, :2], d.handedness, d.score) for d in det.detect(image_bgr)]

    def in_box(self, image_bgr: NDArray[np.uint8], box: Array) -> ViewHand | None:
        """The hand in a given box ``(u0, v0, u1, v1)`` (top-down: the landmark model alone)."""
        det = self._detector(image_bgr)
        hit = det.in_box(image_bgr, box)
        if hit is None:
            return None
        return ViewHand(hit.uv, "right" if det._right_evidence(hit.lm) >= 0 else "left", hit.lm.presence)

    def close(self) -> None:
        self._det = {}

    def __enter__(self) -> "PerspectiveLandmarker":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


__all__ = ["Crop", "MediaPipeDetector", "MediaPipeParams", "PerspectiveLandmarker", "ViewHand", "equalize"]
