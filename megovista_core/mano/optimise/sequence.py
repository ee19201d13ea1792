"""``optimise_sequence``: both hands' MANO trajectories over a whole episode, in the metric
world frame of the head stage (paper, Hand Reconstruction C).

1. Select observations (:mod:`~megovista_core.mano.optimise.selection`), then judge each
   hand's observations against its own track (:mod:`~megovista_core.mano.optimise.consistency`):
   a segment whose keypoints or wrist range jump away and back is dropped from every term and
   its frames start from their good neighbours (the initialisation is treated as missing there).
2. Build *tracks*: a hand's confidently observed frames with a head pose, joined across gaps
   of at most ``max_gap_frames`` (the optimiser fills those); a longer gap or a frame without
   a head pose ends a track; tracks shorter than ``min_track_frames`` are dropped.
3. Warm start: the per-frame initialisation carried from the MID frame into the world by the
   head trajectory, interpolated over its missing frames.
4. Optionally a shape pass on a subsample of frames estimates ``betas``, then holds them
   (:mod:`~megovista_core.mano.optimise.shape_pass`).
5. Solve in chunks of ``chunk_frames`` with ``overlap_frames`` of overlap: a chunk starts from
   the previous chunk's solution on the overlap, holds its first ``anchor_frames`` fixed (so
   the smoothness terms see across the seam) and takes over in the middle of the overlap.
   Memory is bounded by the chunk, not the episode. Each chunk is one L-BFGS solve in the
   variables of its Gauss–Newton preconditioner
   (:mod:`~megovista_core.mano.optimise.gn_preconditioner`), which stops on a tolerance in
   tens of iterations.
6. IRLS (:mod:`~megovista_core.mano.optimise.robust`): Geman–McClure weights of every
   keypoint from the solution; a run of frames whose weights collapse is a segment, dropped
   like those of step 1 and re-started from the solution at its good neighbours; the windows
   around what changed (segments, down-weighted keypoints) are re-solved with their edges held.
   A clean sequence changes nothing and costs one residual evaluation.
7. Express the result in the world and MID frames; record per-frame residuals.

Everything runs with ``SolverConfig.threads`` torch and BLAS threads (one by default): an
evaluation is thousands of small tensor operations, and on a shared two-core machine a second
thread only adds synchronisation (measured: 0.7 s against 0.075 s per L-BFGS iteration on a
480-slot chunk).
"""

from __future__ import annotations

import dataclasses
import math
import time
from dataclasses import dataclass

import numpy as np
import torch
from threadpoolctl import threadpool_limits

from megovista_core.camera.rig import RigCalibration
from megovista_core.errors import InputError
from megovista_core.geometry.so3 import so3_exp, so3_log
from megovista_core.labels.trajectory import PoseTrajectory
from megovista_core.mano.layer import HandLayer
from megovista_core.mano.optimise.config import OptimiseConfig
from megovista_core.mano.optimise.consistency import inconsistent_frames
from megovista_core.mano.optimise.objective import (
    NUM_VARS,
    SIDES,
    ChunkProblem,
    SequenceObjective,
    prepare_layers,
)
from megovista_core.mano.optimise.observations import HandInit, SequenceObservations
from megovista_core.mano.optimise.result import (
    ChunkRecord,
    ConvergenceRecord,
    HandSequence,
    SequenceResult,
)
from megovista_core.mano.optimise.robust import (
    collapsed_segments,
    frame_weights,
    keypoint_weights,
    runs,
)
from megovista_core.mano.optimise.selection import HandSelection, drop_frames, select_observations
from megovista_core.mano.optimise.shape_pass import rest_joints, shape_frames, shape_pass
from megovista_core.mano.optimise.solver import solve
from megovista_core.progress import Progress, silent

FILLED_CONFIDENCE = 0.3


@dataclass
class _Hand:
    """Per-hand working arrays (numpy, float64)."""

    track: np.ndarray       # (T,) track id, -1 outside tracks
    warm: np.ndarray        # (T, 51) warm start (world)
    wrist_init_w: np.ndarray  # (T, 3) the initialisation's wrist in the world (NaN: none)
    sel: HandSelection


