"""``megovista simulate``: a synthetic episode with recording, reference, detections and truth.

Writes (DESIGN 4.1, 4.3, 4.6):
    OUT/recording.mcap          three KB fisheye cameras (+ IMU), calibration, metadata
    OUT/reference/              head_cluster.tum (120 Hz), hands.csv (120 Hz, mocap frame)
    OUT/detections.jsonl        the stand-in detector's output per MID frame
    OUT/truth/                  world_from_rig.tum, hands_world.csv, bystanders_world.csv,
                                cluster_from_rig.json, hands_mano.npz
    OUT/reference/planted_failures.json   only with ``SimConfig.plants``: the detector failures
                                planted in detections.jsonl (:mod:`megovista_core.sim.planted`)
Everything is a deterministic function of the :class:`SimConfig`.
"""

from __future__ import annotations

import json
import multiprocessing as mp
import os
import time
from dataclasses import asdict, dataclass
from pathlib import Path


import cv2
import numpy as np
from numpy.typing import NDArray

from megovista_core.errors import InputError
from megovista_core.geometry.se3 import Rigid3
from megovista_core.geometry.so3 import so3_exp
from megovista_core.labels.hands_table import HandTrack, write_hands_csv
from megovista_core.labels.trajectory import PoseTrajectory, write_tum
from megovista_core.sim.bodies import hand_group_id, people_groups
from megovista_core.sim.detections import DetectorModel, detect_hand, joint_visibility, write_detection_line
from megovista_core.sim.imu import synthesize_imu
from megovista_core.sim.motion import make_head_motion
from megovista_core.sim.planted import DetectionPlanter, PlantedFailure
from megovista_core.sim.people import HandState, Person, make_bystander, make_wearer, touch_hand
from megovista_core.sim.render import Renderer, RenderOutput
from megovista_core.sim.rig_model import SimDevice, make_device
from megovista_core.sim.scene import TABLE_TOP_Z, build_scene

from megovista_core.progress import Progress, silent
REFERENCE_RATE_HZ = 120.0
# Marker-based mocap noise, used with ``SimConfig.mocap_noise`` (off by default so that labels
# built from truth/ score ≈ 0 and every error a benchmark reports is the pipeline's own).
MOCAP_POS_NOISE = 1e-4        # m
MOCAP_ROT_NOISE = np.radians(0.01)
MOCAP_JOINT_NOISE = 3e-4      # m


@dataclass(frozen=True)
class SimConfig:
    """What to simulate.

    Attributes:
        seed: episode seed (room layout, motion, people, noise).
        day: capture day (rig calibration offsets, ``cluster_from_rig``).
        seconds: length. fps: camera rate. width, height: image size.
        bystanders: number of other people at the table.
        calibration_capture: a hand-eye capture (large rotations about all axes).
        imu_rate_hz: IMU rate; with_imu: write the /imu topic.
        cameras: the rig's cameras.
        image_format: ``jpeg`` or ``png``. jpeg_quality: 1–100.
        mocap_noise: add marker-mocap noise to the reference (0.1 mm, 0.01°, 0.3 mm joints).
        touch: bystander 0's right hand touches the wearer's left hand for 1.5 s from 35 %
            of the episode (needs a bystander).
        workers: rendering processes (0: all cores).
        plants: detector failures planted in ``detections.jsonl`` (and recorded in
            ``reference/planted_failures.json``); see :mod:`megovista_core.sim.planted`.
    """

    seed: int = 0
    day: int = 0
    seconds: float = 10.0
    fps: float = 60.0
    width: int = 800
    height: int = 800
    bystanders: int = 0
    calibration_capture: bool = False
    imu_rate_hz: float = 500.0
    with_imu: bool = True
    cameras: tuple[str, ...] = ("mid", "left", "right")
    image_format: str = "jpeg"
    jpeg_quality: int = 92
    mocap_noise: bool = False
    touch: bool = False
    workers: int = 0
    plants: tuple[PlantedFailure, ...] = ()

    def validate(self) -> None:
        if self.seconds <= 0 or self.fps <= 0 or self.imu_rate_hz <= 0:
            raise InputError("seconds, fps and imu rate must be positive", field="seconds/fps")
        if self.width < 64 or self.height < 64:
            raise InputError("images must be at least 64x64 pixels", field="size")
        if "mid" not in self.cameras or len(self.cameras) < 2:
            raise InputError("the rig needs mid and at least one of left, right", field="cameras")
        if self.bystanders < 0:
            raise InputError("bystanders must be >= 0", field="bystanders")
        if self.image_format not in ("jpeg", "png"):
            raise InputError("image format must be jpeg or png", field="image_format")
        for p in self.plants:
            p.validate(self.seconds, self.bystanders)


