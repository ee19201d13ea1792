"""Foreign-format datasets built from the simulator, with their exact truth.

The simulator's renderer accepts any camera model with ``width``, ``height``,
``pixel_grid_rays()`` and ``unproject()``, so scenes are rendered *through* the foreign model
itself (pinhole-radtan, pinhole, equidistant): the images are exact for that model, and what an
importer makes of them can be compared with a direct render through the importer's KB4 model.

* :func:`make_asl` — an ASL/EuRoC folder: ``cam0`` at the simulated MID camera, ``cam1`` a
  stereo partner 11 cm along cam0's x, slightly rotated; the simulated IMU (body = IMU frame,
  as in EuRoC); ``state_groundtruth_estimate0`` = world_from_body at 200 Hz.
* :func:`make_kitti` — a KITTI odometry folder of the room alone, a rectified pinhole stereo
  pair flying one lap of a circle of radius 1.6 m, 1.55 m above the floor (10.04 m of path
  over 40 frames): the simulated room is 5 × 4 m, so the 10 m path is a closed loop inside
  it. The cameras look along the path (``forward``, KITTI-like) or across the room through
  the circle's centre (``inward``: the whole room stays in view, 1.5–4 m away).
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

import cv2
import numpy as np
import yaml
from numpy.typing import NDArray

from megovista_core.camera.kannala_brandt import KannalaBrandt
from megovista_core.geometry.se3 import Rigid3
from megovista_core.geometry.so3 import matrix_to_quat_wxyz, so3_exp
from megovista_core.importers.source_cameras import PinholeRadtan
from megovista_core.sim.bodies import people_groups
from megovista_core.sim.episode import Episode, SimConfig
from megovista_core.sim.imu import synthesize_imu
from megovista_core.sim.render import Renderer
from megovista_core.sim.scene import build_scene

EUROC_T0_NS = 1_403_636_579_763_555_584   # a EuRoC-like epoch timestamp


def render_views(ep: Episode, models: dict[str, Any], poses: Callable[[float], dict[str, Rigid3]],
                 times: NDArray[np.float64], people: bool = True, noise_sigma: float = 0.0,
                 renderer: Renderer | None = None) -> list[dict[str, NDArray[np.uint8]]]:
    """Render the episode's scene through arbitrary camera models.

    Args:
        ep: the episode (scene, people).
        models: camera name -> model (anything the renderer accepts).
        poses: t (s) -> {camera name: world_from_cam}.
        times: (T,) seconds from the episode start.
        people: render the episode's people (else the static room only).
        noise_sigma: sensor noise, digital numbers (0: noise-free).
        renderer: reuse a renderer built for these models.

    Returns:
        Per time, camera name -> (H, W, 3) BGR uint8.
    """
    r = renderer or Renderer(build_scene(ep.cfg.seed, ep.origin_xy), models, ep.cfg.seed)
    out = []
    for i, t in enumerate(np.asarray(times, np.float64)):
        groups = []
        if people:
            states = ep.hand_states(np.array([t]))
            groups = people_groups(ep.people, float(t), states, 0)
        wfc = poses(float(t))
        out.append({n: r.render(n, wfc[n], groups, noise_key=i * 8 + k,
                                noise_sigma=noise_sigma).image
                    for k, n in enumerate(models)})
    return out


def _t_bs(T: Rigid3) -> dict[str, Any]:
    return {"cols": 4, "rows": 4, "data": [float(x) for x in T.matrix().ravel()]}


def _yaml(path: Path, d: dict[str, Any], opencv_header: bool = True) -> None:
    text = yaml.safe_dump(d, default_flow_style=None, sort_keys=False)
    path.write_text(("%YAML:1.0\n" if opencv_header else "") + text)


def radtan_pair(width: int = 240, height: int = 160) -> tuple[PinholeRadtan, PinholeRadtan]:
    """Two EuRoC-like pinhole-radtan cameras (≈ 90° horizontal field of view)."""
    f = 0.5 * width
    c0 = PinholeRadtan(width, height, f * 1.002, f, (width - 1) / 2 + 1.3, (height - 1) / 2 - 0.8,
                       [-0.26, 0.065, 2.0e-4, -1.5e-4])
    c1 = PinholeRadtan(width, height, f * 0.998, f * 1.001, (width - 1) / 2 - 0.9,
                       (height - 1) / 2 + 0.6, [-0.25, 0.06, -1.0e-4, 2.0e-4])
    return c0, c1


def equidistant_pair(size: int = 160) -> tuple[KannalaBrandt, KannalaBrandt]:
    """Two TUM-VI-like equidistant (KB4) fisheyes (≈ 190° field of view)."""
    f = 0.3 * size
    c0 = KannalaBrandt(size, size, f, f * 1.001, (size - 1) / 2 + 0.4, (size - 1) / 2 - 0.3,
                       [0.0035, 0.0007, -0.002, 0.0002])
    c1 = KannalaBrandt(size, size, f * 0.999, f, (size - 1) / 2 - 0.5, (size - 1) / 2 + 0.2,
                       [0.0034, 0.0018, -0.0027, 0.0003])
    return c0, c1


@dataclass
class AslDataset:
    """An ASL folder written by :func:`make_asl` and the truth behind it.

    Attributes:
        root: the dataset folder (holding ``mav0``).
        episode: the simulated episode.
        models: cam0, cam1 source models.
        cam1_from_cam0: stereo extrinsics.
        body_from_cam0: T_BS of cam0 (body = IMU).
        frame_ns: (F,) frame timestamps (ns) written.
        frame_t: (F,) the same as seconds from the episode start.
        t0_ns: ns of t = 0.
        imu_shift_ns: the IMU clock minus the camera clock (0 unless asked).
        images: per frame, cam0/cam1 images as written (8-bit view).
    """

    root: Path
    episode: Episode
    models: tuple[Any, Any]
    cam1_from_cam0: Rigid3
    body_from_cam0: Rigid3
    frame_ns: NDArray[np.int64]
    frame_t: NDArray[np.float64]
    t0_ns: int
    imu_shift_ns: int = 0
    images: list[dict[str, NDArray[np.uint8]]] = field(default_factory=list)
    imu_t: NDArray[np.float64] | None = None

    def ns(self, t: NDArray[np.float64]) -> NDArray[np.int64]:
        return self.t0_ns + np.round(np.asarray(t) * 1e9).astype(np.int64)

    def world_from_rig(self, t: NDArray[np.float64]) -> tuple[NDArray, NDArray]:
        return self.episode.world_from_rig(t)


def make_asl(root: Path, models: tuple[Any, Any], *, cfg: SimConfig, fps: float = 20.0,
             cam1_offset: tuple[float, float, float] = (0.11, 0.0, 0.0), with_imu: bool = True,
             gt_rate_hz: float = 200.0, imu_rate_hz: float = 200.0, bit16: bool = False,
             write_intrinsics: bool = True, imu_shift_ns: int = 0, drop_cam1: tuple[int, ...] = (),
             noise_sigma: float = 0.0) -> AslDataset:
    """Write an ASL folder of a simulated episode (see the module docstring).

    Args:
        root: output folder (``root/mav0/...``).
        models: cam0 and cam1 models (PinholeRadtan or KannalaBrandt).
        cfg: the simulation (seconds, seed, day; its size is not used).
        fps: camera rate.
        cam1_offset: cam1's centre in cam0's frame, metres.
        with_imu: write ``imu0``.
        gt_rate_hz, imu_rate_hz: rates of the ground truth and the IMU.
        bit16: write 16-bit PNGs (TUM-VI's ``_16`` exports).
        write_intrinsics: put intrinsics in the camera sensor files (False: T_BS only).
        imu_shift_ns: IMU clock = camera clock + this (Kalibr's timeshift_cam_imu).
        drop_cam1: cam1 frame indices left out (an unsynchronised pair).
        noise_sigma: render noise.
    """
    ep = Episode(cfg)
    mav = root / "mav0"
    dev = ep.device
    body_from_cam0 = dev.calibration.imu_from_rig  # body = IMU; rig = cam0 = the sim's MID
    R01 = so3_exp(np.radians([0.4, -0.7, 0.3]))
    c1 = np.asarray(cam1_offset, np.float64)
    cam1_from_cam0 = Rigid3(R01, -R01 @ c1)
    body_from_cam1 = body_from_cam0 @ cam1_from_cam0.inverse()
    t0_ns = EUROC_T0_NS
    n = int(round(cfg.seconds * fps))
    frame_t = np.arange(n) / fps
    ds = AslDataset(root, ep, models, cam1_from_cam0, body_from_cam0, np.zeros(0, np.int64),
                    frame_t, t0_ns, imu_shift_ns)
    frame_ns = ds.ns(frame_t)
    ds.frame_ns = frame_ns

    def poses(t: float) -> dict[str, Rigid3]:
        R, p = ep.world_from_rig(np.array([t]))
        w_c0 = Rigid3(R[0], p[0])
        return {"cam0": w_c0, "cam1": w_c0 @ cam1_from_cam0.inverse()}

    images = render_views(ep, {"cam0": models[0], "cam1": models[1]}, poses, frame_t,
                          noise_sigma=noise_sigma)
    for name, model, T in (("cam0", models[0], body_from_cam0), ("cam1", models[1], body_from_cam1)):
        folder = mav / name
        (folder / "data").mkdir(parents=True, exist_ok=True)
        rows = ["#timestamp [ns],filename"]
        for i, (ts, views) in enumerate(zip(frame_ns, images)):
            if name == "cam1" and i in drop_cam1:
                continue
            gray = cv2.cvtColor(views[name], cv2.COLOR_BGR2GRAY)
            fname = f"{int(ts)}.png"
            cv2.imwrite(str(folder / "data" / fname),
                        gray.astype(np.uint16) * 257 if bit16 else gray)
            rows.append(f"{int(ts)},{fname}")
        (folder / "data.csv").write_text("\n".join(rows) + "\n")
        d: dict[str, Any] = {"sensor_type": "camera", "comment": f"simulated {name}",
                             "T_BS": _t_bs(T), "rate_hz": fps}
        if write_intrinsics:
            d.update(resolution=[model.width, model.height], camera_model="pinhole",
                     intrinsics=[model.fx, model.fy, model.cx, model.cy])
            if isinstance(model, PinholeRadtan):
                d.update(distortion_model="radial-tangential",
                         distortion_coefficients=[float(x) for x in model.dist[:4]])
            else:
                d.update(distortion_model="equidistant",
                         distortion_coefficients=[float(x) for x in model.k])
        _yaml(folder / "sensor.yaml", d)
    ds.images = [{n: cv2.cvtColor(v[n], cv2.COLOR_BGR2GRAY) for n in v} for v in images]

    if with_imu:
        folder = mav / "imu0"
        folder.mkdir(parents=True, exist_ok=True)
        imu_t = np.arange(-0.2, cfg.seconds + 0.2, 1.0 / imu_rate_hz)
        head_from_imu = dev.head_from_rig @ dev.calibration.imu_from_rig.inverse()
        gyro, accel = synthesize_imu(ep.motion, head_from_imu, imu_t,
                                     np.random.default_rng([cfg.seed, 77]))
        ds.imu_t = imu_t
        rows = ["#timestamp [ns],w_RS_S_x [rad s^-1],w_RS_S_y [rad s^-1],w_RS_S_z [rad s^-1],"
                "a_RS_S_x [m s^-2],a_RS_S_y [m s^-2],a_RS_S_z [m s^-2]"]
        for ts, w, a in zip(ds.ns(imu_t) + imu_shift_ns, gyro, accel):
            rows.append(f"{int(ts)},{w[0]!r},{w[1]!r},{w[2]!r},{a[0]!r},{a[1]!r},{a[2]!r}")
        (folder / "data.csv").write_text("\n".join(rows) + "\n")
        _yaml(folder / "sensor.yaml", {"sensor_type": "imu", "T_BS": _t_bs(Rigid3.identity()),
                                       "rate_hz": imu_rate_hz})

    folder = mav / "state_groundtruth_estimate0"
    folder.mkdir(parents=True, exist_ok=True)
    gt_t = np.arange(-0.1, cfg.seconds + 0.1, 1.0 / gt_rate_hz)
    R, p = ep.world_from_rig(gt_t)
    rig_from_body = body_from_cam0.inverse()
    Rb = R @ rig_from_body.R
    pb = p + np.einsum("tij,j->ti", R, rig_from_body.t)
    q = matrix_to_quat_wxyz(Rb)
    rows = ["#timestamp, p_RS_R_x [m], p_RS_R_y [m], p_RS_R_z [m], q_RS_w [], q_RS_x [], "
            "q_RS_y [], q_RS_z []"]
    for ts, pp, qq in zip(ds.ns(gt_t), pb, q):
        rows.append(f"{int(ts)}," + ",".join(repr(float(x)) for x in (*pp, *qq)))
    (folder / "data.csv").write_text("\n".join(rows) + "\n")
    return ds


def kalibr_camchain(ds: AslDataset, path: Path, *, with_imu: bool = True,
                    timeshift_s: float = 0.0) -> Path:
    """A Kalibr camchain(-imucam) of an ASL dataset's rig (radtan or equidistant cameras)."""
    out: dict[str, Any] = {}
    imu_from_cam0 = ds.body_from_cam0  # body = IMU
    cams = (("cam0", ds.models[0], Rigid3.identity()), ("cam1", ds.models[1], ds.cam1_from_cam0))
    for key, m, cam_from_cam0 in cams:
        c: dict[str, Any] = {"camera_model": "pinhole", "intrinsics": [m.fx, m.fy, m.cx, m.cy],
                             "resolution": [m.width, m.height], "rostopic": f"/{key}/image_raw"}
        if isinstance(m, PinholeRadtan):
            c.update(distortion_model="radtan", distortion_coeffs=[float(x) for x in m.dist[:4]])
        else:
            c.update(distortion_model="equidistant", distortion_coeffs=[float(x) for x in m.k])
        if key != "cam0":
            c["T_cn_cnm1"] = cam_from_cam0.matrix().tolist()
        if with_imu:
            c["T_cam_imu"] = (cam_from_cam0 @ imu_from_cam0.inverse()).matrix().tolist()
            c["timeshift_cam_imu"] = timeshift_s
        out[key] = c
    path.write_text(yaml.safe_dump(out, default_flow_style=None, sort_keys=False))
    return path


# ----------------------------------------------------------------------------- KITTI
@dataclass
class KittiDataset:
    """A KITTI odometry folder written by :func:`make_kitti` and its truth.

    Attributes:
        root: the sequence folder. model: the rectified pinhole (both cameras).
        baseline_m: right camera's offset along x. times_s: (F,) frame times.
        world_from_cam0: (F,) 4×4 poses in the simulator's world (z up).
        path_length_m: length of the camera path.
    """

    root: Path
    model: PinholeRadtan
    baseline_m: float
    times_s: NDArray[np.float64]
    world_from_cam0: NDArray[np.float64]
    path_length_m: float


def circle_poses(n: int, radius: float = 1.6, center: tuple[float, float] = (2.5, 2.0),
                 height: float = 1.55, pitch_deg: float = 8.0, look: str = "forward"
                 ) -> NDArray[np.float64]:
    """(n, 4, 4) world_from_cam poses on a circle, one full lap (the last frame back at the
    first one's pose), pitched down by ``pitch_deg``, looking along the path (``forward``) or
    across the room through the circle's centre (``inward``)."""
    out = np.zeros((n, 4, 4))
    pitch = np.radians(pitch_deg)
    for i in range(n):
        a = 2 * np.pi * i / (n - 1)
        pos = np.array([center[0] + radius * np.cos(a), center[1] + radius * np.sin(a), height])
        fwd = (np.array([-np.sin(a), np.cos(a), 0.0]) if look == "forward"
               else np.array([-np.cos(a), -np.sin(a), 0.0]))
        z = np.cos(pitch) * fwd + np.array([0.0, 0.0, -np.sin(pitch)])
        x = np.cross(z, np.array([0.0, 0.0, 1.0]))
        x /= np.linalg.norm(x)
        y = np.cross(z, x)
        out[i, :3, :3] = np.stack([x, y, z], axis=1)
        out[i, :3, 3] = pos
        out[i, 3, 3] = 1.0
    return out


def make_kitti(root: Path, *, n: int = 40, width: int = 320, height: int = 96, fx: float = 150.0,
               baseline: float = 0.12, fps: float = 10.0, seed: int = 3, with_times: bool = True,
               with_poses: bool = True, names: tuple[str, str] = ("image_0", "image_1"),
               noise_sigma: float = 0.0, look: str = "forward") -> KittiDataset:
    """Write a KITTI odometry sequence of the simulated room (see the module docstring)."""
    ep = Episode(SimConfig(seed=seed, seconds=1.0, fps=fps, width=64, height=64, workers=1))
    model = PinholeRadtan(width, height, fx, fx, (width - 1) / 2 + 0.7, (height - 1) / 2 - 0.4)
    W = circle_poses(n, look=look)
    right_from_left = Rigid3(np.eye(3), np.array([-baseline, 0.0, 0.0]))
    times = np.arange(n) / fps

    def poses(t: float) -> dict[str, Rigid3]:
        i = int(round(t * fps))
        w_l = Rigid3.from_matrix(W[i])
        return {"left": w_l, "right": w_l @ right_from_left.inverse()}

    views = render_views(ep, {"left": model, "right": model}, poses, times, people=False,
                         noise_sigma=noise_sigma)
    root.mkdir(parents=True, exist_ok=True)
    for name, cam in zip(names, ("left", "right")):
        (root / name).mkdir(exist_ok=True)
        for i, v in enumerate(views):
            cv2.imwrite(str(root / name / f"{i:06d}.png"), cv2.cvtColor(v[cam], cv2.COLOR_BGR2GRAY))
    K = np.array([[model.fx, 0, model.cx], [0, model.fy, model.cy], [0, 0, 1.0]])
    P0 = np.hstack([K, np.zeros((3, 1))])
    P1 = np.hstack([K, K @ right_from_left.t[:, None]])
    lines = [f"P0: {' '.join(f'{x:.12e}' for x in P0.ravel())}",
             f"P1: {' '.join(f'{x:.12e}' for x in P1.ravel())}",
             f"P2: {' '.join(f'{x:.12e}' for x in P0.ravel())}",
             f"P3: {' '.join(f'{x:.12e}' for x in P1.ravel())}",
             f"Tr: {' '.join(f'{x:.12e}' for x in np.eye(4)[:3].ravel())}"]
    (root / "calib.txt").write_text("\n".join(lines) + "\n")
    if with_times:
        (root / "times.txt").write_text("".join(f"{t:.6e}\n" for t in times))
    if with_poses:
        first_inv = np.linalg.inv(W[0])
        rel = first_inv @ W
        (root / "poses.txt").write_text("".join(" ".join(f"{x:.9e}" for x in T[:3].ravel()) + "\n"
                                                for T in rel))
    length = float(np.linalg.norm(np.diff(W[:, :3, 3], axis=0), axis=1).sum())
    (root / "synth.json").write_text(json.dumps({"path_length_m": length}) + "\n")
    return KittiDataset(root, model, baseline, times, W, length)
