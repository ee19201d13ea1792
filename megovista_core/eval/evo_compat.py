"""evo-compatible APE and RPE (evo 1.38.1's ``evo_ape`` / ``evo_rpe`` defaults, reproduced).

These are *not* the paper's metrics (those are in :mod:`megovista_core.eval.head`, with a
hand-eye gauge and scale fixed at 1); they exist so that the numbers can be checked against a
peer and compared with published evo figures. What is reproduced, from evo's own source:

* association: :func:`megovista_core.eval.association.associate_nearest` (``t_max_diff``
  0.01 s, optional ``t_offset``); paths without time (KITTI) are paired by index;
* ``-a`` / ``-as``: Umeyama on positions, estimate onto reference (``ref ≈ s R est + t``),
  applied as ``p ← R (s p) + t`` and ``R_est ← R R_est``;
* APE ``trans_part``: ``‖p_est − p_ref‖``; ``angle_deg``: angle of ``T_est⁻¹ T_ref``;
* RPE: pairs from evo's ``filter_pairs_by_index`` / ``filter_pairs_by_path`` with
  ``all_pairs=False`` (consecutive pairs), taken on the *estimate* as evo's CLI does unless
  ``pairs_from_reference``; error ``E = (Q_i⁻¹ Q_j)⁻¹ (P_i⁻¹ P_j)`` with inverses by
  transpose (KITTI's not-quite-orthonormal matrices are used as written, like evo);
  ``trans_part`` ``‖t(E)‖``, ``angle_deg`` the rotation-vector angle of ``R(E)``;
* statistics: rmse, mean, median, std (population), min, max, sse.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Literal

import numpy as np
from numpy.typing import NDArray
from scipy.spatial.transform import Rotation

from megovista_core.eval.association import associate_nearest
from megovista_core.eval.readers import ForeignTrajectory
from megovista_core.geometry.umeyama import umeyama

Array = NDArray[np.float64]
Relation = Literal["trans_part", "angle_deg", "angle_rad"]
DeltaUnit = Literal["f", "m"]


def error_statistics(errors: Array) -> dict[str, float]:
    """evo's statistics of an error array.

    Args:
        errors: (K,) non-negative errors, K >= 1.

    Returns:
        ``{"rmse", "mean", "median", "std", "min", "max", "sse"}``.
    """
    e = np.asarray(errors, dtype=np.float64).reshape(-1)
    if len(e) == 0:
        nan = float("nan")
        return {"rmse": nan, "mean": nan, "median": nan, "std": nan, "min": nan, "max": nan,
                "sse": 0.0}
    sq = np.power(e, 2)
    return {"rmse": math.sqrt(np.mean(sq)), "mean": float(np.mean(e)),
            "median": float(np.median(e)), "std": float(np.std(e)), "min": float(np.min(e)),
            "max": float(np.max(e)), "sse": float(np.sum(sq))}


@dataclass(frozen=True)
class EvoResult:
    """One evo-style metric.

    Attributes:
        errors: (K,) per-pose (APE) or per-pair (RPE) errors, metres or degrees/radians.
        stats: :func:`error_statistics` of ``errors``.
        num_matched: poses after association.
        scale: the Umeyama scale correction (1.0 without ``correct_scale``).
        pairs: (K, 2) index pairs for RPE, empty for APE.
    """

    errors: Array
    stats: dict[str, float]
    num_matched: int
    scale: float = 1.0
    pairs: NDArray[np.int64] = field(default_factory=lambda: np.zeros((0, 2), np.int64))


def associate(ref: ForeignTrajectory, est: ForeignTrajectory, max_diff: float = 0.01,
              offset_est: float = 0.0) -> tuple[ForeignTrajectory, ForeignTrajectory]:
    """Synchronise like evo: nearest timestamps, or index pairing for paths without time.

    Raises:
        ValueError: no timestamps matched, or paths of different lengths.
    """
    if ref.timestamps_s is None or est.timestamps_s is None:
        if len(ref) != len(est):
            raise ValueError(f"paths without time must have equal lengths: {len(ref)}, {len(est)}")
        return ref, est
    i_ref, i_est = associate_nearest(ref.timestamps_s, est.timestamps_s, max_diff, offset_est)
    if len(i_ref) == 0:
        raise ValueError(f"no matching timestamps between {ref.name} and {est.name} "
                         f"(max diff {max_diff} s, offset {offset_est} s)")
    return ref.subset(i_ref), est.subset(i_est)


def _inverse(T: Array) -> Array:
    Rt = np.swapaxes(T[..., :3, :3], -1, -2)
    out = np.zeros(T.shape)
    out[..., :3, :3] = Rt
    out[..., :3, 3] = -np.einsum("...ij,...j->...i", Rt, T[..., :3, 3])
    out[..., 3, 3] = 1.0
    return out


def _angles(R: Array, relation: Relation) -> Array:
    a = np.linalg.norm(Rotation.from_matrix(R).as_rotvec(), axis=-1)
    return np.rad2deg(a) if relation == "angle_deg" else a


def align_umeyama(ref: ForeignTrajectory, est: ForeignTrajectory,
                  correct_scale: bool) -> tuple[ForeignTrajectory, float]:
    """evo's ``-a`` / ``-as``: the estimate moved onto the reference by Umeyama on positions.

    Returns:
        (aligned estimate, scale).
    """
    sim = umeyama(est.positions, ref.positions, with_scale=correct_scale)
    P = est.poses.copy()
    P[:, :3, 3] = (sim.s * P[:, :3, 3]) @ sim.R.T + sim.t
    P[:, :3, :3] = sim.R @ P[:, :3, :3]
    return ForeignTrajectory(P, est.timestamps_s, est.name), float(sim.s)


def ape(ref: ForeignTrajectory, est: ForeignTrajectory, *, align: bool = True,
        correct_scale: bool = False, relation: Relation = "trans_part",
        max_diff: float = 0.01, offset_est: float = 0.0) -> EvoResult:
    """``evo_ape`` (``-a`` by default here; ``correct_scale`` is ``-s``).

    Args:
        ref: reference trajectory.
        est: estimate.
        align: Umeyama alignment (``-a``).
        correct_scale: also fit the scale (``-s``; with ``align``: ``-as``).
        relation: ``trans_part`` (metres) or ``angle_deg`` / ``angle_rad``.
        max_diff: association ``t_max_diff``, seconds.
        offset_est: association ``t_offset``, seconds.

    Returns:
        The per-pose errors and their statistics.
    """
    ref_s, est_s = associate(ref, est, max_diff, offset_est)
    scale = 1.0
    if align:
        est_s, scale = align_umeyama(ref_s, est_s, correct_scale)
    elif correct_scale:
        sim = umeyama(est_s.positions, ref_s.positions, with_scale=True)
        P = est_s.poses.copy()
        P[:, :3, 3] *= sim.s
        est_s, scale = ForeignTrajectory(P, est_s.timestamps_s, est_s.name), float(sim.s)
    if relation == "trans_part":
        err = np.linalg.norm(est_s.positions - ref_s.positions, axis=1)
    else:
        E = _inverse(est_s.poses) @ ref_s.poses
        err = _angles(E[:, :3, :3], relation)
    return EvoResult(err, error_statistics(err), len(ref_s), scale)


def pairs_by_index(n: int, delta: int) -> NDArray[np.int64]:
    """evo's ``filter_pairs_by_index(all_pairs=False)``: (0, d), (d, 2d), ...

    Returns:
        (K, 2) index pairs.
    """
    ids = np.arange(0, n, delta, dtype=np.int64)
    return np.stack([ids[:-1], ids[1:]], axis=1)


def pairs_by_path(positions: Array, delta: float) -> NDArray[np.int64]:
    """evo's ``filter_pairs_by_path(all_pairs=False)``: consecutive pairs at each ``delta``
    metres of travelled path (the accumulator restarts at every accepted pose).

    Args:
        positions: (N, 3) metres.
        delta: path length, metres.

    Returns:
        (K, 2) index pairs.
    """
    steps = np.linalg.norm(np.diff(positions, axis=0), axis=1)
    ids = [0]
    current = 0.0
    for i, s in enumerate(steps.tolist(), start=1):
        current += s
        if current >= delta:
            ids.append(i)
            current = 0.0
    a = np.asarray(ids, dtype=np.int64)
    return np.stack([a[:-1], a[1:]], axis=1)


def rpe(ref: ForeignTrajectory, est: ForeignTrajectory, *, delta: float = 1.0,
        delta_unit: DeltaUnit = "f", relation: Relation = "trans_part",
        pairs_from_reference: bool = False, align: bool = False, correct_scale: bool = False,
        max_diff: float = 0.01, offset_est: float = 0.0) -> EvoResult:
    """``evo_rpe`` with consecutive pairs (``all_pairs=False``).

    Args:
        ref: reference trajectory.
        est: estimate.
        delta: pair distance, in frames (``delta_unit="f"``) or metres of path (``"m"``).
        delta_unit: ``f`` or ``m``.
        relation: ``trans_part`` (metres) or ``angle_deg`` / ``angle_rad``.
        pairs_from_reference: choose the pairs on the reference (evo's
            ``--pairs_from_reference``); evo's default takes them on the estimate.
        align: Umeyama alignment first (``-a``).
        correct_scale: fit the scale (``-s``).
        max_diff: association ``t_max_diff``, seconds.
        offset_est: association ``t_offset``, seconds.

    Returns:
        The per-pair errors, their statistics and the pairs.

    Raises:
        ValueError: no pair for this delta.
    """
    ref_s, est_s = associate(ref, est, max_diff, offset_est)
    scale = 1.0
    if align or correct_scale:
        if align:
            est_s, scale = align_umeyama(ref_s, est_s, correct_scale)
        else:
            sim = umeyama(est_s.positions, ref_s.positions, with_scale=True)
            P = est_s.poses.copy()
            P[:, :3, 3] *= sim.s
            est_s, scale = ForeignTrajectory(P, est_s.timestamps_s, est_s.name), float(sim.s)
    base = ref_s if pairs_from_reference else est_s
    if delta_unit == "f":
        if float(delta) != int(delta):
            raise ValueError(f"delta must be an integer number of frames, got {delta}")
        pairs = pairs_by_index(len(base), int(delta))
    elif delta_unit == "m":
        pairs = pairs_by_path(base.positions, float(delta))
    else:
        raise ValueError(f"unsupported delta unit {delta_unit!r} (use 'f' or 'm')")
    if len(pairs) == 0:
        raise ValueError(f"delta = {delta} ({delta_unit}) produced no pairs")
    i, j = pairs[:, 0], pairs[:, 1]
    Q, P = ref_s.poses, est_s.poses
    E = _inverse(_inverse(Q[i]) @ Q[j]) @ (_inverse(P[i]) @ P[j])
    if relation == "trans_part":
        err = np.linalg.norm(E[:, :3, 3], axis=1)
    else:
        err = _angles(E[:, :3, :3], relation)
    return EvoResult(err, error_statistics(err), len(ref_s), scale, pairs)
