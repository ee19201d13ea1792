"""Vectorised ray-casting renderer of the simulated room and people through KB fisheyes.

Per camera the pixel rays are computed once (Kannala–Brandt unprojection) and grouped into
16×16 tiles; each object is tested only against the tiles whose cone meets its bounding
sphere. Static surfaces are textured from a mip-mapped atlas (trilinear, footprint from
distance, pixel angle and incidence); skin and cloth get a fixed procedural texture in their
own frame. Lambertian shading from the room's lights, lens vignetting and sensor noise.
Pixels beyond the lens' 95° half-field are black.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import NDArray

from megovista_core.camera.kannala_brandt import KannalaBrandt
from megovista_core.geometry.se3 import Rigid3
from megovista_core.sim.raytrace import cull_tiles, trace
from megovista_core.sim.bodies import Group
from megovista_core.sim.rig_model import FOV_HALF_DEG
from megovista_core.sim.scene import ROOM_HI, ROOM_LO, StaticScene
from megovista_core.sim.textures import MIP_LEVELS

TILE = 16
F32 = np.float32


@dataclass
class CameraRays:
    """Precomputed rays of one camera, valid pixels only, in tile order.

    Attributes:
        model: the camera. rays: (N, 3) unit rays, camera frame. pix: (N,) flat pixel index.
        tile_ptr: (n_tiles + 1,) start of each tile's rays. tile_dir: (n_tiles, 3) mean ray.
        tile_cos: (n_tiles,) cosine of the tile cone's half-angle.
        pixel_angle: (N,) angular pixel size, radians. vignette: (N,) gain.
    """

    model: KannalaBrandt
    rays: NDArray
    pix: NDArray
    tile_ptr: NDArray
    tile_dir: NDArray
    tile_half: NDArray
    pixel_angle: NDArray
    vignette: NDArray

    @staticmethod
    def build(model: KannalaBrandt) -> "CameraRays":
        rays, valid = model.pixel_grid_rays()
        theta = np.arccos(np.clip(rays[..., 2], -1, 1))
        valid &= theta <= np.radians(FOV_HALF_DEG)
        H, W = valid.shape
        # Angular size of a pixel from the neighbour in x.
        nb, _ = model.unproject(np.stack(np.meshgrid(np.arange(W) + 1.0, np.arange(H)), -1))
        pa = np.arccos(np.clip((rays * nb).sum(-1), -1, 1))
        ty, tx = np.meshgrid(np.arange(H) // TILE, np.arange(W) // TILE, indexing="ij")
        tile_id = (ty * ((W + TILE - 1) // TILE) + tx)[valid]
        flat = np.flatnonzero(valid.ravel())
        order = np.argsort(tile_id, kind="stable")
        tile_id = tile_id[order]
        flat = flat[order]
        r = rays.reshape(-1, 3)[flat]
        uniq, start = np.unique(tile_id, return_index=True)
        ptr = np.append(start, len(flat))
        tdir = np.add.reduceat(r, start, axis=0)
        tdir /= np.linalg.norm(tdir, axis=1, keepdims=True)
        cosang = np.minimum.reduceat((r * np.repeat(tdir, np.diff(ptr), axis=0)).sum(1), start)
        half = np.arccos(np.clip(cosang, -1, 1)) + 1e-3
        th = theta.ravel()[flat]
        vig = 1.0 - 0.22 * (th / np.radians(FOV_HALF_DEG)) ** 2
        return CameraRays(model, r.astype(F32), flat, ptr, tdir.astype(F32), half.astype(F32),
                          pa.ravel()[flat].astype(F32), vig.astype(F32))


@dataclass
class RenderOutput:
    """image: (H, W, 3) uint8 BGR; range: (H, W) float32 metres (inf: none);
    ids: (H, W) int16 (0 static scene, hand ids 1.., bodies 100..; -1 outside the lens)."""

    image: NDArray
    range: NDArray
    ids: NDArray


def _remap_points(img: NDArray, x: NDArray, y: NDArray, cols: int = 2048) -> NDArray:
    """Bilinear samples of ``img`` at N points (cv2.remap needs 2-D maps under 32767 rows)."""
    n = len(x)
    rows = (n + cols - 1) // cols
    mx = np.zeros(rows * cols, F32)
    my = np.zeros(rows * cols, F32)
    mx[:n] = x
    my[:n] = y
    out = cv2.remap(img, mx.reshape(rows, cols), my.reshape(rows, cols), cv2.INTER_LINEAR,
                    borderMode=cv2.BORDER_REPLICATE)
    return out.reshape(rows * cols, -1)[:n]


class Renderer:
    """Renders a :class:`StaticScene` plus dynamic :class:`Group` s for several cameras."""

    AMBIENT = 0.38

    def __init__(self, scene: StaticScene, models: dict[str, KannalaBrandt], seed: int) -> None:
        self.scene = scene
        self.cams = {name: CameraRays.build(m) for name, m in models.items()}
        rng = np.random.default_rng([seed, 11])
        k = 40
        dirs = rng.normal(size=(k, 3))
        dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
        wavelength = rng.uniform(0.002, 0.012, k)
        self.waves = dirs * (2 * np.pi / wavelength)[:, None]
        self.wave_phase = rng.uniform(0, 2 * np.pi, k)
        self.wave_amp = rng.uniform(0.5, 1.0, k) * 0.35 / k * 4
        self.levels = [lv.astype(np.float32) for lv in scene.atlas.levels]
        self.seed = seed
        sc = scene
        self._static = (ROOM_LO.astype(np.float64), ROOM_HI.astype(np.float64), sc.room_faces,
                        sc.box_center, sc.box_half, np.ascontiguousarray(sc.box_R), sc.box_faces)
        self._faces = (sc.face_texel, sc.atlas.offsets[sc.face_tex].astype(np.float64),
                       sc.atlas.sizes[sc.face_tex].astype(np.float64))

    def render(self, name: str, world_from_cam: Rigid3, groups: list[Group], noise_key: int,
               noise_sigma: float = 1.8) -> RenderOutput:
        """Render one camera.

        Args:
            name: camera name.
            world_from_cam: the camera's pose.
            groups: people's parts at this instant.
            noise_key: seeds the sensor noise (frame, camera).
            noise_sigma: sensor noise, digital numbers.
        """
        cam = self.cams[name]
        sc = self.scene
        R = world_from_cam.R
        o = world_from_cam.t
        tdir = cam.tile_dir.astype(np.float64) @ R.T
        half = cam.tile_half.astype(np.float64)
        tb = cull_tiles(tdir, half, o, sc.box_center, sc.box_radius)
        cap = _flatten_caps(groups)
        ell = _flatten_ells(groups)
        tc = cull_tiles(tdir, half, o, 0.5 * (cap[0] + cap[1]),
                        0.5 * np.linalg.norm(cap[1] - cap[0], axis=1) + cap[2])
        te = cull_tiles(tdir, half, o, ell[0], ell[2].max(axis=1) if len(ell[2]) else np.zeros(0))
        gR = np.array([g.frame_R for g in groups]).reshape(-1, 3, 3)
        go = np.array([g.frame_o for g in groups]).reshape(-1, 3)
        gs = np.array([g.texture_scale for g in groups], np.float64)
        gid = np.array([g.gid for g in groups], np.int16)
        if len(groups) == 0:
            gR, go, gs, gid = np.eye(3)[None], np.zeros((1, 3)), np.ones(1), np.zeros(1, np.int16)
        N = len(cam.rays)
        out_t = np.empty(N, np.float32)
        out_id = np.empty(N, np.int16)
        out_static = np.empty(N, np.uint8)
        out_u = np.zeros(N, np.float32)
        out_v = np.zeros(N, np.float32)
        out_level = np.zeros(N, np.float32)
        out_alb = np.zeros((N, 3), np.float32)
        out_shade = np.empty(N, np.float32)
        trace(cam.rays, cam.tile_ptr, cam.pixel_angle, R, o, *self._static, tb[0], tb[1],
              cap[0], cap[1], cap[2], cap[3], cap[4], tc[0], tc[1],
              ell[0], ell[1], ell[2], ell[3], ell[4], te[0], te[1],
              gR, go, gs, gid, *self._faces, float(MIP_LEVELS),
              self.waves, self.wave_phase, self.wave_amp, sc.lights, 0.9 * sc.light_power,
              self.AMBIENT, out_t, out_id, out_static, out_u, out_v, out_level, out_alb, out_shade)
        stat = np.flatnonzero(out_static)
        out_alb[stat] = self._sample_trilinear(out_u[stat], out_v[stat], out_level[stat])
        val = out_alb * (out_shade * cam.vignette)[:, None]
        rng = np.random.default_rng([self.seed, noise_key])
        val += rng.standard_normal(val.shape, dtype=F32) * F32(noise_sigma)
        H, W = cam.model.height, cam.model.width
        img = np.zeros((H * W, 3), np.uint8)
        img[cam.pix] = np.clip(val + 0.5, 0, 255).astype(np.uint8)
        rng_img = np.full(H * W, np.inf, F32)
        rng_img[cam.pix] = out_t
        id_img = np.full(H * W, -1, np.int16)
        id_img[cam.pix] = out_id
        return RenderOutput(img.reshape(H, W, 3), rng_img.reshape(H, W), id_img.reshape(H, W))

    def _sample_trilinear(self, u: NDArray, v: NDArray, level: NDArray) -> NDArray:
        out = np.zeros((len(u), 3), F32)
        lf = np.floor(level).astype(np.int64)
        frac = (level - lf).astype(F32)
        for lv in range(MIP_LEVELS):
            for which, w in ((lf == lv, 1 - frac), (lf + 1 == lv, frac)):
                sel = np.flatnonzero(which)
                if len(sel) == 0:
                    continue
                # cv2.pyrDown keeps the even samples: level-l texel j sits at level-0 texel 2^l·j.
                s = float(1 << lv)
                samp = _remap_points(self.levels[lv], u[sel] / s, v[sel] / s)
                out[sel] += samp * w[sel, None]
        return out


def _flatten_caps(groups: list[Group]) -> tuple[NDArray, ...]:
    a = [g.cap_a for g in groups]
    if not a or sum(len(x) for x in a) == 0:
        z = np.zeros((0, 3))
        return z, z, np.zeros(0), np.zeros(0, np.int64), z
    return (np.concatenate(a), np.concatenate([g.cap_b for g in groups]),
            np.concatenate([g.cap_r for g in groups]),
            np.concatenate([np.full(len(g.cap_a), i, np.int64) for i, g in enumerate(groups)]),
            np.concatenate([g.cap_albedo for g in groups]))


def _flatten_ells(groups: list[Group]) -> tuple[NDArray, ...]:
    c = [g.ell_c for g in groups]
    if not c or sum(len(x) for x in c) == 0:
        z = np.zeros((0, 3))
        return z, np.zeros((0, 3, 3)), z, np.zeros(0, np.int64), z
    return (np.concatenate(c), np.concatenate([g.ell_R for g in groups]),
            np.concatenate([g.ell_s for g in groups]),
            np.concatenate([np.full(len(g.ell_c), i, np.int64) for i, g in enumerate(groups)]),
            np.concatenate([g.ell_albedo for g in groups]))
