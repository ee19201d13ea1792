"""Procedural textures for the simulated room, packed into one mip-mapped atlas.

Textures look like indoor surfaces — painted walls with posters and marks, wood, fabric,
printed boxes — with structure at several scales so that corners, blobs and edges exist for
feature matching, and band-limited (blurred at ~1 texel) so bilinear sampling does not alias.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import NDArray

MIP_LEVELS = 4
PAD = 16  # texels of border around every texture in the atlas (survives 3 mip levels)


def _noise(rng: np.random.Generator, h: int, w: int, scales: tuple[float, ...]) -> NDArray:
    """Multi-octave smooth noise in [-1, 1] (sum of upsampled random grids)."""
    out = np.zeros((h, w), np.float32)
    total = 0.0
    for k, s in enumerate(scales):
        gh, gw = max(2, int(h / s) + 2), max(2, int(w / s) + 2)
        g = rng.standard_normal((gh, gw)).astype(np.float32)
        up = cv2.resize(g, (int(gw * s), int(gh * s)), interpolation=cv2.INTER_CUBIC)[:h, :w]
        amp = 1.0 / (k + 1)
        out += amp * up
        total += amp
    out /= total * 1.5
    return np.clip(out, -1, 1)


def make_texture(rng: np.random.Generator, h: int, w: int, kind: str, base_bgr: tuple[float, ...]) -> NDArray:
    """One texture, uint8 (h, w, 3) BGR.

    Args:
        rng: random generator.
        h, w: size in texels.
        kind: ``wall``, ``floor``, ``wood``, ``fabric``, ``object`` or ``ceiling``.
        base_bgr: base colour, 0–255.
    """
    base = np.array(base_bgr, np.float32)
    img = np.empty((h, w, 3), np.float32)
    img[:] = base
    scale = {"wall": (80, 25, 8), "ceiling": (120, 30), "floor": (60, 15, 4), "wood": (40, 10, 3),
             "fabric": (20, 5, 2), "object": (30, 8, 3), "books": (30, 6)}[kind]
    n = _noise(rng, h, w, scale)
    img *= (1.0 + 0.25 * n)[..., None]
    area = h * w
    if kind == "wood":
        yy = np.arange(h, dtype=np.float32)[:, None]
        grain = np.sin(yy / rng.uniform(3, 7) + 3 * _noise(rng, h, w, (60, 20)))
        img *= (1.0 + 0.12 * grain)[..., None]
    if kind == "books":
        x = 0
        while x < w:
            bw = int(rng.uniform(8, 30))
            img[:, x:x + bw] = rng.uniform(30, 220, 3) * (1.0 + 0.25 * n[:, x:x + bw, None])
            top = int(rng.uniform(0, 0.3 * h))
            img[:top, x:x + bw] *= 0.25
            img[:, x:x + 1] *= 0.4
            x += bw
    if kind == "floor":
        tile = int(rng.uniform(60, 110))
        img[::tile, :] *= 0.55
        img[:, ::tile] *= 0.55
    n_shapes = {"wall": area // 9000, "ceiling": area // 40000, "floor": area // 12000,
                "wood": area // 20000, "fabric": area // 15000, "books": area // 4000, "object": max(3, area // 2500)}[kind]
    for _ in range(int(n_shapes)):
        color = tuple(float(c) for c in rng.uniform(20, 235, 3))
        cx, cy = int(rng.uniform(0, w)), int(rng.uniform(0, h))
        r = rng.uniform(4, 40 if kind != "object" else 15)
        shape = rng.integers(0, 5)
        if shape == 0:
            cv2.circle(img, (cx, cy), int(r), color, -1, cv2.LINE_AA)
        elif shape == 1:
            cv2.rectangle(img, (cx, cy), (int(cx + 2 * r * rng.uniform(0.5, 2)),
                                          int(cy + 2 * r * rng.uniform(0.5, 2))), color, -1, cv2.LINE_AA)
        elif shape == 2:
            cv2.line(img, (cx, cy), (int(cx + rng.uniform(-4, 4) * r), int(cy + rng.uniform(-4, 4) * r)),
                     color, int(rng.integers(1, 5)), cv2.LINE_AA)
        elif shape == 3:
            pts = (np.array([cx, cy]) + rng.uniform(-2 * r, 2 * r, (int(rng.integers(3, 6)), 2))).astype(np.int32)
            cv2.fillPoly(img, [pts], color, cv2.LINE_AA)
        else:
            cv2.ellipse(img, (cx, cy), (int(r), int(r * rng.uniform(0.3, 1))), float(rng.uniform(0, 180)),
                        0, 360, color, int(rng.integers(1, 4)), cv2.LINE_AA)
    if kind == "wall":  # a few framed posters
        for _ in range(max(1, area // 150000)):
            pw, ph = int(rng.uniform(60, 160)), int(rng.uniform(60, 160))
            x0, y0 = int(rng.uniform(0, max(1, w - pw))), int(rng.uniform(0, max(1, h - ph)))
            poster = 128 + 110 * _noise(rng, ph, pw, (12, 4))[..., None] * rng.uniform(0.3, 1.0, 3)
            img[y0:y0 + ph, x0:x0 + pw] = poster[: img[y0:y0 + ph].shape[0], : img[:, x0:x0 + pw].shape[1]]
            cv2.rectangle(img, (x0, y0), (x0 + pw, y0 + ph), (30, 30, 30), 3)
    img = cv2.GaussianBlur(img, (0, 0), 0.8)
    return np.clip(img, 0, 255).astype(np.uint8)


@dataclass
class Atlas:
    """Textures packed in one image with a mip pyramid.

    Attributes:
        levels: mip levels, level 0 full resolution, uint8 (H, W, 3) each.
        offsets: (n, 2) texel offset (x0, y0) of each texture in level 0.
        sizes: (n, 2) texture size (w, h) in texels.
    """

    levels: list[NDArray]
    offsets: NDArray
    sizes: NDArray


def pack_atlas(textures: list[NDArray], width: int = 4096) -> Atlas:
    """Shelf-pack textures (tallest first) with a replicated border of ``PAD`` texels."""
    order = sorted(range(len(textures)), key=lambda i: -textures[i].shape[0])
    offsets = np.zeros((len(textures), 2), np.int64)
    sizes = np.array([[t.shape[1], t.shape[0]] for t in textures], np.int64)
    x = y = shelf = 0
    for i in order:
        w, h = sizes[i] + 2 * PAD
        if w > width:
            raise ValueError(f"texture {i} ({w} texels) wider than the atlas")
        if x + w > width:
            x, y, shelf = 0, y + shelf, 0
        offsets[i] = (x + PAD, y + PAD)
        x += w
        shelf = max(shelf, h)
    H = int(y + shelf)
    H = (H + (1 << MIP_LEVELS) - 1) // (1 << MIP_LEVELS) * (1 << MIP_LEVELS)
    atlas = np.zeros((H, width, 3), np.uint8)
    for i, t in enumerate(textures):
        x0, y0 = offsets[i]
        padded = cv2.copyMakeBorder(t, PAD, PAD, PAD, PAD, cv2.BORDER_REPLICATE)
        atlas[y0 - PAD:y0 - PAD + padded.shape[0], x0 - PAD:x0 - PAD + padded.shape[1]] = padded
    levels = [atlas]
    for _ in range(1, MIP_LEVELS):
        levels.append(cv2.pyrDown(levels[-1]))
    return Atlas(levels, offsets, sizes)