class Episode:
    """The deterministic world of one simulated episode (no files)."""

    def __init__(self, cfg: SimConfig) -> None:
        cfg.validate()
        self.cfg = cfg
        self.device: SimDevice = make_device(cfg.day, cfg.width, cfg.height, cfg.cameras, cfg.with_imu)
        rng = np.random.default_rng([cfg.seed, 1])
        self.origin_xy = np.array([1.5 + rng.uniform(-0.2, 0.2), 2.0 + rng.uniform(-0.3, 0.3)])
        self.table_center = np.array([self.origin_xy[0] + 0.62, self.origin_xy[1]])
        self.motion = make_head_motion(rng, cfg.seconds, cfg.calibration_capture, origin_xy=self.origin_xy,
                                       heading=rng.uniform(-0.15, 0.15))
        self.wearer: Person = make_wearer(rng, cfg.seconds, self.motion, TABLE_TOP_Z)
        self.bystanders: list[Person] = [
            make_bystander(np.random.default_rng([cfg.seed, 100 + k]), k, cfg.seconds, self.table_center,
                           TABLE_TOP_Z) for k in range(cfg.bystanders)]
        n = int(round(cfg.seconds * cfg.fps))
        self.frame_times = np.arange(n) / cfg.fps
        self.t0_ns = 1_000_000_000 * (1000 + cfg.seed % 1000) + 123_457
        self.frame_timestamps_ns = self.t0_ns + np.round(self.frame_times * 1e9).astype(np.int64)

    @property
    def people(self) -> list[Person]:
        return [self.wearer, *self.bystanders]

    def ns(self, t: NDArray) -> NDArray:
        return self.t0_ns + np.round(np.asarray(t) * 1e9).astype(np.int64)

    def world_from_rig(self, t: NDArray) -> tuple[NDArray, NDArray]:
        """(T, 3, 3), (T, 3) ``world_from_rig`` at times t (seconds)."""
        R, p = self.motion.pose(np.atleast_1d(t))
        h = self.device.head_from_rig
        return R @ h.R, p + np.einsum("tij,j->ti", R, h.t)

    def world_from_cam(self, t: float, name: str) -> Rigid3:
        R, p = self.world_from_rig(np.array([t]))
        return Rigid3(R[0], p[0]) @ self.device.calibration[name].cam_from_rig.inverse()

    def hand_states(self, t: NDArray) -> dict[str, dict[str, HandState]]:
        t = np.atleast_1d(np.asarray(t, dtype=np.float64))
        states = {p.name: p.hands(t) for p in self.people}
        if self.cfg.touch and self.bystanders:
            t0 = 0.35 * self.cfg.seconds
            touch_hand(states, t, t0, t0 + 1.5)
        return states

    def renderer(self) -> Renderer:
        scene = build_scene(self.cfg.seed, self.origin_xy)
        models = {n: c.model for n, c in self.device.calibration.cameras.items()}
        return Renderer(scene, models, self.cfg.seed)

    def render(self, renderer: Renderer, index: int) -> tuple[dict[str, RenderOutput], dict[str, dict[str, HandState]]]:
        """Render every camera at frame ``index``; also return the hand states used."""
        t = float(self.frame_times[index])
        states = self.hand_states(np.array([t]))
        groups = people_groups(self.people, t, states, 0)
        out = {name: renderer.render(name, self.world_from_cam(t, name), groups,
                                     noise_key=index * 8 + k)
               for k, name in enumerate(self.device.calibration.names)}
        return out, states


