"""The head trajectory from a recording: the paper's Motion Tracking, end to end.

keyframes (IMU nominates, LK verifies) → SIFT on keyframes → layout-driven matching with
calibrated verification → calibrated-stereo seed → rig-constrained incremental mapping with
frozen calibration → map cleaning and robust adjustment → pose-only localisation of every
frame → post-hoc gravity alignment into a z-up world with the origin at the first frame.
"""

from __future__ import annotations

import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from numpy.typing import NDArray
from threadpoolctl import threadpool_limits

from megovista_core.errors import InputError, QualityError
from megovista_core.geometry.se3 import invert_poses
from megovista_core.head.colmap_db import write_database
from megovista_core.head.features import FeatureParams, SiftExtractor, field_mask
from megovista_core.head.frames import GrayFrames
from megovista_core.head.gravity import GravityParams, align_gravity
from megovista_core.head.keyframes import KeyframeParams, select_keyframes
from megovista_core.head.localize import KeyframeObservations, LocalizeParams, localize_sequence
from megovista_core.head.mapping import MappingParams, extract_map, run_mapping
from megovista_core.head import matching as mt
from megovista_core.head.refine import RefineParams, refine_map
from megovista_core.head.seed import SeedParams, build_seed, seed_scale, write_seed_reconstruction
from megovista_core.labels.trajectory import PoseTrajectory
from megovista_core.progress import Progress, silent
from megovista_core.recording.reader import Recording
from megovista_core.params import Params


@dataclass(frozen=True, kw_only=True)
class HeadParams(Params):
    """Every setting of the head stage, by step."""

    keyframes: KeyframeParams = KeyframeParams()
    features: FeatureParams = FeatureParams()
    matching: MatchingParams = mt.MatchingParams()
    seed: SeedParams = SeedParams()
    mapping: MappingParams = MappingParams()
    refine: RefineParams = RefineParams()
    localize: LocalizeParams = LocalizeParams()
    gravity: GravityParams = GravityParams()
    use_imu: bool = True
    threads: int = 2


MatchingParams = mt.MatchingParams


@dataclass
class HeadResult:
    """Attributes:
        trajectory: ``world_from_rig`` at every frame (z up when the IMU fixed gravity).
        summary: facts for the manifest (keyframes, seed scale, interpolated frames, gravity,
            per-step timings in seconds).
    """

    trajectory: PoseTrajectory
    summary: dict = field(default_factory=dict)


def _near_features(calib, features, matches, near_m: float) -> dict[tuple[int, str], NDArray]:
    """Per image, the features whose stereo depth (same-timestamp matches) is below near_m."""
    near: dict[tuple[int, str], set[int]] = {}
    for (a, b), m in matches.items():
        if a[0] != b[0] or len(m) == 0:
            continue
        T = calib.cam_from_cam(b[1], a[1])
        ra, rb = features[a].rays[m[:, 0]], features[b].rays[m[:, 1]]
        rra = ra @ T.R.T
        A = np.stack([rra, -rb], axis=2)
        ata = np.einsum("nki,nkj->nij", A, A)
        atb = np.einsum("nki,k->ni", A, -T.t)
        ok = np.abs(np.linalg.det(ata)) > 1e-12
        su = np.full((len(m), 2), np.inf)
        su[ok] = np.linalg.solve(ata[ok], atb[ok][..., None])[..., 0]
        close = (su[:, 0] < near_m) | (su[:, 1] < near_m)
        near.setdefault(a, set()).update(m[close, 0].tolist())
        near.setdefault(b, set()).update(m[close, 1].tolist())
    return {k: np.fromiter(v, np.int64) for k, v in near.items()}