def _head_poses(obs: SequenceObservations, world_from_rig: PoseTrajectory) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(has (T,), R (T, 3, 3), t (T, 3)) world_from_rig at the observation frames."""
    T = len(obs)
    ts = world_from_rig.timestamps_ns
    idx = np.searchsorted(ts, obs.timestamps_ns)
    idx_c = np.clip(idx, 0, max(len(ts) - 1, 0))
    has = (len(ts) > 0) & (idx < len(ts))
    has = has & (ts[idx_c] == obs.timestamps_ns) if len(ts) else np.zeros(T, bool)
    R = np.tile(np.eye(3), (T, 1, 1))
    t = np.zeros((T, 3))
    R[has] = world_from_rig.R[idx_c[has]]
    t[has] = world_from_rig.t[idx_c[has]]
    ok = np.isfinite(R).all(axis=(1, 2)) & np.isfinite(t).all(axis=1)
    return has & ok, R, t


def _tracks(observed: np.ndarray, has_head: np.ndarray, max_gap: int, min_len: int) -> tuple[np.ndarray, int]:
    """(T,) track id per frame (-1 outside), and the number of tracks dropped as too short."""
    T = len(observed)
    track = np.full(T, -1)
    frames = np.nonzero(observed & has_head)[0]
    dropped = 0
    if len(frames) == 0:
        return track, 0
    runs: list[list[int]] = [[int(frames[0]), int(frames[0])]]
    for f in frames[1:]:
        last = runs[-1][1]
        if f - last - 1 <= max_gap and has_head[last:f + 1].all():
            runs[-1][1] = int(f)
        else:
            runs.append([int(f), int(f)])
    k = 0
    for a, b in runs:
        if b - a + 1 < min_len:
            dropped += 1
            continue
        track[a:b + 1] = k
        k += 1
    return track, dropped


def _rest_wrist(layer: HandLayer, betas: np.ndarray) -> np.ndarray:
    """(3,) the layer's wrist for zero pose and translation (MANO's ``J0(β)``)."""
    return rest_joints(layer, betas)[0]


def _warm_start(init: HandInit, layer: HandLayer, R: np.ndarray, t: np.ndarray, track: np.ndarray,
                betas: np.ndarray, smooth_frames: float = 0.0) -> tuple[np.ndarray, np.ndarray, int]:
    """World-frame start values on every track frame (interpolated where the init is missing,
    then smoothed over ``smooth_frames`` (Gaussian σ, frames) along each track).

    Returns:
        (warm (T, 51), wrist_init_w (T, 3), tracks without any initialisation dropped from
        ``track`` in place).
    """
    T = len(track)
    warm = np.full((T, NUM_VARS), np.nan)
    wrist_w = np.full((T, 3), np.nan)
    ok = init.valid & (track >= 0)
    J0_init = _rest_wrist(layer, init.episode_betas)
    J0 = _rest_wrist(layer, betas)
    if ok.any():
        Rw = R[ok] @ so3_exp(init.global_orient[ok])
        wrist_w[ok] = np.einsum("tij,tj->ti", R[ok], J0_init + init.transl[ok]) + t[ok]
        warm[ok, 0:3] = so3_log(Rw)
        warm[ok, 3:48] = init.hand_pose[ok]
        warm[ok, 48:51] = wrist_w[ok] - J0
    dropped = 0
    for k in range(int(track.max()) + 1 if (track >= 0).any() else 0):
        frames = np.nonzero(track == k)[0]
        have = frames[ok[frames]]
        if len(have) == 0:
            track[frames] = -1
            dropped += 1
            continue
        miss = frames[~ok[frames]]
        if len(miss) == 0:
            continue
        # Interpolate between the nearest initialised frames (hold at the ends).
        j = np.clip(np.searchsorted(have, miss), 1, len(have) - 1) if len(have) > 1 else None
        for i, f in enumerate(miss):
            if j is None:
                warm[f] = warm[have[0]]
                continue
            f0, f1 = have[j[i] - 1], have[j[i]]
            a = float(np.clip((f - f0) / (f1 - f0), 0.0, 1.0))
            R0, R1 = so3_exp(warm[f0, 0:3]), so3_exp(warm[f1, 0:3])
            warm[f, 0:3] = so3_log(R0 @ so3_exp(a * so3_log(R0.T @ R1)))
            warm[f, 3:] = (1 - a) * warm[f0, 3:] + a * warm[f1, 3:]
    if smooth_frames > 0:
        for k in range(int(track.max()) + 1 if (track >= 0).any() else 0):
            frames = np.nonzero(track == k)[0]
            warm[frames] = _smooth_track(warm[frames], ok[frames].astype(np.float64), smooth_frames)
    return warm, wrist_w, dropped


def _centred_convolve(x: np.ndarray, kern: np.ndarray) -> np.ndarray:
    """``x`` convolved with an odd-length kernel, centred, the length of ``x`` whatever the
    kernel's (``np.convolve(mode="same")`` returns the longer of the two)."""
    half = len(kern) // 2
    return np.convolve(x, kern, mode="full")[half:half + len(x)]


