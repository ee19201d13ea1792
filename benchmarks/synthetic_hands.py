"""Synthetic optimiser inputs from the simulator's truth, without rendering (tests, benchmark).

The simulator's :class:`~megovista_core.sim.episode.Episode` gives the exact head trajectory
and the wearer's hands at every frame. From them this module makes what the front end and
the depth stage would deliver:

* 2D keypoints: the truth joints projected into MID and passed through the stand-in detector
  of DESIGN 4.6 (:func:`megovista_core.sim.detections.detect_hand`: σ = 1.5 % of the box
  diagonal, 3 % outliers inside the box, ≥ 5 % misses; occlusion is not modelled, every
  projectable joint counts as visible);
* wrist range: the truth range + Gaussian noise of a few millimetres and occasional outliers;
* a per-frame initialisation: the truth MANO parameters in MID, perturbed independently per
  frame (finger pose, root orientation, depth along the wrist's ray, a little laterally) and a
  perturbed ``betas``, valid where the hand was detected.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from megovista_core.camera.rig import RigCalibration
from megovista_core.geometry.so3 import so3_exp, so3_log
from megovista_core.labels.trajectory import PoseTrajectory
from megovista_core.mano.layer import builtin_hand_layer
from megovista_core.mano.optimise.observations import (
    HandInit,
    HandObservations,
    SequenceObservations,
)
from megovista_core.sim.detections import DetectorModel, detect_hand
from megovista_core.sim.episode import Episode, SimConfig

Array = NDArray[np.float64]
SIDES = ("left", "right")


@dataclass(frozen=True)
class SyntheticNoise:
    """Noise of the synthetic front end, depth stage and regressor.

    Attributes:
        detector: the stand-in detector's error model (DESIGN 4.6).
        depth_sigma_m: wrist range noise, metres. depth_outlier_rate: fraction of ranges
            replaced by a wrong surface (0.1–0.6 m off). depth_missing_rate: ranges not measured.
        init_pose_sigma_rad: per-component finger pose noise of the initialisation.
        init_orient_sigma_rad: root orientation noise (per axis).
        init_depth_sigma_m: error of the initialisation's wrist along its MID ray.
        init_lateral_sigma_m: error across the ray.
        init_betas_sigma: error of the initialisation's betas.
        head_pos_sigma_m, head_rot_sigma_rad: noise of the head trajectory handed to the optimiser.
    """

    detector: DetectorModel = field(default_factory=DetectorModel)
    depth_sigma_m: float = 0.003
    depth_outlier_rate: float = 0.02
    depth_missing_rate: float = 0.02
    init_pose_sigma_rad: float = 0.18
    init_orient_sigma_rad: float = 0.05
    init_depth_sigma_m: float = 0.03
    init_lateral_sigma_m: float = 0.004
    init_betas_sigma: float = 0.3
    head_pos_sigma_m: float = 0.0
    head_rot_sigma_rad: float = 0.0


@dataclass
class HandTruth:
    """One hand's truth at the rig frames (world frame unless named MID)."""

    global_orient: Array
    hand_pose: Array
    transl: Array
    betas: Array
    joints_world: Array
    joints_mid: Array


@dataclass
class SyntheticProblem:
    """Everything ``optimise_sequence`` needs, and the truth to score it.

    Attributes:
        observations, init, world_from_rig, calibration: the optimiser's inputs.
        truth: side -> truth.
        episode: the simulated episode.
    """

    observations: SequenceObservations
    init: dict[str, HandInit]
    world_from_rig: PoseTrajectory
    calibration: RigCalibration
    truth: dict[str, HandTruth]
    episode: Episode


