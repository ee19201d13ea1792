"""Head-trajectory metrics of the protocol (DESIGN 5): hand-eye aligned, scale fixed at 1.

Inputs are an estimate ``world_from_rig`` and a reference ``mocap_from_rig`` already on the
same timestamps (see :func:`megovista_core.eval.association.interpolate_poses`). The gauge
``world_from_mocap`` is fitted on whole poses: its rotation is the chordal mean of
``R_est R_refᵀ``, its translation the mean of ``p_est − R p_ref``.

* ATE RMSE (mm): RMS of ``‖p_est − (R p_ref + t)‖``;
* rotation error (deg): mean geodesic angle of ``R_estᵀ R R_ref``;
* RPE@1 s: for each frame i the frame j nearest to ``t_i + 1 s``, paired only when
  ``|t_j − (t_i + 1 s)|`` is at most half the estimate's median frame period; RMS
  translation (mm) and mean angle (deg) of ``(T_ref,i⁻¹ T_ref,j)⁻¹ (T_est,i⁻¹ T_est,j)``;
* fitted scale: Umeyama Sim3 with ``p_est ≈ s R p_ref + t`` (s < 1: the estimate is small),
  flagged ``ill_conditioned`` when the reference's largest extent is under 5 cm;
* *steady*: the same after dropping the first 5 s (from the first matched frame), gauge refit.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray
from scipy.spatial import ConvexHull
from scipy.spatial.distance import pdist

from megovista_core.eval.association import median_period_ns
from megovista_core.geometry.se3 import Rigid3, compose_poses, invert_poses
from megovista_core.geometry.so3 import angle_between, chordal_mean
from megovista_core.geometry.umeyama import umeyama
from megovista_core.labels.trajectory import PoseTrajectory

Array = NDArray[np.float64]

NS_PER_S = 1_000_000_000


@dataclass(frozen=True)
class HeadParams:
    """Thresholds of the head metrics (DESIGN 5 defaults).

    Attributes:
        rpe_delta_s: RPE interval, seconds.
        steady_skip_s: start of the *steady* window after the first matched frame, seconds.
        ill_conditioned_extent_m: below this largest reference distance the fitted scale is
            flagged ``ill_conditioned``, metres.
        min_frames: fewest matched frames for a section to be scored.
    """

    rpe_delta_s: float = 1.0
    steady_skip_s: float = 5.0
    ill_conditioned_extent_m: float = 0.05
    min_frames: int = 3


@dataclass(frozen=True)
class HeadMetrics:
    """One section (``full`` or ``steady``) of the head report.

    Attributes:
        n_frames: matched frames scored.
        ate_rmse_mm: position RMS after the whole-pose gauge, mm.
        rotation_deg: mean rotation error after the gauge, degrees.
        rpe1s_trans_mm: RMS relative translation error over ``rpe_delta_s``, mm (None: no pair).
        rpe1s_rot_deg: mean relative rotation error, degrees (None: no pair).
        rpe1s_pairs: number of RPE pairs.
        fitted_scale: Umeyama scale with ``estimate ≈ s · reference`` (None: degenerate).
        ill_conditioned: the reference spans less than ``ill_conditioned_extent_m``.
        reference_extent_m: largest distance between two reference positions, metres.
        gauge_world_from_mocap: the fitted gauge, ``{"qvec_wxyz", "tvec"}``.
    """

    n_frames: int
    ate_rmse_mm: float
    rotation_deg: float
    rpe1s_trans_mm: float | None
    rpe1s_rot_deg: float | None
    rpe1s_pairs: int
    fitted_scale: float | None
    ill_conditioned: bool
    reference_extent_m: float
    gauge_world_from_mocap: dict[str, list[float]]

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


def fit_gauge(est: PoseTrajectory, ref: PoseTrajectory) -> Rigid3:
    """Whole-pose gauge ``world_from_mocap`` with scale 1.

    Args:
        est: ``world_from_rig`` (N poses).
        ref: ``mocap_from_rig`` at the same N timestamps.

    Returns:
        ``G`` with ``T_est ≈ G · T_ref``: ``R = chordal_mean(R_est R_refᵀ)``,
        ``t = mean(p_est − R p_ref)``.
    """
    R = chordal_mean(est.R @ np.swapaxes(ref.R, -1, -2))
    t = np.mean(est.t - ref.t @ R.T, axis=0)
    return Rigid3(R, t)


def largest_extent(points: Array) -> float:
    """Largest distance between two of the points (exact, via the convex hull when many).

    Args:
        points: (N, 3) metres.

    Returns:
        The diameter of the point set, metres (0 for fewer than two points).
    """
    p = np.asarray(points, dtype=np.float64)
    if len(p) < 2:
        return 0.0
    if len(p) > 1500:
        try:
            p = p[ConvexHull(p, qhull_options="QJ").vertices]
        except Exception:  # degenerate beyond joggling: fall back to a bounded subsample
            p = p[np.linspace(0, len(p) - 1, 1500).astype(int)]
    return float(pdist(p).max())


def rpe_pairs(timestamps_ns: NDArray[np.int64], delta_s: float = 1.0) -> NDArray[np.int64]:
    """RPE pairs of the protocol: for each i the j nearest to ``t_i + delta``, kept only where
    ``|t_j − (t_i + delta)| <= period / 2`` (period = median frame period).

    Args:
        timestamps_ns: (N,) strictly increasing, ns.
        delta_s: interval, seconds.

    Returns:
        (K, 2) index pairs (i, j), j > i.
    """
    t = np.asarray(timestamps_ns, dtype=np.int64)
    if len(t) < 2:
        return np.zeros((0, 2), np.int64)
    half = median_period_ns(t) / 2.0
    target = t + int(round(delta_s * NS_PER_S))
    k = np.searchsorted(t, target)
    lo = np.clip(k - 1, 0, len(t) - 1)
    hi = np.clip(k, 0, len(t) - 1)
    d_lo = np.abs(t[lo] - target)
    d_hi = np.abs(t[hi] - target)
    j = np.where(d_hi < d_lo, hi, lo)  # the earlier frame on an exact tie
    d = np.minimum(d_lo, d_hi)
    i = np.arange(len(t))
    ok = (d <= half) & (j > i)
    return np.stack([i[ok], j[ok]], axis=1).astype(np.int64)


def relative_errors(est: PoseTrajectory, ref: PoseTrajectory,
                    pairs: NDArray[np.int64]) -> tuple[Array, Array]:
    """Relative-motion errors ``(T_ref,i⁻¹ T_ref,j)⁻¹ (T_est,i⁻¹ T_est,j)``.

    Returns:
        (translation norms (K,) metres, angles (K,) radians).
    """
    i, j = pairs[:, 0], pairs[:, 1]

    def rel(tr: PoseTrajectory) -> tuple[Array, Array]:
        Ri, ti = invert_poses(tr.R[i], tr.t[i])
        return compose_poses(Ri, ti, tr.R[j], tr.t[j])

    Rr, tr_ = rel(ref)
    Re, te = rel(est)
    Rri, tri = invert_poses(Rr, tr_)
    RE, tE = compose_poses(Rri, tri, Re, te)
    return np.linalg.norm(tE, axis=1), angle_between(np.broadcast_to(np.eye(3), RE.shape), RE)


def head_metrics(est: PoseTrajectory, ref: PoseTrajectory,
                 params: HeadParams = HeadParams()) -> HeadMetrics:
    """Score one section.

    Args:
        est: ``world_from_rig`` at N timestamps.
        ref: ``mocap_from_rig`` at the same timestamps.
        params: thresholds.

    Returns:
        The section's metrics.

    Raises:
        ValueError: mismatched timestamps or fewer than ``params.min_frames`` frames.
    """
    if len(est) != len(ref) or not np.array_equal(est.timestamps_ns, ref.timestamps_ns):
        raise ValueError("estimate and reference must share timestamps")
    if len(est) < params.min_frames:
        raise ValueError(f"{len(est)} matched frames, need {params.min_frames}")
    G = fit_gauge(est, ref)
    res = est.t - (ref.t @ G.R.T + G.t)
    ate = float(np.sqrt(np.mean(np.sum(res**2, axis=1))))
    rot = angle_between(est.R, np.broadcast_to(G.R, ref.R.shape) @ ref.R)
    pairs = rpe_pairs(est.timestamps_ns, params.rpe_delta_s)
    if len(pairs):
        et, er = relative_errors(est, ref, pairs)
        rpe_t: float | None = float(np.sqrt(np.mean(et**2))) * 1e3
        rpe_r: float | None = float(np.degrees(np.mean(er)))
    else:
        rpe_t = rpe_r = None
    extent = largest_extent(ref.t)
    try:
        scale: float | None = float(umeyama(ref.t, est.t, with_scale=True).s)
        if not np.isfinite(scale):
            scale = None
    except (ValueError, ZeroDivisionError, FloatingPointError):
        scale = None
    return HeadMetrics(
        n_frames=len(est), ate_rmse_mm=ate * 1e3, rotation_deg=float(np.degrees(rot.mean())),
        rpe1s_trans_mm=rpe_t, rpe1s_rot_deg=rpe_r, rpe1s_pairs=int(len(pairs)),
        fitted_scale=scale, ill_conditioned=bool(extent < params.ill_conditioned_extent_m),
        reference_extent_m=extent, gauge_world_from_mocap=G.to_dict())


def head_report(est: PoseTrajectory, ref: PoseTrajectory,
                params: HeadParams = HeadParams()) -> dict[str, Any]:
    """``{"full": ..., "steady": ...}`` for matched trajectories (``steady`` None when fewer
    than ``params.min_frames`` frames remain after the skip).

    Args:
        est: ``world_from_rig`` at the matched timestamps.
        ref: ``mocap_from_rig`` at the same timestamps.
        params: thresholds.
    """
    full = head_metrics(est, ref, params)
    t0 = int(est.timestamps_ns[0])
    keep = est.timestamps_ns >= t0 + int(round(params.steady_skip_s * NS_PER_S))
    steady = None
    if int(keep.sum()) >= params.min_frames:
        steady = head_metrics(est.subset(keep), ref.subset(keep), params).to_dict()
    return {"full": full.to_dict(), "steady": steady}


def sim3_metrics(est: PoseTrajectory, ref: PoseTrajectory, params: HeadParams = HeadParams()) -> dict[str, Any]:
    """Scores of a trajectory known only up to a similarity (a monocular reconstruction).

    The Umeyama Sim3 ``estimate ≈ s R reference + t`` on positions is fitted and removed:
    ATE is the RMS position residual in the reference's metres (residual / s), rotation the
    mean angle after ``R``, RPE@1s on the estimate rescaled by 1/s. The fitted scale is the
    headline: it is arbitrary without a metric gauge.

    Args:
        est: ``world_from_rig`` at N timestamps (arbitrary gauge and scale).
        ref: ``mocap_from_rig`` at the same timestamps.
        params: thresholds.
    """
    if len(est) != len(ref) or not np.array_equal(est.timestamps_ns, ref.timestamps_ns):
        raise ValueError("estimate and reference must share timestamps")
    S = umeyama(ref.t, est.t, with_scale=True)
    res = (est.t - S.apply(ref.t)) / S.s
    rot = angle_between(est.R, np.broadcast_to(S.R, ref.R.shape) @ ref.R)
    pairs = rpe_pairs(est.timestamps_ns, params.rpe_delta_s)
    scaled = PoseTrajectory(est.timestamps_ns, est.R, est.t / S.s)
    rpe_t = rpe_r = None
    if len(pairs):
        et, er = relative_errors(scaled, ref, pairs)
        rpe_t, rpe_r = float(np.sqrt(np.mean(et**2))) * 1e3, float(np.degrees(np.mean(er)))
    return {"n_frames": len(est), "ate_rmse_mm": float(np.sqrt(np.mean(np.sum(res**2, 1)))) * 1e3,
            "rotation_deg": float(np.degrees(rot.mean())), "rpe1s_trans_mm": rpe_t,
            "rpe1s_rot_deg": rpe_r, "rpe1s_pairs": int(len(pairs)), "fitted_scale": float(S.s)}