def _smooth_track(x: np.ndarray, w: np.ndarray, sigma: float) -> np.ndarray:
    """Weighted Gaussian smoothing of one track's start values (n, 51) over its frames.

    Orientations are smoothed as sign-aligned quaternions, the rest linearly; frames without
    an initialisation (weight 0) take their neighbours' weighted mean.
    """
    from megovista_core.geometry.so3 import matrix_to_quat_wxyz, quat_wxyz_to_matrix

    n = len(x)
    if n < 3 or w.sum() == 0:
        return x
    q = matrix_to_quat_wxyz(so3_exp(x[:, 0:3]))
    for i in range(1, n):
        if q[i] @ q[i - 1] < 0:
            q[i] = -q[i]
    half = int(np.ceil(3 * sigma))
    kern = np.exp(-0.5 * (np.arange(-half, half + 1) / sigma) ** 2)
    vals = np.concatenate([q, x[:, 3:]], 1)
    num = np.stack([_centred_convolve(vals[:, j] * w, kern) for j in range(vals.shape[1])], 1)
    den = _centred_convolve(w, kern)[:, None]
    sm = np.where(den > 1e-9, num / np.maximum(den, 1e-9), vals)
    out = x.copy()
    out[:, 0:3] = so3_log(quat_wxyz_to_matrix(sm[:, :4]))
    out[:, 3:] = sm[:, 4:]
    return out


def _chunks(T: int, size: int, overlap: int) -> list[tuple[int, int]]:
    """[start, stop) windows covering T frames, consecutive ones sharing ``overlap`` frames."""
    if T <= size:
        return [(0, T)]
    step = size - overlap
    n = math.ceil((T - overlap) / step)
    step = math.ceil((T - overlap) / n)
    starts = [min(i * step, T - (step + overlap)) for i in range(n)]
    return [(s, min(s + step + overlap, T)) for s in starts]


