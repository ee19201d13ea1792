"""Overlays of tracked hands for people to look at: one frame, and a picture sheet of many.

:func:`draw_hands` draws the 21-keypoint skeletons (DESIGN 4.5 order) of one frame's hands
with each hand's track id, handedness (``L``/``R``) and owner (``W`` wearer, ``O`` other) —
wearer hands in green (left) and cyan (right), other hands in orange, interpolated (``filled``)
hands with thin lines; :func:`contact_sheet` lays tiles out in a grid with the frame number on
each and a legend on top. :class:`SheetCollector` keeps, while the frames stream past, small
copies of about evenly spaced frames (its stride doubles as the sequence grows, so a stream of
unknown length needs bounded memory), which :meth:`SheetCollector.sheet` draws once the
tracks are known. ``megovista detect`` (:mod:`~megovista_core.detect.run`) and the real-data
bench use them.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Iterable, Iterator, Sequence

import cv2
import numpy as np
from numpy.typing import NDArray

from megovista_core.detect.detections import FrameDetections, HandDetection
from megovista_core.params import Params, bad

Image = NDArray[np.uint8]

# The skeleton's bones (DESIGN 4.5): wrist to each finger's base, then along each finger.
BONES: tuple[tuple[int, int], ...] = tuple(
    [(0, 1), (1, 2), (2, 3), (3, 4)]
    + [(a, b) for base in (5, 9, 13, 17) for a, b in ((0, base), (base, base + 1), (base + 1, base + 2),
                                                      (base + 2, base + 3))]
    + [(5, 9), (9, 13), (13, 17)])
COLOURS = {("wearer", "left"): (60, 200, 60), ("wearer", "right"): (230, 200, 40),
           ("other", "left"): (40, 130, 255), ("other", "right"): (40, 130, 255)}  # BGR
UNOWNED = (200, 200, 200)


@dataclass(frozen=True, kw_only=True)
class OverlayParams(Params):
    """Settings of the picture sheet.

    Attributes:
        frames: how many frames the sheet shows (about evenly spaced over the sequence).
        tile_width: each frame is scaled to this width, pixels.
        columns: tiles per row (0: about square).
        min_confidence: keypoints below this confidence are not drawn.
        jpeg_quality: of the written sheet.
    """

    frames: int = 12
    tile_width: int = 320
    columns: int = 0
    min_confidence: float = 0.05
    jpeg_quality: int = 88

    def validate(self) -> None:
        if self.frames < 1:
            raise bad("frames", "must be at least 1")
        if self.tile_width < 32:
            raise bad("tile_width", "must be at least 32 pixels")
        if self.columns < 0:
            raise bad("columns", "must be 0 (automatic) or positive")
        if not 1 <= self.jpeg_quality <= 100:
            raise bad("jpeg_quality", "must lie in [1, 100]")


def as_bgr(image: Image) -> Image:
    """A BGR copy of a gray or BGR image."""
    return cv2.cvtColor(image, cv2.COLOR_GRAY2BGR) if image.ndim == 2 else image.copy()


def hand_colour(h: HandDetection) -> tuple[int, int, int]:
    """The drawing colour of a hand (by owner, and by side for the wearer's)."""
    return COLOURS.get((h.owner, h.handedness), UNOWNED) if h.owner else UNOWNED


def hand_label(h: HandDetection) -> str:
    """``#3 L W``: track id, handedness, owner (``W`` wearer, ``O`` other; ``?`` untracked)."""
    owner = {"wearer": "W", "other": "O"}.get(h.owner or "", "?")
    track = f"#{h.track}" if h.track >= 0 else "#-"
    return f"{track} {h.handedness[:1].upper()} {owner}{' f' if h.filled else ''}"


def _text(img: Image, text: str, org: tuple[int, int], colour: tuple[int, int, int], scale: float) -> None:
    """Text with a dark outline, readable on any background."""
    cv2.putText(img, text, org, cv2.FONT_HERSHEY_SIMPLEX, scale, (0, 0, 0), 3, cv2.LINE_AA)
    cv2.putText(img, text, org, cv2.FONT_HERSHEY_SIMPLEX, scale, colour, 1, cv2.LINE_AA)


def draw_hands(image: Image, hands: Sequence[HandDetection], scale: float = 1.0,
               min_confidence: float = 0.05, labels: Sequence[str] | None = None) -> Image:
    """Draw hands on (a copy of) an image.

    Args:
        image: (H, W) gray or (H, W, 3) BGR, the frame scaled by ``scale`` from the pixels the
            keypoints are in.
        hands: the frame's hands (tracked or not).
        scale: image pixels per keypoint pixel.
        min_confidence: keypoints (and bones) below it are left out.
        labels: each hand's caption instead of :func:`hand_label`'s.

    Returns:
        The BGR overlay.
    """
    out = as_bgr(image)
    font = max(0.3, min(0.6, out.shape[1] / 700))
    for k, h in enumerate(hands):
        colour = hand_colour(h)
        uv = (h.keypoints[:, :2] + 0.5) * scale - 0.5
        ok = (h.keypoints[:, 2] >= min_confidence) & np.all(np.isfinite(uv), axis=1)
        pts = np.round(uv * 4).astype(np.int64)  # 2 fractional bits for cv2's shift
        thick = 1 if h.filled else 2
        for a, b in BONES:
            if ok[a] and ok[b]:
                cv2.line(out, tuple(int(x) for x in pts[a]), tuple(int(x) for x in pts[b]), colour, thick,
                         cv2.LINE_AA, shift=2)
        for j in np.flatnonzero(ok):
            cv2.circle(out, tuple(int(x) for x in pts[j]), 2 * 4, colour, -1, cv2.LINE_AA, shift=2)
        if ok.any():
            # Above the hand; below it for a hand without an owner (a reference drawn beside).
            top = uv[ok][np.argmin(uv[ok, 1])] if h.owner else uv[ok][np.argmax(uv[ok, 1])] + [0, 18]
            org = (int(np.clip(top[0] - 20, 0, out.shape[1] - 60)), int(np.clip(top[1] - 6, 12, out.shape[0] - 2)))
            _text(out, hand_label(h) if labels is None else labels[k], org, colour, font)
    return out


LEGEND: tuple[tuple[str, tuple[int, int, int]], ...] = (
    ("wearer left", COLOURS[("wearer", "left")]), ("wearer right", COLOURS[("wearer", "right")]),
    ("other", COLOURS[("other", "left")]), ("#track L/R W/O, f = filled", (255, 255, 255)))


def contact_sheet(tiles: Sequence[tuple[str, Image]], columns: int = 0,
                  legend: bool | Sequence[tuple[str, tuple[int, int, int]]] = True) -> Image:
    """Tiles in a grid, each with its caption at the top left, and a legend above.

    Args:
        tiles: (caption, BGR image) pairs, of one size.
        columns: tiles per row (0: about square).
        legend: draw the colour legend (:data:`LEGEND`, or these (text, colour) entries) above
            the grid; False: none.
    """
    if not tiles:
        raise ValueError("a contact sheet needs at least one tile")
    th, tw = tiles[0][1].shape[:2]
    n = len(tiles)
    cols = columns or int(np.ceil(np.sqrt(n)))
    rows = int(np.ceil(n / cols))
    top = 24 if legend else 0
    sheet = np.full((top + rows * th, cols * tw, 3), 32, np.uint8)
    for k, (caption, img) in enumerate(tiles):
        r, c = divmod(k, cols)
        tile = as_bgr(img)
        if tile.shape[:2] != (th, tw):
            tile = cv2.resize(tile, (tw, th), interpolation=cv2.INTER_AREA)
        sheet[top + r * th: top + (r + 1) * th, c * tw:(c + 1) * tw] = tile
        cv2.rectangle(sheet, (c * tw, top + r * th), ((c + 1) * tw - 1, top + (r + 1) * th - 1), (16, 16, 16), 1)
        _text(sheet, caption, (c * tw + 5, top + r * th + 16), (255, 255, 255), 0.45)
    if legend:
        x = 6
        for text, colour in (LEGEND if legend is True else legend):
            _text(sheet, text, (x, 17), colour, 0.45)
            x += 12 + cv2.getTextSize(text, cv2.FONT_HERSHEY_SIMPLEX, 0.45, 1)[0][0]
    return sheet


@dataclass
class SheetCollector:
    """Small copies of about evenly spaced frames of a stream, for a picture sheet.

    Wrap the frame iterator with :meth:`watch`. With ``total`` (the expected number of
    frames) the ``frames`` evenly spaced indices over it are kept; besides, and alone when the
    length is unknown, every ``stride``-th frame is kept at ``tile_width`` and when twice
    ``frames`` are kept every other is dropped and the stride doubles. :meth:`sheet` shows
    the planned frames when they all came, else ``frames`` evenly among those kept.

    Attributes:
        params: the sheet's settings.
        total: the expected number of frames, or None.
        kept: frame index -> (small BGR copy, scale), the stride's.
        planned: the same for the planned indices.
    """

    params: OverlayParams = field(default_factory=OverlayParams)
    total: int | None = None
    kept: dict[int, tuple[Image, float]] = field(default_factory=dict)
    planned: dict[int, tuple[Image, float]] = field(default_factory=dict)
    stride: int = 1

    def __post_init__(self) -> None:
        self._plan = set(self.plan)

    @property
    def plan(self) -> list[int]:
        """The evenly spaced indices over ``total`` (empty when it is unknown)."""
        if not self.total:
            return []
        n = min(self.params.frames, self.total)
        return sorted(set(np.round(np.linspace(0, self.total - 1, n)).astype(int).tolist()))

    def _small(self, image: Image) -> tuple[Image, float]:
        s = self.params.tile_width / image.shape[1]
        small = cv2.resize(image, (self.params.tile_width, max(1, int(round(image.shape[0] * s)))),
                           interpolation=cv2.INTER_AREA)
        return as_bgr(small), s

    def add(self, index: int, image: Image | None) -> None:
        """Offer frame ``index`` (in order)."""
        if image is None:
            return
        if index in self._plan:
            self.planned[index] = self._small(image)
        if index % self.stride:
            return
        self.kept[index] = self.planned.get(index) or self._small(image)
        if len(self.kept) >= 2 * self.params.frames:
            self.stride *= 2
            self.kept = {i: v for i, v in self.kept.items() if i % self.stride == 0}

    def watch(self, frames: Iterable[tuple[int, int, Image | None]]) -> Iterator[tuple[int, int, Image | None]]:
        """Pass ``(timestamp_ns, index, image)`` frames through, keeping copies on the side."""
        for t, i, image in frames:
            self.add(int(i), image)
            yield t, i, image

    def chosen(self) -> list[int]:
        """The frame indices the sheet shows (see the class docstring)."""
        plan = self.plan
        if plan and all(i in self.planned for i in plan):
            return plan
        idx = sorted(self.kept)
        if len(idx) <= self.params.frames:
            return idx
        pick = np.round(np.linspace(0, len(idx) - 1, self.params.frames)).astype(int)
        return [idx[k] for k in sorted(set(pick.tolist()))]

    def sheet(self, frames: Sequence[FrameDetections]) -> Image | None:
        """The sheet of the chosen frames with their hands (``frames`` indexed like the stream);
        None when no image was kept."""
        tiles = []
        for i in self.chosen():
            img, s = self.planned.get(i) or self.kept[i]
            hands = frames[i].hands if i < len(frames) else []
            tiles.append((f"frame {i}", draw_hands(img, hands, s, self.params.min_confidence)))
        return contact_sheet(tiles, self.params.columns) if tiles else None


def write_sheet(path: str, sheet: Image, quality: int = 88) -> None:
    """Write a sheet as JPEG (raises OSError when it cannot be written)."""
    ok, buf = cv2.imencode(".jpg", sheet, [cv2.IMWRITE_JPEG_QUALITY, int(quality)])
    if not ok:
        raise OSError(f"cannot encode the sheet for {path}")
    with open(path, "wb") as f:
        f.write(buf.tobytes())


__all__ = ["BONES", "LEGEND", "OverlayParams", "SheetCollector", "contact_sheet", "draw_hands", "hand_colour",
           "hand_label", "write_sheet"]