# ---------------------------------------------------------------- rendering workers
_WORKER: dict = {}


def _die_with_parent() -> None:
    """Linux: have the kernel terminate this worker when the process that spawned it dies."""
    try:
        import ctypes
        import signal

        ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG
    except (OSError, AttributeError):
        pass


def _init_worker(cfg: SimConfig) -> None:
    import numba

    _die_with_parent()
    numba.set_num_threads(1)
    ep = Episode(cfg)
    _WORKER["episode"] = ep
    _WORKER["renderer"] = ep.renderer()


def _render_task(index: int) -> tuple[int, dict[str, bytes], dict[str, tuple[NDArray, NDArray, NDArray]]]:
    ep: Episode = _WORKER["episode"]
    outs, states = ep.render(_WORKER["renderer"], index)
    cfg = ep.cfg
    encoded = {}
    for name, o in outs.items():
        if cfg.image_format == "jpeg":
            ok, buf = cv2.imencode(".jpg", o.image, [cv2.IMWRITE_JPEG_QUALITY, cfg.jpeg_quality])
        else:
            ok, buf = cv2.imencode(".png", o.image)
        encoded[name] = buf.tobytes()
    # What the MID camera sees of each hand, for the stand-in detector.
    mid = outs["mid"]
    t = float(ep.frame_times[index])
    cam_from_world = ep.world_from_cam(t, "mid").inverse()
    vis = {}
    for person, hs in states.items():
        for side, h in hs.items():
            jc = cam_from_world.apply(h.joints[0])
            vis[f"{person}:{side}"] = joint_visibility(ep.device.calibration.mid.model, jc, mid.ids,
                                                       mid.range, hand_group_id(person, side))
    return index, encoded, vis


# ---------------------------------------------------------------- files
def _write_reference_and_truth(ep: Episode, out: Path) -> None:
    cfg = ep.cfg
    rng = np.random.default_rng([cfg.seed, 55])
    ref = out / "reference"
    truth = out / "truth"
    ref.mkdir(parents=True, exist_ok=True)
    truth.mkdir(parents=True, exist_ok=True)
    X = ep.device.cluster_from_rig
    # Mocap at 120 Hz covering the recording with a margin.
    t_ref = np.arange(-0.25, cfg.seconds + 0.25, 1.0 / REFERENCE_RATE_HZ)
    R, p = ep.world_from_rig(t_ref)
    Xi = X.inverse()
    Rc = R @ Xi.R
    pc = p + np.einsum("tij,j->ti", R, Xi.t)
    noise = 1.0 if cfg.mocap_noise else 0.0
    Rc = Rc @ so3_exp(rng.normal(0, noise * MOCAP_ROT_NOISE, (len(t_ref), 3)))
    pc = pc + rng.normal(0, noise * MOCAP_POS_NOISE, pc.shape)
    write_tum(ref / "head_cluster.tum", PoseTrajectory(ep.ns(t_ref), Rc, pc))
    states = ep.wearer.hands(t_ref)
    hands = {side: HandTrack(ep.ns(t_ref), np.ones(len(t_ref), bool),
                             h.joints + rng.normal(0, noise * MOCAP_JOINT_NOISE, h.joints.shape))
             for side, h in states.items()}
    write_hands_csv(ref / "hands.csv", hands, with_confidence=False)
    # Truth at every rig frame.
    tf = ep.frame_times
    ts = ep.frame_timestamps_ns
    R, p = ep.world_from_rig(tf)
    write_tum(truth / "world_from_rig.tum", PoseTrajectory(ts, R, p))
    (truth / "cluster_from_rig.json").write_text(json.dumps(X.to_dict(), indent=2) + "\n")
    all_states = ep.hand_states(tf)
    ones = np.ones(len(tf), bool)
    write_hands_csv(truth / "hands_world.csv",
                    {s: HandTrack(ts, ones, h.joints) for s, h in all_states["wearer"].items()})
    by = {f"{name}_{s}": HandTrack(ts, ones, h.joints)
          for name, hs in all_states.items() if name != "wearer" for s, h in hs.items()}
    write_hands_csv(truth / "bystanders_world.csv", by)
    mano = {"timestamps_ns": ts}
    for s, h in all_states["wearer"].items():
        mano[f"{s}_global_orient"] = h.global_orient
        mano[f"{s}_hand_pose"] = h.hand_pose
        mano[f"{s}_betas"] = ep.wearer.arms[s].betas
        mano[f"{s}_transl"] = h.transl
        mano[f"{s}_present"] = ones
    np.savez(truth / "hands_mano.npz", **mano)