def _problem(hands: list[_Hand], frames_by_side: list[np.ndarray], x0: list[np.ndarray],
             free_by_side: list[np.ndarray], obs: SequenceObservations, init: dict[str, HandInit],
             R: np.ndarray, t: np.ndarray, betas: np.ndarray, betas_init: np.ndarray,
             calibration: RigCalibration, dt: float, dtype: torch.dtype,
             temporal: bool = True) -> ChunkProblem:
    """Stack the slots of both hands (left first) into a problem."""
    cols: dict[str, list[np.ndarray]] = {k: [] for k in (
        "side", "frame", "kp", "kpw", "box", "rng", "rngw", "pose", "posew", "x0", "free")}
    pairs, triplets = [], []
    offset = 0
    for s, (h, fr) in enumerate(zip(hands, frames_by_side)):
        side = SIDES[s]
        o = obs.hands[side]
        n = len(fr)
        cols["side"].append(np.full(n, s))
        cols["frame"].append(fr)
        cols["kp"].append(np.nan_to_num(o.keypoints[fr]))
        cols["kpw"].append(h.sel.kp_weight[fr])
        cols["box"].append(np.maximum(h.sel.box_scale[fr], 1.0))
        cols["rng"].append(np.nan_to_num(h.sel.range_m[fr]))
        cols["rngw"].append(h.sel.depth_weight[fr])
        cols["pose"].append(np.where(init[side].valid[fr, None], init[side].hand_pose[fr], 0.0))
        cols["posew"].append(h.sel.pose_weight[fr])
        cols["x0"].append(x0[s])
        cols["free"].append(free_by_side[s])
        if temporal and n > 1:
            tr = h.track[fr]
            cons = (np.diff(fr) == 1) & (tr[1:] == tr[:-1])
            i = np.nonzero(cons)[0]
            pairs.append(np.stack([i, i + 1], 1) + offset)
            c3 = cons[1:] & cons[:-1]
            i3 = np.nonzero(c3)[0]
            triplets.append(np.stack([i3, i3 + 1, i3 + 2], 1) + offset)
        offset += n
    cat = {k: np.concatenate(v) if v else np.zeros(0) for k, v in cols.items()}
    frames = cat["frame"].astype(np.int64)
    Rc = np.swapaxes(R[frames], 1, 2)
    tc = -np.einsum("nij,nj->ni", Rc, t[frames])
    T_ = lambda a: torch.as_tensor(np.asarray(a, dtype=np.float64), dtype=dtype)
    P = np.concatenate(pairs).astype(np.int64) if pairs else np.zeros((0, 2), np.int64)
    Q = np.concatenate(triplets).astype(np.int64) if triplets else np.zeros((0, 3), np.int64)
    return ChunkProblem(
        side=torch.as_tensor(cat["side"].astype(np.int64)), frame=torch.as_tensor(frames),
        cam_R=T_(Rc), cam_t=T_(tc), keypoints=T_(cat["kp"].reshape(-1, 21, 2)),
        kp_weight=T_(cat["kpw"].reshape(-1, 21)), box_scale=T_(cat["box"]),
        range_m=T_(cat["rng"]), range_weight=T_(cat["rngw"]),
        pose_init=T_(cat["pose"].reshape(-1, 45)), pose_weight=T_(cat["posew"]),
        pairs=torch.as_tensor(P.reshape(-1, 2)), triplets=torch.as_tensor(Q.reshape(-1, 3)),
        x0=T_(cat["x0"].reshape(-1, NUM_VARS)), free=torch.as_tensor(cat["free"].astype(bool)),
        betas=T_(betas), betas_init=T_(betas_init),
        cam_params=T_(calibration.mid.model.params), dt=dt)


def build_problem(observations: SequenceObservations, init: dict[str, HandInit],
                  world_from_rig: PoseTrajectory, calibration: RigCalibration,
                  layers: dict[str, HandLayer], config: OptimiseConfig | None = None,
                  frames: tuple[int, int] | None = None,
                  temporal: bool = True) -> tuple[SequenceObjective, ChunkProblem]:
    """The objective of one stretch of frames, as :func:`optimise_sequence` would solve it
    (selection, tracks, warm start; ``betas`` from the initialisation; every slot free).

    For benchmarks and tests of the solvers.

    Args:
        observations, init, world_from_rig, calibration, layers, config: as
            :func:`optimise_sequence`.
        frames: [start, stop) frame range (default: all frames).
        temporal: with the temporal terms (False: the per-frame terms only, as the shape pass).

    Returns:
        (objective, problem).
    """
    config = config or OptimiseConfig()
    cs, sc = config.selection, config.solver
    dtype = torch.float64 if sc.dtype == "float64" else torch.float32
    T = len(observations)
    a, b = frames if frames is not None else (0, T)
    dt = observations.frame_period_s
    np_layers = dict(zip(SIDES, prepare_layers(layers, torch.float64)))
    has_head, R, t = _head_poses(observations, world_from_rig)
    sel = select_observations(observations, init, calibration.mid.model, np_layers, cs)
    betas = np.stack([init[s].episode_betas for s in SIDES])
    hands = []
    for s in SIDES:
        track, _ = _tracks(sel[s].observed, has_head, cs.max_gap_frames, cs.min_track_frames)
        warm, wrist, _ = _warm_start(init[s], np_layers[s], R, t, track, betas[SIDES.index(s)],
                                     sc.warm_smooth_s / dt)
        hands.append(_Hand(track, warm, wrist, sel[s]))
    fr = [np.arange(a, b)[h.track[a:b] >= 0] for h in hands]
    prob = _problem(hands, fr, [h.warm[f] for h, f in zip(hands, fr)],
                    [np.ones(len(f), bool) for f in fr], observations, init, R, t, betas, betas,
                    calibration, dt, dtype, temporal=temporal)
    return SequenceObjective(prob, prepare_layers(layers, dtype), config), prob