def reconstruct_head(recording: Path, params: HeadParams, workdir: Path,
                     progress: Progress = silent) -> HeadResult:
    """Reconstruct ``world_from_rig`` for every frame of a recording.

    Raises:
        InputError: the rig has fewer than two cameras.
        QualityError: the keyframes could not be mapped.
    """
    times: dict[str, float] = {}
    t_all = time.perf_counter()
    workdir.mkdir(parents=True, exist_ok=True)
    with Recording(recording) as rec:
        calib = rec.calibration
        cams = [c for c in ("mid", "left", "right") if c in rec.camera_names]
        if len(cams) < 2:
            raise InputError("the head stage needs mid and at least one side camera", field="cameras")
        ts = rec.frame_timestamps_ns
        n = len(ts)
        imu = rec.imu() if (params.use_imu and rec.has_imu) else None
        frames = GrayFrames(rec, cams, threads=params.threads)
        masks = {c: field_mask(calib[c].model, params.features.max_angle_deg) for c in cams}

        # 1. Keyframes.
        t0 = time.perf_counter()
        imu_tuple = None
        if imu is not None and calib.imu_from_rig is not None:
            imu_tuple = (imu.timestamps_ns + calib.time_offset_ns, imu.angular_velocity,
                         imu.linear_acceleration)
        sel = select_keyframes(lambda i: frames(i, ["mid"])["mid"], ts, imu_tuple, masks["mid"], params.keyframes)
        kf = sel.indices
        times["keyframes"] = time.perf_counter() - t0
        progress(0.08, f"{len(kf)} keyframes")

        # 2. Features.
        t0 = time.perf_counter()
        extractors = [SiftExtractor(params.features) for _ in range(params.threads)]
        keys = [(k, c) for k in range(len(kf)) for c in cams]

        def extract(job: tuple[int, tuple[int, str]]):
            w, (k, c) = job
            img = frames(kf[k], cams)[c]
            return (k, c), extractors[w].extract(img, masks[c], calib[c].model)

        with ThreadPoolExecutor(params.threads) as pool:
            feats = dict(pool.map(extract, [(j % params.threads, key) for j, key in enumerate(keys)]))
        times["features"] = time.perf_counter() - t0
        progress(0.2, "features")

        # 3. Matching from the rig layout; calibrated verification; near points removed.
        t0 = time.perf_counter()
        mp = params.matching
        pairs = mt.schedule(len(kf), cams, mp)
        rng = np.random.default_rng(0)

        def match(p: mt.PairKey):
            fa, fb = feats[p.a], feats[p.b]
            m = mt.match_descriptors(fa.desc, fb.desc, mp.ratio)
            if p.a[0] == p.b[0]:
                R, t = mt.relative_pose(calib, p.a[1], p.b[1])
                return p, mt.verify_calibrated(fa, fb, m, R, t, mp)
            return p, mt.verify_essential(fa, fb, m, mp, rng)

        with ThreadPoolExecutor(params.threads) as pool, threadpool_limits(1):
            verified = {(p.a, p.b): v for p, v in pool.map(match, pairs)}
        near = _near_features(calib, feats, verified, params.refine.near_m)
        matches = {}
        for (a, b), m in verified.items():
            keep = np.ones(len(m), bool)
            if a in near and len(near[a]):
                keep &= ~np.isin(m[:, 0], near[a])
            if b in near and len(near[b]):
                keep &= ~np.isin(m[:, 1], near[b])
            if keep.sum() >= mp.min_inliers:
                matches[(a, b)] = m[keep]
        times["matching"] = time.perf_counter() - t0
        progress(0.3, f"{len(matches)} verified pairs")

        # 4. Seed and rig-constrained mapping.
        t0 = time.perf_counter()
        db_path = workdir / "database.db"
        if db_path.exists():
            db_path.unlink()
        ids = write_database(db_path, calib, cams, feats, matches, len(kf))
        seed = build_seed(calib, cams, feats, matches, ids, params.seed)
        seed_dir = None
        if seed is not None:
            seed_dir = workdir / "seed"
            write_seed_reconstruction(db_path, seed, ids, seed_dir)
        recon = run_mapping(db_path, workdir, params.mapping, seed_dir)
        times["mapping"] = time.perf_counter() - t0
        progress(0.55, f"mapped {recon.num_reg_frames()}/{len(kf)} keyframes")
        t0 = time.perf_counter()
        report = refine_map(recon, params.refine, log=workdir / "colmap.log")
        times["refine"] = time.perf_counter() - t0
        s_seed, n_seed, sig_seed = (seed_scale(recon, seed, ids) if seed is not None
                                    else (float("nan"), 0, float("nan")))
        image_keys = {v: k for k, v in ids.image_ids.items()}
        m = extract_map(recon, image_keys)
        if len(m.frame_pose) < 2:
            raise QualityError(f"only {len(m.frame_pose)} keyframes could be mapped")
        key_obs = {key: KeyframeObservations(feats[key].uv[idx], m.points[rows])
                   for key, (idx, rows) in m.observations.items()}
        progress(0.6, "map refined")

        # 5. Every frame localised against the frozen map.
        t0 = time.perf_counter()
        with threadpool_limits(1):  # thousands of 6×6 solves: BLAS threads only cost here
            poses = localize_sequence(n, kf, m.frame_pose, key_obs, calib, cams, frames, params.localize,
                                      progress=lambda f, msg: progress(0.6 + 0.35 * f, msg),
                                      threads=params.threads)
        times["pnp"] = time.perf_counter() - t0
        frames.close()
        R_v, p_v = invert_poses(poses.R, poses.t)  # visual_from_rig

        # 6. Gravity, after vision.
        t0 = time.perf_counter()
        gravity = None
        if imu_tuple is not None:
            gravity = align_gravity(ts, R_v, p_v, imu_tuple[0], imu_tuple[1], imu_tuple[2],
                                    calib.imu_from_rig, params.gravity)
            G = gravity.world_from_visual
        else:
            G = np.eye(3)
        times["gravity"] = time.perf_counter() - t0
    R_w = G @ R_v
    p_w = (p_v - p_v[0]) @ G.T
    traj = PoseTrajectory(ts, R_w, p_w)
    status = poses.status
    interpolated = [int(i) for i in np.flatnonzero(status == "interpolated")]
    times["total"] = time.perf_counter() - t_all
    summary = {
        "frames": n, "keyframes": len(kf), "keyframe_indices": [int(k) for k in kf],
        "keyframes_nominated": sel.nominated, "keyframes_rejected_static": sel.rejected_static,
        "keyframes_backtracked": sel.backtracked,
        "mapped_keyframes": len(m.frame_pose), "map_points": int(len(m.points)),
        "map_reprojection_px": report.mean_reprojection_px, "near_points_removed": report.near_removed,
        "seed": None if seed is None else {"keyframe": int(kf[seed.keyframe]), "cameras": list(seed.cameras),
                                            "points": int(len(seed.points_rig))},
        "seed_scale": s_seed, "seed_scale_sigma": sig_seed, "seed_points_in_map": n_seed,
        "localised_frames": int((status != "interpolated").sum()),
        "interpolated_frames": interpolated,
        "median_pnp_inliers": float(np.median(poses.inliers[status == "pnp"])) if np.any(status == "pnp") else 0.0,
        "vertical": "gravity" if gravity is not None else "unknown",
        "world_frame": ("z up (gravity), yaw free, origin at the first frame" if gravity is not None
                        else "the first frame's rig frame (no IMU: the vertical is unknown)"),
        "timings_s": {k: round(v, 2) for k, v in times.items()},
    }
    if gravity is not None:
        summary["gravity"] = {"gyro_bias_rad_s": gravity.gyro_bias.tolist(),
                              "accel_bias_m_s2": gravity.accel_bias.tolist(),
                              "gravity_norm_m_s2": gravity.gravity_norm, "spread_deg": gravity.spread_deg}
    if gravity is None:
        # Without gravity, the world is the first frame's rig frame.
        R0, t0_ = R_v[0], p_v[0]
        R_w = R0.T @ R_v
        p_w = (p_v - t0_) @ R0
        traj = PoseTrajectory(ts, R_w, p_w)
    return HeadResult(traj, summary)