def simulate_episode(cfg: SimConfig, out: Path, progress: Progress | None = None) -> dict:
    """Write a whole episode to ``out`` (see the module docstring).

    Returns:
        A report: frames, seconds, wall time, file sizes, configuration.
    """
    from megovista_core.recording.writer import RecordingWriter

    t_start = time.perf_counter()
    progress = progress or silent
    ep = Episode(cfg)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    _write_reference_and_truth(ep, out)
    calib = ep.device.calibration
    n = len(ep.frame_times)
    imu_t = np.arange(-0.5, cfg.seconds + 0.5, 1.0 / cfg.imu_rate_hz) if cfg.with_imu else np.zeros(0)
    if cfg.with_imu:
        head_from_imu = ep.device.head_from_rig @ calib.imu_from_rig.inverse()
        gyro, accel = synthesize_imu(ep.motion, head_from_imu, imu_t, np.random.default_rng([cfg.seed, 77]))
        imu_ns = ep.ns(imu_t)
    det_model = DetectorModel()
    workers = cfg.workers or max(1, min(os.cpu_count() or 1, 8))
    meta = {"device": "megovista-sim", "simulator_seed": str(cfg.seed), "capture_day": str(cfg.day),
            "calibration_capture": str(cfg.calibration_capture).lower()}
    imu_pos = 0
    planter = DetectionPlanter(cfg.plants, ep.frame_times, ep.frame_timestamps_ns, calib.mid.model, cfg.seed)
    ctx = mp.get_context("spawn")
    with RecordingWriter(out / "recording.mcap", calib, meta, image_format=cfg.image_format,
                         jpeg_quality=cfg.jpeg_quality) as writer, \
            open(out / "detections.jsonl", "w") as det_file, \
            ctx.Pool(workers, initializer=_init_worker, initargs=(cfg,)) as pool:
        for index, encoded, vis in pool.imap(_render_task, range(n), chunksize=2):
            ts = int(ep.frame_timestamps_ns[index])
            if cfg.with_imu:
                end = int(np.searchsorted(imu_ns, ts, side="right"))
                if end > imu_pos:
                    writer.write_imu(imu_ns[imu_pos:end], gyro[imu_pos:end], accel[imu_pos:end])
                    imu_pos = end
            writer.write_frame(index, ts, encoded)
            rng = np.random.default_rng([cfg.seed, 999, index])
            found = {}
            for key in sorted(vis):
                person, side = key.split(":")
                uv, inside, visible = vis[key]
                found[key] = detect_hand(rng, uv, inside, visible, side, calib.mid.model, det_model)
            if cfg.plants:
                found = planter.apply(index, found, vis)
            write_detection_line(det_file, ts, [found[k] for k in sorted(found) if found[k] is not None])
            progress((index + 1) / n, f"frame {index + 1}/{n}")
        if cfg.with_imu and imu_pos < len(imu_ns):
            writer.write_imu(imu_ns[imu_pos:], gyro[imu_pos:], accel[imu_pos:])
    if cfg.plants:
        planter.write(out / "reference")
    wall = time.perf_counter() - t_start
    size = (out / "recording.mcap").stat().st_size
    report = {"out": str(out), "frames": n, "seconds": cfg.seconds, "wall_time_s": round(wall, 2),
              "recording_bytes": size, "config": asdict(cfg)}
    (out / "simulation.json").write_text(json.dumps(report, indent=2) + "\n")
    return report