def optimise_sequence(observations: SequenceObservations, init: dict[str, HandInit],
                      world_from_rig: PoseTrajectory, calibration: RigCalibration,
                      layers: dict[str, HandLayer], config: OptimiseConfig | None = None,
                      progress: Progress | None = None) -> SequenceResult:
    """Optimise both wearer hands jointly over the whole episode.

    Args:
        observations: both hands' per-frame observations (MID pixels, wrist ranges).
        init: side -> per-frame MANO initialisation in the MID frame (a side without one may
            be given as :meth:`HandInit` with ``valid`` all False).
        world_from_rig: the head stage's metric trajectory; frames without a pose carry no hand.
        calibration: the rig calibration (its MID camera is used).
        layers: side -> hand layer (``builtin_hand_layer(side)`` or an official MANO layer);
            the caller's modules are not modified.
        config: weights, limits, selection and solver settings (default: ``OptimiseConfig()``).
        progress: ``(fraction, message)`` callback.

    Returns:
        Per-frame MANO parameters (world and MID frames), joints, residuals, a convergence record.

    Raises:
        InputError: inconsistent inputs (frame counts, missing hands).
    """
    t_start = time.perf_counter()
    config = config or OptimiseConfig()
    config.validate()
    progress = progress or silent
    sc = config.solver
    dtype = torch.float64 if sc.dtype == "float64" else torch.float32
    T = len(observations)
    for side in SIDES:
        if side not in init or side not in layers:
            raise InputError(f"no initialisation or layer for the {side} hand", field=side,
                             rule="both hands need an init and a layer")
        if len(init[side]) != T:
            raise InputError(f"{side} init has {len(init[side])} frames, expected {T}",
                             field=f"init.{side}", rule="one row per frame")
    old_threads = torch.get_num_threads()
    if sc.threads > 0:
        torch.set_num_threads(sc.threads)
    try:
        # Thousands of small tensor ops and banded LAPACK calls: extra BLAS threads only cost.
        with threadpool_limits(sc.threads if sc.threads > 0 else None):
            return _optimise(observations, init, world_from_rig, calibration, layers, config,
                             progress, dtype, t_start)
    finally:
        torch.set_num_threads(old_threads)


