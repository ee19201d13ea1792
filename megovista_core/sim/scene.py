"""The simulated room: walls, floor, ceiling and furniture as textured boxes.

The wearer sits at a table (``origin_xy``, facing +x). Around them stand shelves with books,
a cabinet, a chair, a door and objects on the table that can hide the hands. Every box face
has its own texture in one atlas, so the same point looks the same from every camera.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from megovista_core.sim.textures import Atlas, make_texture, pack_atlas

Array = NDArray[np.float64]

ROOM_LO = np.array([0.0, 0.0, 0.0])
ROOM_HI = np.array([5.0, 4.0, 2.7])
TABLE_TOP_Z = 0.75


@dataclass
class StaticScene:
    """Boxes and their textures.

    Attributes:
        box_center, box_half: (B, 3) metres. box_R: (B, 3, 3) world_from_box.
        box_faces: (B, 6) face-table index per box face (``2·axis + positive``).
        room_faces: (6,) face-table index of the room's interior faces.
        face_texel: (F,) metres per texel. face_tex: (F,) texture index in the atlas.
        atlas: the textures.
        lights: (L, 3) point light positions; light_power: (L,).
    """

    box_center: Array
    box_half: Array
    box_R: Array
    box_faces: NDArray[np.int64]
    room_faces: NDArray[np.int64]
    face_texel: Array
    face_tex: NDArray[np.int64]
    atlas: Atlas
    lights: Array
    light_power: Array

    @property
    def box_radius(self) -> Array:
        return np.linalg.norm(self.box_half, axis=1)


def _rz(a: float) -> Array:
    return np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1.0]])


def build_scene(seed: int, origin_xy: Array, texture_scale: float = 1.0) -> StaticScene:
    """Lay out and texture the room.

    Args:
        seed: layout and texture seed (the room differs per episode seed).
        origin_xy: the wearer's seat, metres.
        texture_scale: texel size multiplier (>1 for coarser, faster textures).
    """
    rng = np.random.default_rng([seed, 7])
    ox, oy = float(origin_xy[0]), float(origin_xy[1])
    boxes: list[tuple[Array, Array, float, str, tuple[float, float, float], float]] = []

    def box(center, size, yaw=0.0, kind="object", color=None, texel=0.003):
        c = tuple(rng.uniform(60, 200, 3)) if color is None else color
        boxes.append((np.asarray(center, float), np.asarray(size, float) / 2, yaw, kind, c, texel))

    # Table in front of the wearer; its top surface is at TABLE_TOP_Z.
    tx, ty = ox + 0.62, oy
    box((tx, ty, TABLE_TOP_Z - 0.02), (0.8, 1.5, 0.04), kind="wood", color=(70, 110, 150), texel=0.002)
    for sx in (-0.36, 0.36):
        for sy in (-0.7, 0.7):
            box((tx + sx, ty + sy, (TABLE_TOP_Z - 0.04) / 2), (0.05, 0.05, TABLE_TOP_Z - 0.04),
                kind="wood", color=(50, 80, 110))
    # Objects on the table (books, boxes, a mug-sized block) that can occlude the hands.
    for _ in range(int(rng.integers(4, 8))):
        sz = np.array([rng.uniform(0.05, 0.25), rng.uniform(0.05, 0.25), rng.uniform(0.03, 0.18)])
        px = tx + rng.uniform(-0.3, 0.3)
        py = ty + rng.uniform(-0.6, 0.6)
        box((px, py, TABLE_TOP_Z + sz[2] / 2), sz, yaw=rng.uniform(-0.6, 0.6), kind="object",
            texel=0.0015)
    # Bookshelf on the far wall with books.
    shelf_y = float(rng.uniform(0.8, 3.2))
    sx0 = ROOM_HI[0] - 0.2
    box((sx0, shelf_y, 0.95), (0.36, 1.6, 0.03), kind="wood")
    for z in (0.02, 0.45, 0.9, 1.35, 1.85):
        box((sx0, shelf_y, z), (0.36, 1.6, 0.03), kind="wood", color=(60, 95, 135))
        if z < 1.8:  # one row of books per shelf, as a box with a book-spine texture
            h = rng.uniform(0.22, 0.36)
            box((sx0 - 0.03, shelf_y, z + 0.015 + h / 2), (0.25, 1.5, h), kind="books", texel=0.002)
    for side in (-0.8, 0.8):
        box((sx0, shelf_y + side, 0.95), (0.36, 0.03, 1.9), kind="wood")
    # Cabinet and chair.
    box((rng.uniform(1.0, 3.5), 0.3, 0.45), (0.9, 0.5, 0.9), kind="wood", color=(110, 130, 160))
    cx, cy = tx + 0.75, ty + rng.uniform(-0.3, 0.3)
    box((cx, cy, 0.45), (0.45, 0.45, 0.04), kind="fabric")
    box((cx + 0.2, cy, 0.75), (0.04, 0.45, 0.6), kind="fabric")
    # Door on the near-left wall, radiator under a window frame.
    box((float(rng.uniform(0.8, 2.5)), ROOM_HI[1] - 0.02, 1.0), (0.9, 0.04, 2.0), kind="wood",
        color=(120, 150, 180))
    box((0.05, float(rng.uniform(1.0, 3.0)), 0.5), (0.08, 1.0, 0.6), kind="object", color=(200, 200, 200),
        texel=0.004)

    textures: list[NDArray] = []
    face_texel: list[float] = []
    face_tex: list[int] = []

    def add_face(w_m: float, h_m: float, texel: float, kind: str, color) -> int:
        texel *= texture_scale
        w = max(8, int(np.ceil(w_m / texel)))
        h = max(8, int(np.ceil(h_m / texel)))
        while w > 4096 - 64 or h > 2048:
            texel *= 1.25
            w = max(8, int(np.ceil(w_m / texel)))
            h = max(8, int(np.ceil(h_m / texel)))
        textures.append(make_texture(rng, h, w, kind, color))
        face_texel.append(texel)
        face_tex.append(len(textures) - 1)
        return len(face_tex) - 1

    size = ROOM_HI - ROOM_LO
    room_faces = np.zeros(6, np.int64)
    for axis in range(3):
        b, c = (axis + 1) % 3, (axis + 2) % 3
        for positive in (0, 1):
            if axis == 2:
                kind, color = ("floor", (90, 120, 140)) if positive == 0 else ("ceiling", (215, 220, 225))
            else:
                kind, color = "wall", tuple(rng.uniform(120, 210, 3))
            room_faces[2 * axis + positive] = add_face(size[b], size[c], 0.006, kind, color)
    box_faces = np.zeros((len(boxes), 6), np.int64)
    for i, (_, half, _, kind, color, texel) in enumerate(boxes):
        for axis in range(3):
            b, c = (axis + 1) % 3, (axis + 2) % 3
            for positive in (0, 1):
                box_faces[i, 2 * axis + positive] = add_face(2 * half[b], 2 * half[c], texel, kind, color)
    atlas = pack_atlas(textures)
    lights = np.array([[tx, ty, 2.6], [ox - 1.0, oy + 1.0, 2.5], [3.5, 1.0, 2.6]])
    return StaticScene(
        box_center=np.array([b[0] for b in boxes]), box_half=np.array([b[1] for b in boxes]),
        box_R=np.array([_rz(b[2]) for b in boxes]), box_faces=box_faces, room_faces=room_faces,
        face_texel=np.array(face_texel), face_tex=np.array(face_tex), atlas=atlas, lights=lights,
        light_power=np.array([1.0, 0.5, 0.5]))
