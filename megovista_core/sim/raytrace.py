"""The renderer's compiled core (numba): ray casting, surface geometry and lighting.

One kernel traces every pixel ray of a camera against the room (an axis-aligned box seen
from inside), oriented boxes, capsules and ellipsoids, using per-tile candidate lists built
by cone culling, and returns per ray: hit distance, what was hit, atlas coordinates and
mip level for static surfaces, the procedural albedo of skin and cloth, and the Lambertian
shading of the scene's lights. Distances are metres along unit rays.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit, prange

KIND_ROOM, KIND_BOX, KIND_CAPSULE, KIND_ELLIPSOID = 0, 1, 2, 3


@njit(cache=True, fastmath=True, inline="always")
def hit_capsule(ox, oy, oz, dx, dy, dz, ax, ay, az, bx, by, bz, r):
    """Distance to a capsule (segment a–b, radius r) along a unit ray, or inf."""
    bax, bay, baz = bx - ax, by - ay, bz - az
    oax, oay, oaz = ox - ax, oy - ay, oz - az
    baba = bax * bax + bay * bay + baz * baz
    bard = bax * dx + bay * dy + baz * dz
    baoa = bax * oax + bay * oay + baz * oaz
    rdoa = dx * oax + dy * oay + dz * oaz
    oaoa = oax * oax + oay * oay + oaz * oaz
    A = baba - bard * bard
    B = baba * rdoa - baoa * bard
    C = baba * oaoa - baoa * baoa - r * r * baba
    h = B * B - A * C
    if h < 0.0:
        return np.inf
    if A > 1e-12:
        t = (-B - math.sqrt(h)) / A
        y = baoa + t * bard
        if y > 0.0 and y < baba:
            return t if t > 0.0 else np.inf
        if y <= 0.0:
            cx, cy, cz = oax, oay, oaz
        else:
            cx, cy, cz = ox - bx, oy - by, oz - bz
    else:
        # Ray parallel to the axis: the nearer cap.
        cx, cy, cz = (oax, oay, oaz) if rdoa * baba - baoa * bard > 0 else (ox - bx, oy - by, oz - bz)
    bb = dx * cx + dy * cy + dz * cz
    cc = cx * cx + cy * cy + cz * cz - r * r
    hh = bb * bb - cc
    if hh < 0.0:
        return np.inf
    t = -bb - math.sqrt(hh)
    return t if t > 0.0 else np.inf


@njit(cache=True, fastmath=True, inline="always")
def hit_box(ox, oy, oz, dx, dy, dz, c, h, R):
    """Entry distance and face (2·axis + outward-positive) of an oriented box, or (inf, -1)."""
    px, py, pz = ox - c[0], oy - c[1], oz - c[2]
    lo = (px * R[0, 0] + py * R[1, 0] + pz * R[2, 0], px * R[0, 1] + py * R[1, 1] + pz * R[2, 1],
          px * R[0, 2] + py * R[1, 2] + pz * R[2, 2])
    ld = (dx * R[0, 0] + dy * R[1, 0] + dz * R[2, 0], dx * R[0, 1] + dy * R[1, 1] + dz * R[2, 1],
          dx * R[0, 2] + dy * R[1, 2] + dz * R[2, 2])
    tn = -np.inf
    tf = np.inf
    face = -1
    for a in range(3):
        if abs(ld[a]) < 1e-12:
            if lo[a] < -h[a] or lo[a] > h[a]:
                return np.inf, -1
            continue
        inv = 1.0 / ld[a]
        t1 = (-h[a] - lo[a]) * inv
        t2 = (h[a] - lo[a]) * inv
        if t1 > t2:
            t1, t2 = t2, t1
        if t1 > tn:
            tn = t1
            face = 2 * a + (1 if ld[a] < 0 else 0)
        if t2 < tf:
            tf = t2
    if tn <= tf and tn > 1e-6:
        return tn, face
    return np.inf, -1


@njit(cache=True, fastmath=True, inline="always")
def hit_ellipsoid(ox, oy, oz, dx, dy, dz, c, R, s):
    """Distance to an ellipsoid (centre c, world_from_local R, semi-axes s), or inf."""
    px, py, pz = ox - c[0], oy - c[1], oz - c[2]
    A = 0.0
    B = 0.0
    C = -1.0
    for a in range(3):
        ol = (px * R[0, a] + py * R[1, a] + pz * R[2, a]) / s[a]
        dl = (dx * R[0, a] + dy * R[1, a] + dz * R[2, a]) / s[a]
        A += dl * dl
        B += dl * ol
        C += ol * ol
    h = B * B - A * C
    if h < 0.0:
        return np.inf
    t = (-B - math.sqrt(h)) / A
    return t if t > 0.0 else np.inf


@njit(cache=True, fastmath=True, parallel=True)
def trace(rays, tile_ptr, pixel_angle, Rwc, o, room_lo, room_hi, room_faces,
          box_c, box_h, box_R, box_faces, tb_ptr, tb_idx,
          cap_a, cap_b, cap_r, cap_group, cap_albedo, tc_ptr, tc_idx,
          ell_c, ell_R, ell_s, ell_group, ell_albedo, te_ptr, te_idx,
          group_R, group_o, group_scale, group_id,
          face_texel, face_off, face_size, n_levels,
          waves, wave_phase, wave_amp, lights, light_power, ambient,
          out_t, out_id, out_static, out_u, out_v, out_level, out_albedo, out_shade):
    """Trace every ray of a camera (see the module docstring for the outputs).

    ``out_static`` is 1 where a static surface was hit (texture it from the atlas at
    ``out_u, out_v, out_level``) and 0 where skin or cloth was hit (``out_albedo`` holds
    its colour, 0–255). ``out_id`` is the group id of a person's part, 0 for the room.
    """
    n_tiles = len(tile_ptr) - 1
    for tile in prange(n_tiles):
        for i in range(tile_ptr[tile], tile_ptr[tile + 1]):
            rx, ry, rz = rays[i, 0], rays[i, 1], rays[i, 2]
            dx = Rwc[0, 0] * rx + Rwc[0, 1] * ry + Rwc[0, 2] * rz
            dy = Rwc[1, 0] * rx + Rwc[1, 1] * ry + Rwc[1, 2] * rz
            dz = Rwc[2, 0] * rx + Rwc[2, 1] * ry + Rwc[2, 2] * rz
            d = (dx, dy, dz)
            # Room, from inside.
            best = np.inf
            face = 0
            for a in range(3):
                if d[a] > 1e-12:
                    tt = (room_hi[a] - o[a]) / d[a]
                    f = 2 * a + 1
                elif d[a] < -1e-12:
                    tt = (room_lo[a] - o[a]) / d[a]
                    f = 2 * a
                else:
                    continue
                if tt < best:
                    best = tt
                    face = f
            kind = KIND_ROOM
            obj = face
            sub = face
            for k in range(tb_ptr[tile], tb_ptr[tile + 1]):
                b = tb_idx[k]
                tt, f = hit_box(o[0], o[1], o[2], dx, dy, dz, box_c[b], box_h[b], box_R[b])
                if tt < best:
                    best = tt
                    kind = KIND_BOX
                    obj = b
                    sub = f
            for k in range(tc_ptr[tile], tc_ptr[tile + 1]):
                j = tc_idx[k]
                tt = hit_capsule(o[0], o[1], o[2], dx, dy, dz, cap_a[j, 0], cap_a[j, 1], cap_a[j, 2],
                                 cap_b[j, 0], cap_b[j, 1], cap_b[j, 2], cap_r[j])
                if tt < best:
                    best = tt
                    kind = KIND_CAPSULE
                    obj = j
            for k in range(te_ptr[tile], te_ptr[tile + 1]):
                j = te_idx[k]
                tt = hit_ellipsoid(o[0], o[1], o[2], dx, dy, dz, ell_c[j], ell_R[j], ell_s[j])
                if tt < best:
                    best = tt
                    kind = KIND_ELLIPSOID
                    obj = j
            px, py, pz = o[0] + best * dx, o[1] + best * dy, o[2] + best * dz
            out_t[i] = best
            nx = 0.0
            ny = 0.0
            nz = 0.0
            if kind <= KIND_BOX:
                # Static surface: local face coordinates, normal, atlas address, mip level.
                a = sub // 2
                sgn = 1.0 if sub % 2 == 1 else -1.0
                if kind == KIND_ROOM:
                    loc = (px - room_lo[0], py - room_lo[1], pz - room_lo[2])
                    fg = room_faces[sub]
                    n = [0.0, 0.0, 0.0]
                    n[a] = -sgn
                    nx, ny, nz = n[0], n[1], n[2]
                else:
                    c = box_c[obj]
                    R = box_R[obj]
                    qx, qy, qz = px - c[0], py - c[1], pz - c[2]
                    loc = (qx * R[0, 0] + qy * R[1, 0] + qz * R[2, 0] + box_h[obj, 0],
                           qx * R[0, 1] + qy * R[1, 1] + qz * R[2, 1] + box_h[obj, 1],
                           qx * R[0, 2] + qy * R[1, 2] + qz * R[2, 2] + box_h[obj, 2])
                    fg = box_faces[obj, sub]
                    nx, ny, nz = sgn * R[0, a], sgn * R[1, a], sgn * R[2, a]
                texel = face_texel[fg]
                u = loc[(a + 1) % 3] / texel
                v = loc[(a + 2) % 3] / texel
                u = min(max(u, 0.0), face_size[fg, 0] - 1.0)
                v = min(max(v, 0.0), face_size[fg, 1] - 1.0)
                out_u[i] = u + face_off[fg, 0]
                out_v[i] = v + face_off[fg, 1]
                cosi = max(abs(nx * dx + ny * dy + nz * dz), 0.05)
                fp = best * pixel_angle[i] / math.sqrt(cosi) / texel
                lev = math.log2(fp) if fp > 1e-6 else 0.0
                out_level[i] = min(max(lev, 0.0), n_levels - 1.0)
                out_static[i] = 1
                out_id[i] = 0
            else:
                if kind == KIND_CAPSULE:
                    j = obj
                    ax, ay, az = cap_a[j, 0], cap_a[j, 1], cap_a[j, 2]
                    bax, bay, baz = cap_b[j, 0] - ax, cap_b[j, 1] - ay, cap_b[j, 2] - az
                    bb = bax * bax + bay * bay + baz * baz
                    s = ((px - ax) * bax + (py - ay) * bay + (pz - az) * baz) / max(bb, 1e-12)
                    s = min(max(s, 0.0), 1.0)
                    nx, ny, nz = px - (ax + s * bax), py - (ay + s * bay), pz - (az + s * baz)
                    g = cap_group[j]
                    alb = cap_albedo[j]
                else:
                    j = obj
                    c = ell_c[j]
                    R = ell_R[j]
                    qx, qy, qz = px - c[0], py - c[1], pz - c[2]
                    for a in range(3):
                        la = (qx * R[0, a] + qy * R[1, a] + qz * R[2, a]) / (ell_s[j, a] * ell_s[j, a])
                        nx += R[0, a] * la
                        ny += R[1, a] * la
                        nz += R[2, a] * la
                    g = ell_group[j]
                    alb = ell_albedo[j]
                nn = math.sqrt(nx * nx + ny * ny + nz * nz) + 1e-12
                nx, ny, nz = nx / nn, ny / nn, nz / nn
                # Skin / cloth texture fixed in the group's frame.
                Rg = group_R[g]
                og = group_o[g]
                qx, qy, qz = px - og[0], py - og[1], pz - og[2]
                lx = (qx * Rg[0, 0] + qy * Rg[1, 0] + qz * Rg[2, 0]) / group_scale[g]
                ly = (qx * Rg[0, 1] + qy * Rg[1, 1] + qz * Rg[2, 1]) / group_scale[g]
                lz = (qx * Rg[0, 2] + qy * Rg[1, 2] + qz * Rg[2, 2]) / group_scale[g]
                tex = 1.0
                for w in range(len(wave_amp)):
                    tex += wave_amp[w] * math.sin(waves[w, 0] * lx + waves[w, 1] * ly
                                                  + waves[w, 2] * lz + wave_phase[w])
                out_albedo[i, 0] = alb[0] * 255.0 * tex
                out_albedo[i, 1] = alb[1] * 255.0 * tex
                out_albedo[i, 2] = alb[2] * 255.0 * tex
                out_static[i] = 0
                out_id[i] = group_id[g]
            # Lambertian lighting.
            sh = ambient
            for L in range(len(light_power)):
                vx, vy, vz = lights[L, 0] - px, lights[L, 1] - py, lights[L, 2] - pz
                d2 = vx * vx + vy * vy + vz * vz
                cs = (vx * nx + vy * ny + vz * nz) / math.sqrt(d2 + 1e-12)
                if cs > 0.0:
                    sh += light_power[L] * cs / (1.0 + d2 / 6.25)
            out_shade[i] = sh


def cull_tiles(tile_dir_w: np.ndarray, tile_half: np.ndarray, origin: np.ndarray,
               centers: np.ndarray, radii: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per-tile candidate lists (CSR) of objects whose bounding sphere meets the tile's cone.

    Args:
        tile_dir_w: (T, 3) unit tile axes in the world. tile_half: (T,) cone half-angles.
        origin: (3,) camera centre. centers: (M, 3), radii: (M,) bounding spheres.

    Returns:
        (ptr (T + 1,), idx) with tile t's objects in ``idx[ptr[t]:ptr[t + 1]]``.
    """
    T = len(tile_dir_w)
    if len(centers) == 0:
        return np.zeros(T + 1, np.int64), np.zeros(0, np.int64)
    v = centers - origin
    dist = np.linalg.norm(v, axis=1)
    inside = dist <= radii
    ang = np.arcsin(np.clip(radii / np.maximum(dist, 1e-9), 0, 1))
    cosang = tile_dir_w @ (v / np.maximum(dist, 1e-9)[:, None]).T          # (T, M)
    lim = np.cos(np.minimum(ang[None, :] + tile_half[:, None], np.pi))
    hit = (cosang >= lim) | inside[None, :]
    tiles, objs = np.nonzero(hit)
    ptr = np.zeros(T + 1, np.int64)
    np.add.at(ptr, tiles + 1, 1)
    return np.cumsum(ptr), objs.astype(np.int64)