def _optimise(obs: SequenceObservations, init: dict[str, HandInit], world_from_rig: PoseTrajectory,
              calibration: RigCalibration, layers: dict[str, HandLayer], config: OptimiseConfig,
              progress: Progress, dtype: torch.dtype, t_start: float) -> SequenceResult:
    sc, cs = config.solver, config.selection
    T = len(obs)
    dt = obs.frame_period_s
    np_layers = dict(zip(SIDES, prepare_layers(layers, torch.float64)))
    solve_layers = prepare_layers(layers, dtype)
    has_head, R, t = _head_poses(obs, world_from_rig)
    sel = select_observations(obs, init, calibration.mid.model, np_layers, cs)
    record = ConvergenceRecord(sc.method)
    init = _drop_inconsistent(obs, sel, init, config, record)
    betas = np.stack([init[s].episode_betas for s in SIDES])
    betas_init = betas.copy()
    hands: list[_Hand] = []
    for s in SIDES:
        track, dropped = _tracks(sel[s].observed, has_head, cs.max_gap_frames, cs.min_track_frames)
        record.skipped_tracks += dropped
        hands.append(_Hand(track, np.zeros((T, NUM_VARS)), np.zeros((T, 3)), sel[s]))

    def warm_all() -> None:
        for s, h in enumerate(hands):
            h.warm, h.wrist_init_w, dropped = _warm_start(init[SIDES[s]], np_layers[SIDES[s]], R, t,
                                                          h.track, betas[s],
                                                          sc.warm_smooth_s / dt)
            record.skipped_tracks += dropped

    warm_all()
    # Shape pass: betas from a subsample of frames, then held fixed.
    if sc.shape_pass and any((h.track >= 0).any() for h in hands):
        frames = [shape_frames((h.track >= 0) & h.sel.observed & np.isfinite(h.warm).all(1),
                               sc.shape_pass_frames // 2, sc.shape_pass_window) for h in hands]
        prob = _problem(hands, frames, [h.warm[f] for h, f in zip(hands, frames)],
                        [np.ones(len(f), bool) for f in frames], obs, init, R, t, betas, betas_init,
                        calibration, dt, dtype, temporal=sc.shape_pass_window > 1)
        rec, _, b = shape_pass(SequenceObjective(prob, solve_layers, config), sc, np_layers)
        record.shape_pass = rec
        betas = b.detach().cpu().numpy().astype(np.float64)
        warm_all()  # the initialisation's wrists stay where they were under the new shape
    progress(0.05, "selection and warm start")

    X = [np.full((T, NUM_VARS), np.nan) for _ in SIDES]
    windows = _chunks(T, sc.chunk_frames, sc.overlap_frames)
    prev: list[np.ndarray] | None = None  # previous chunk's solution (T, 51) per side
    prev_stop = 0
    for k, (a, b) in enumerate(windows):
        own_a = 0 if k == 0 else a + sc.overlap_frames // 2
        own_b = T if k == len(windows) - 1 else windows[k + 1][0] + sc.overlap_frames // 2
        frames, x0s, frees = [], [], []
        for s, h in enumerate(hands):
            f = np.arange(a, b)
            f = f[h.track[f] >= 0]
            x0 = h.warm[f].copy()
            free = np.ones(len(f), bool)
            if prev is not None:
                ov = (f < prev_stop) & np.isfinite(prev[s][f]).all(1)
                x0[ov] = prev[s][f[ov]]
                free[ov & (f < a + sc.anchor_frames)] = False
            frames.append(f)
            x0s.append(x0)
            frees.append(free)
        prob = _problem(hands, frames, x0s, frees, obs, init, R, t, betas, betas_init, calibration,
                        dt, dtype)
        objective = SequenceObjective(prob, solve_layers, config)
        x, _, rec = solve(objective, sc)
        xs = x.detach().cpu().numpy().astype(np.float64)
        cur = [np.full((T, NUM_VARS), np.nan) for _ in SIDES]
        off = 0
        for s, f in enumerate(frames):
            cur[s][f] = xs[off:off + len(f)]
            off += len(f)
            own = (f >= own_a) & (f < own_b)
            X[s][f[own]] = cur[s][f[own]]
        record.chunks.append(ChunkRecord(k, (a, b), (own_a, own_b), rec))
        prev, prev_stop = cur, b
        progress(0.05 + 0.9 * (k + 1) / len(windows), f"chunk {k + 1}/{len(windows)}")

    rb = config.robust
    for _ in range(rb.rounds if rb.enabled else 0):
        if not _irls_round(obs, hands, X, betas, R, t, has_head, np_layers, solve_layers, init,
                           betas_init, calibration, config, dt, dtype, record):
            break
    result = _assemble(obs, hands, X, betas, R, t, has_head, np_layers, solve_layers, init,
                       betas_init, calibration, config, dt, dtype)
    record.wall_s = time.perf_counter() - t_start
    result.convergence = record
    progress(1.0, "done")
    return result


def _drop_inconsistent(obs: SequenceObservations, sel: dict[str, HandSelection],
                       init: dict[str, HandInit], config: OptimiseConfig,
                       record: ConvergenceRecord) -> dict[str, HandInit]:
    """The segment step before the solve: each hand's track-jump and range-jump segments leave
    every term (``sel`` in place); the returned initialisations are invalid there, so the warm
    start interpolates across them from the good neighbours."""
    out = dict(init)
    for side in SIDES:
        o = obs.hands[side]
        # only the ranges the selection accepts: low-confidence ranges jump by themselves
        rng = np.where(o.present & (sel[side].depth_weight > 0) & ~sel[side].size_range,
                       o.wrist_range_m, np.nan)
        flags = inconsistent_frames(o.keypoints, o.present, rng, obs.timestamps_ns, config.consistency)
        drop = np.zeros(len(o), bool)
        for reason, f in flags.items():
            f = f & o.present
            if not f.any():
                continue
            drop_frames(sel[side], f, reason, config.selection)
            drop |= f
            record.segments += [{"side": side, "frames": [a, b], "reason": reason} for a, b in runs(f)]
        if drop.any():
            out[side] = dataclasses.replace(init[side], valid=init[side].valid & ~drop)
    return out


def _fill_from_neighbours(x: np.ndarray, ok: np.ndarray) -> np.ndarray:
    """One track's slot values (n, 51) with the rows not ``ok`` interpolated between the nearest
    ``ok`` rows (orientation on SO(3), the rest linearly; held at the ends)."""
    have = np.nonzero(ok)[0]
    miss = np.nonzero(~ok)[0]
    out = x.copy()
    if len(have) == 0 or len(miss) == 0:
        return out
    if len(have) == 1:
        out[miss] = x[have[0]]
        return out
    j = np.clip(np.searchsorted(have, miss), 1, len(have) - 1)
    for i, f in enumerate(miss):
        f0, f1 = have[j[i] - 1], have[j[i]]
        a = float(np.clip((f - f0) / (f1 - f0), 0.0, 1.0))
        R0, R1 = so3_exp(x[f0, 0:3]), so3_exp(x[f1, 0:3])
        out[f, 0:3] = so3_log(R0 @ so3_exp(a * so3_log(R0.T @ R1)))
        out[f, 3:] = (1 - a) * x[f0, 3:] + a * x[f1, 3:]
    return out


def _irls_round(obs: SequenceObservations, hands: list[_Hand], X: list[np.ndarray], betas: np.ndarray,
                R: np.ndarray, t: np.ndarray, has_head: np.ndarray, np_layers: dict[str, HandLayer],
                solve_layers: list[HandLayer], init: dict[str, HandInit], betas_init: np.ndarray,
                calibration: RigCalibration, config: OptimiseConfig, dt: float, dtype: torch.dtype,
                record: ConvergenceRecord) -> bool:
    """One IRLS round on the solution ``X`` (in place): robust keypoint weights, collapsed
    segments dropped and re-started from their neighbours, the windows around every change
    re-solved with their edges held. Returns whether anything changed."""
    rb, cs = config.robust, config.selection
    T = len(obs)
    model = calibration.mid.model
    windows: list[np.ndarray] = []
    for s, h in enumerate(hands):
        side = SIDES[s]
        f = np.nonzero((h.track >= 0) & np.isfinite(X[s]).all(1) & (h.sel.kp_weight.sum(1) > 0))[0]
        changed = np.zeros(T, bool)
        seg = np.zeros(T, bool)
        if len(f):
            x = X[s][f]
            jw = np_layers[side].joints_numpy(x[:, 0:3], x[:, 3:48], betas[s], x[:, 48:51])
            jm = np.einsum("tji,tkj->tki", R[f], jw - t[f][:, None])
            uv, _ = model.project(jm)
            w = keypoint_weights(uv, np.nan_to_num(obs.hands[side].keypoints[f]), h.sel.kp_weight[f],
                                 h.sel.box_scale[f], config.scales.reproj, rb)
            collapsed = np.zeros(T, bool)
            collapsed[f] = frame_weights(w, h.sel.kp_weight[f]) < rb.collapse_weight
            segs = collapsed_segments(collapsed, rb)
            for a, b in segs:
                seg[a:b + 1] = True
            record.segments += [{"side": side, "frames": [a, b], "reason": "collapsed"} for a, b in segs]
            down = np.zeros(T, bool)
            down[f] = (w < 1.0).any(1)
            down &= ~seg
            h.sel.kp_weight[down] *= w[down[f]]
            if seg.any():
                drop_frames(h.sel, seg, "collapsed", cs)
            changed = seg | down
        if not changed.any():
            windows.append(np.zeros(T, bool))
            continue
        # Tracks may split where a segment is longer than a fillable gap.
        old = h.track.copy()
        h.track, _ = _tracks(h.sel.observed, has_head, cs.max_gap_frames, cs.min_track_frames)
        lost = (old >= 0) & (h.track < 0)
        X[s][lost] = np.nan
        # Fresh start of the dropped frames from the solution at their good neighbours.
        for k in range(int(h.track.max()) + 1 if (h.track >= 0).any() else 0):
            tf = np.nonzero(h.track == k)[0]
            ok = ~seg[tf] & np.isfinite(X[s][tf]).all(1)
            X[s][tf] = _fill_from_neighbours(np.nan_to_num(X[s][tf]), ok)
        m = rb.margin_frames
        win = np.zeros(T, bool)
        for i in np.nonzero(changed)[0]:
            win[max(0, i - m):i + m + 1] = True
        windows.append(win & (h.track >= 0))
    if not any(w.any() for w in windows):
        return False
    frames, x0s, frees = [], [], []
    for s, (h, win) in enumerate(zip(hands, windows)):
        f = np.nonzero(win)[0]
        free = np.ones(len(f), bool)
        for a, b in runs(win):
            # hold two frames at each edge that continues the track outside the window
            if a > 0 and h.track[a - 1] == h.track[a]:
                free[(f >= a) & (f < a + 2)] = False
            if b < T - 1 and h.track[b + 1] == h.track[b]:
                free[(f > b - 2) & (f <= b)] = False
        frames.append(f)
        x0s.append(X[s][f])
        frees.append(free)
    prob = _problem(hands, frames, x0s, frees, obs, init, R, t, betas, betas_init, calibration, dt, dtype)
    x, _, rec = solve(SequenceObjective(prob, solve_layers, config), config.solver)
    record.resolves.append(rec)
    xs = x.detach().cpu().numpy().astype(np.float64)
    off = 0
    for s, f in enumerate(frames):
        X[s][f] = xs[off:off + len(f)]
        off += len(f)
    return True


def _assemble(obs: SequenceObservations, hands: list[_Hand], X: list[np.ndarray], betas: np.ndarray,
              R: np.ndarray, t: np.ndarray, has_head: np.ndarray, np_layers: dict[str, HandLayer],
              solve_layers: list[HandLayer], init: dict[str, HandInit], betas_init: np.ndarray,
              calibration: RigCalibration, config: OptimiseConfig, dt: float,
              dtype: torch.dtype) -> SequenceResult:
    """World and MID outputs, per-frame residuals."""
    T = len(obs)
    frames = [np.nonzero((h.track >= 0) & np.isfinite(X[s]).all(1))[0] for s, h in enumerate(hands)]
    prob = _problem(hands, frames, [X[s][f] for s, f in enumerate(frames)],
                    [np.zeros(len(f), bool) for f in frames], obs, init, R, t, betas, betas_init,
                    calibration, dt, dtype, temporal=False)
    resid = SequenceObjective(prob, solve_layers, config).slot_data_residuals(prob.x0).cpu().numpy()
    out: dict[str, HandSequence] = {}
    off = 0
    for s, (h, f) in enumerate(zip(hands, frames)):
        side = SIDES[s]
        nan3, nan21 = np.full((T, 3), np.nan), np.full((T, 21, 3), np.nan)
        go_w, tr_w, go_m, tr_m = nan3.copy(), nan3.copy(), nan3.copy(), nan3.copy()
        pose = np.full((T, 45), np.nan)
        jw, jm = nan21.copy(), nan21.copy()
        res = np.full(T, np.nan)
        present = np.zeros(T, bool)
        conf = np.zeros(T)
        if len(f):
            x = X[s][f]
            go_w[f], pose[f], tr_w[f] = x[:, 0:3], x[:, 3:48], x[:, 48:51]
            J0 = _rest_wrist(np_layers[side], betas[s])
            jw[f] = np_layers[side].joints_numpy(go_w[f], pose[f], betas[s], tr_w[f])
            Rt = np.swapaxes(R[f], 1, 2)
            jm[f] = np.einsum("tij,tkj->tki", Rt, jw[f] - t[f][:, None])
            go_m[f] = so3_log(Rt @ so3_exp(go_w[f]))
            tr_m[f] = np.einsum("tij,tj->ti", Rt, J0 + tr_w[f] - t[f]) - J0
            res[f] = resid[off:off + len(f)]
            present[f] = True
            kw = h.sel.kp_weight[f]
            used = kw > 0
            q = np.where(used.any(1), kw.sum(1) / 21.0, 0.0)
            conf[f] = np.where(h.sel.observed[f], 0.5 + 0.5 * np.clip(q, 0, 1), FILLED_CONFIDENCE)
        off += len(f)
        out[side] = HandSequence(side, present, h.sel.observed & present, conf, go_w, tr_w, go_m,
                                 tr_m, pose, betas[s].copy(), jw, jm, res, h.sel)
    return SequenceResult(obs.timestamps_ns, out, has_head, ConvergenceRecord(config.solver.method))
