"""Timestamp association: evo's nearest matching, and the protocol's interpolation.

Two ways of putting an estimate and a reference on common timestamps live here:

* :func:`matching_time_indices` / :func:`associate_nearest` reproduce evo 1.38.1's
  ``evo.core.sync`` exactly (float seconds, ``t_max_diff``, optional offset) for the evo
  peer numbers;
* :func:`interpolate_poses` and :func:`interpolate_hand` are the protocol's (DESIGN 5):
  the reference is resampled at the estimate's timestamps — linear in position, slerp in
  rotation, never extrapolated (timestamps outside the reference's span are dropped).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from megovista_core.geometry.so3 import slerp
from megovista_core.labels.hands_table import HandTrack
from megovista_core.labels.trajectory import PoseTrajectory

Array = NDArray[np.float64]
IntArray = NDArray[np.int64]


# --------------------------------------------------------------------------- evo (nearest)
def matching_time_indices(stamps_1: Array, stamps_2: Array, max_diff: float = 0.01,
                          offset_2: float = 0.0) -> tuple[IntArray, IntArray]:
    """Best matching timestamps, exactly as ``evo.core.sync.matching_time_indices``.

    For every stamp of ``stamps_1`` the nearest stamp of ``stamps_2 + offset_2`` is taken if
    it lies within ``max_diff``; several stamps of the first list may match the same stamp of
    the second (evo does not enforce one-to-one matches). An unsorted ``stamps_2`` falls
    back to evo's linear search.

    Args:
        stamps_1: (N,) seconds.
        stamps_2: (M,) seconds.
        max_diff: largest accepted absolute difference, seconds.
        offset_2: added to ``stamps_2`` before matching, seconds.

    Returns:
        (idx_1, idx_2): (K,) int64 indices of the matched pairs, in the order of ``stamps_1``.
    """
    s1 = np.asarray(stamps_1, dtype=np.float64).reshape(-1)
    s2 = np.array(stamps_2, dtype=np.float64).reshape(-1)
    s2 += offset_2
    if len(s1) == 0 or len(s2) == 0:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    if not np.all(np.diff(s2) >= 0):
        # evo's linear fallback: argmin of |s2 - s1| (first minimum on ties).
        idx = np.array([int(np.argmin(np.abs(s2 - v))) for v in s1], dtype=np.int64)
        ok = np.abs(s2[idx] - s1) <= max_diff
        return np.nonzero(ok)[0].astype(np.int64), idx[ok]
    inside = ~((s1 < s2[0] - max_diff) | (s1 > s2[-1] + max_diff))
    idx2 = np.searchsorted(s2, s1, side="right")
    idx2 = np.minimum(idx2, len(s2) - 1)
    diff_ub = s2[idx2] - s1
    prev = s2[np.maximum(idx2 - 1, 0)]
    diff_lb = np.where(idx2 > 0, s1 - prev, np.inf)
    take_ub = (diff_ub <= max_diff) & (diff_ub < diff_lb)
    take_lb = ~take_ub & (diff_lb <= max_diff) & (diff_lb <= diff_ub)
    ok = inside & (take_ub | take_lb)
    best = np.where(take_ub, idx2, idx2 - 1)
    return np.nonzero(ok)[0].astype(np.int64), best[ok].astype(np.int64)


def associate_nearest(stamps_ref: Array, stamps_est: Array, max_diff: float = 0.01,
                      offset_est: float = 0.0) -> tuple[IntArray, IntArray]:
    """evo's ``associate_trajectories`` (nearest-time method) on timestamps only.

    evo matches from the trajectory with fewer poses (the estimate on ties) into the other,
    applying the offset to the estimate's stamps.

    Args:
        stamps_ref: (N,) reference seconds.
        stamps_est: (M,) estimate seconds.
        max_diff: largest accepted difference, seconds.
        offset_est: time offset of the estimate (evo's ``--t_offset``), seconds.

    Returns:
        (idx_ref, idx_est): (K,) index pairs, ordered like the shorter trajectory.
    """
    est_longer = len(stamps_est) > len(stamps_ref)
    if est_longer:
        i_ref, i_est = matching_time_indices(stamps_ref, stamps_est, max_diff, offset_est)
    else:
        i_est, i_ref = matching_time_indices(stamps_est, stamps_ref, max_diff, -offset_est)
    return i_ref, i_est


# --------------------------------------------------------------------------- interpolation
@dataclass(frozen=True)
class Bracket:
    """Where query timestamps fall in a sampled signal.

    Attributes:
        valid: (Q,) bool, the query lies inside ``[t_0, t_{N-1}]`` (and inside ``max_gap``).
        i0: (Q,) index of the sample at or before the query (``N - 2`` at the last sample).
        alpha: (Q,) fraction in [0, 1] from sample ``i0`` to ``i0 + 1``.
    """

    valid: NDArray[np.bool_]
    i0: IntArray
    alpha: Array


def bracket(sample_ns: IntArray, query_ns: IntArray, max_gap_ns: int | None = None) -> Bracket:
    """Locate queries between consecutive samples; no extrapolation.

    Args:
        sample_ns: (N,) strictly increasing sample times, ns.
        query_ns: (Q,) query times, ns.
        max_gap_ns: if given, a query between two samples further apart than this is invalid
            (a dropout of the reference is not bridged).

    Returns:
        The :class:`Bracket` of each query.
    """
    t = np.asarray(sample_ns, dtype=np.int64).reshape(-1)
    q = np.asarray(query_ns, dtype=np.int64).reshape(-1)
    if len(t) == 0:
        z = np.zeros(len(q), np.int64)
        return Bracket(np.zeros(len(q), bool), z, np.zeros(len(q)))
    if len(t) == 1:
        valid = q == t[0]
        return Bracket(valid, np.zeros(len(q), np.int64), np.zeros(len(q)))
    valid = (q >= t[0]) & (q <= t[-1])
    i0 = np.clip(np.searchsorted(t, q, side="right") - 1, 0, len(t) - 2)
    span = (t[i0 + 1] - t[i0]).astype(np.float64)
    alpha = np.clip((q - t[i0]).astype(np.float64) / span, 0.0, 1.0)
    if max_gap_ns is not None:
        exact = (q == t[i0]) | (q == t[i0 + 1])
        valid &= exact | ((t[i0 + 1] - t[i0]) <= max_gap_ns)
    return Bracket(valid, i0.astype(np.int64), alpha)


def interpolate_poses(traj: PoseTrajectory, query_ns: IntArray,
                      max_gap_ns: int | None = None) -> tuple[PoseTrajectory, NDArray[np.bool_]]:
    """Resample a trajectory: linear position, slerp rotation, no extrapolation.

    Args:
        traj: the trajectory to resample (e.g. ``mocap_from_rig`` at 120 Hz).
        query_ns: (Q,) timestamps, ns.
        max_gap_ns: do not interpolate across sample gaps longer than this.

    Returns:
        (resampled, valid): the poses at the valid queries (in query order) and the (Q,)
        mask of queries that could be interpolated.
    """
    q = np.asarray(query_ns, dtype=np.int64).reshape(-1)
    b = bracket(traj.timestamps_ns, q, max_gap_ns)
    if len(traj) == 1:
        idx = np.zeros(int(b.valid.sum()), np.int64)
        return PoseTrajectory(q[b.valid], traj.R[idx], traj.t[idx]), b.valid
    i0, a = b.i0[b.valid], b.alpha[b.valid]
    t = traj.t[i0] + a[:, None] * (traj.t[i0 + 1] - traj.t[i0])
    R = slerp(traj.R[i0], traj.R[i0 + 1], a)
    return PoseTrajectory(q[b.valid], R, t), b.valid


def interpolate_hand(track: HandTrack, query_ns: IntArray) -> tuple[NDArray[np.bool_], Array]:
    """Resample a reference hand linearly at query timestamps.

    A hand is present at a query only when both bracketing samples are present (a query on
    a sample needs that sample only); nothing is extrapolated.

    Args:
        track: the hand at its own rate (joints (T, 21, 3), metres).
        query_ns: (Q,) timestamps, ns.

    Returns:
        (present, joints): (Q,) bool and (Q, 21, 3) metres (NaN where not present).
    """
    q = np.asarray(query_ns, dtype=np.int64).reshape(-1)
    joints = np.full((len(q), track.joints.shape[1], 3), np.nan)
    b = bracket(track.timestamps_ns, q)
    if len(track) < 2:
        present = b.valid & (track.present[0] if len(track) else False)
        if len(track):
            joints[present] = track.joints[0]
        return present, joints
    i0, a = b.i0, b.alpha
    p0, p1 = track.present[i0], track.present[i0 + 1]
    present = b.valid & np.where(a == 0.0, p0, np.where(a == 1.0, p1, p0 & p1))
    j0, j1 = track.joints[i0], track.joints[i0 + 1]
    # Avoid 0 * NaN where one side is absent but unused.
    j0 = np.where(np.isfinite(j0), j0, 0.0)
    j1 = np.where(np.isfinite(j1), j1, 0.0)
    interp = j0 + a[:, None, None] * (j1 - j0)
    joints[present] = interp[present]
    return present, joints


def interpolate_flags(sample_ns: IntArray, flags: NDArray[np.bool_],
                      query_ns: IntArray) -> NDArray[np.bool_]:
    """Carry per-sample flags to query times: a query is flagged when a sample it is
    interpolated from is flagged (the sample itself for a query on a sample).

    Args:
        sample_ns: (N,) sample times, ns.
        flags: (N,) bool.
        query_ns: (Q,) query times, ns.

    Returns:
        (Q,) bool (False outside the samples' span).
    """
    f = np.asarray(flags, dtype=bool)
    b = bracket(sample_ns, query_ns)
    if len(f) < 2:
        return b.valid & (bool(f[0]) if len(f) else False)
    f0, f1 = f[b.i0], f[b.i0 + 1]
    hit = np.where(b.alpha == 0.0, f0, np.where(b.alpha == 1.0, f1, f0 | f1))
    return b.valid & hit


def median_period_ns(timestamps_ns: IntArray) -> float:
    """Median sample period of a timestamp series, ns (NaN for fewer than two samples)."""
    t = np.asarray(timestamps_ns, dtype=np.int64)
    if len(t) < 2:
        return float("nan")
    return float(np.median(np.diff(t)))