def make_problem(cfg: SimConfig, noise: SyntheticNoise = SyntheticNoise(), seed: int = 0,
                 freeze: dict[str, tuple[float, float]] | None = None) -> SyntheticProblem:
    """Build a synthetic problem from a simulated episode (no rendering).

    Args:
        cfg: the episode (seconds, fps, size, seed, day).
        noise: the synthetic front end's noise.
        seed: seed of the noise (the episode has its own).
        freeze: side -> (start, stop) seconds during which that hand is held still relative
            to its wrist (finger pose and orientation frozen, the wrist moving on): the audit's
            frozen signature, made real.

    Returns:
        The problem.
    """
    ep = Episode(cfg)
    rng = np.random.default_rng([seed, 4242])
    cam = ep.device.calibration.mid.model
    tf = ep.frame_times
    T = len(tf)
    R, p = ep.world_from_rig(tf)
    states = ep.hand_states(tf)["wearer"]
    obs: dict[str, HandObservations] = {}
    inits: dict[str, HandInit] = {}
    truth: dict[str, HandTruth] = {}
    for side in SIDES:
        h = states[side]
        layer = builtin_hand_layer(side)
        betas = ep.wearer.arms[side].betas
        if freeze and side in freeze:
            a, b = np.searchsorted(tf, freeze[side][0]), np.searchsorted(tf, freeze[side][1])
            h.hand_pose[a:b] = h.hand_pose[a]
            h.global_orient[a:b] = h.global_orient[a]
            h.joints[a:b] = layer.joints_numpy(h.global_orient[a:b], h.hand_pose[a:b], betas,
                                               h.transl[a:b])
        jm = np.einsum("tji,tkj->tki", R, h.joints - p[:, None])
        truth[side] = HandTruth(h.global_orient, h.hand_pose, h.transl, betas, h.joints, jm)
        kp = np.zeros((T, 21, 2))
        conf = np.zeros((T, 21))
        boxes = np.zeros((T, 4))
        present = np.zeros(T, bool)
        score = np.zeros(T)
        uv, ok = cam.project(jm.reshape(-1, 3))
        uv = uv.reshape(T, 21, 2)
        inside = (ok & cam.in_image(uv.reshape(-1, 2))).reshape(T, 21)
        for i in range(T):
            d = detect_hand(rng, uv[i], inside[i], inside[i], side, cam, noise.detector)
            if d is None:
                continue
            k = np.asarray(d["keypoints"], dtype=np.float64)
            kp[i], conf[i] = k[:, :2], k[:, 2]
            boxes[i] = d["bbox"]
            score[i] = d["score"]
            present[i] = True
        # Wrist range from the depth stage.
        rng_true = np.linalg.norm(jm[:, 0], axis=1)
        wr = rng_true + rng.normal(0, noise.depth_sigma_m, T)
        out = rng.random(T) < noise.depth_outlier_rate
        wr[out] += rng.choice([-1.0, 1.0], out.sum()) * rng.uniform(0.1, 0.6, out.sum())
        wconf = np.where(out, rng.uniform(0.3, 0.7, T), rng.uniform(0.6, 0.95, T))
        miss = (rng.random(T) < noise.depth_missing_rate) | ~present
        wr[miss] = np.nan
        wconf[miss] = 0.0
        obs[side] = HandObservations(kp, conf, boxes, present, score, np.clip(wr, 0.05, None), wconf)
        # Per-frame initialisation in MID: truth perturbed per frame.
        Rm = np.swapaxes(R, 1, 2) @ so3_exp(h.global_orient)
        J0 = layer.joints_numpy(np.zeros(3), np.zeros(45), betas, np.zeros(3))[0, 0]
        wrist_m = jm[:, 0]
        ray = wrist_m / np.linalg.norm(wrist_m, axis=1, keepdims=True)
        lat = rng.normal(0, noise.init_lateral_sigma_m, (T, 3))
        lat -= ray * np.sum(lat * ray, axis=1, keepdims=True)
        wrist_n = wrist_m + ray * rng.normal(0, noise.init_depth_sigma_m, (T, 1)) + lat
        go = so3_log(Rm @ so3_exp(rng.normal(0, noise.init_orient_sigma_rad, (T, 3))))
        pose = h.hand_pose + rng.normal(0, noise.init_pose_sigma_rad, (T, 45))
        b_init = betas + rng.normal(0, noise.init_betas_sigma, 10)
        J0i = layer.joints_numpy(np.zeros(3), np.zeros(45), b_init, np.zeros(3))[0, 0]
        inits[side] = HandInit(go, pose, b_init, wrist_n - J0i, present.copy())
        del J0
    traj_R = R @ so3_exp(rng.normal(0, noise.head_rot_sigma_rad, (T, 3)))
    traj_t = p + rng.normal(0, noise.head_pos_sigma_m, (T, 3))
    return SyntheticProblem(SequenceObservations(ep.frame_timestamps_ns, obs), inits,
                            PoseTrajectory(ep.frame_timestamps_ns, traj_R, traj_t),
                            ep.device.calibration, truth, ep)


def init_world_joints(problem: SyntheticProblem, side: str) -> tuple[Array, NDArray[np.bool_]]:
    """(T, 21, 3) the initialisation's joints in the world (through the given head
    trajectory), and (T,) where it is valid."""
    ini = problem.init[side]
    layer = builtin_hand_layer(side)
    jm = np.full((len(ini), 21, 3), np.nan)
    v = ini.valid
    if v.any():
        jm[v] = layer.joints_numpy(ini.global_orient[v], ini.hand_pose[v], ini.episode_betas, ini.transl[v])
    Rw, tw = problem.world_from_rig.R, problem.world_from_rig.t
    return np.einsum("tij,tkj->tki", Rw, jm) + tw[:, None], v
