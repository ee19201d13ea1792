"""Per-frame articulated hand fit (IK) to 2D keypoints in a KB fisheye camera, batched.

For each hand independently: find MANO ``global_orient``, ``hand_pose``, ``betas`` and the
wrist position in the camera frame that minimise

* a robust (Cauchy) 2D keypoint term, weighted by keypoint confidence and normalised by the
  hand's keypoint spread, so a distant hand counts as much as a near one;
* a wrist-range term ``((‖wrist‖ − r) / σ)²`` where a metric range is known (the depth
  stage), which also makes the overall hand size observable;
* a weak prior towards a relaxed hand, a prior on ``betas``, and a C¹ ``relu²``
  range-of-motion barrier on the anatomical angles of :mod:`megovista_core.mano.anatomy`
  (fingers flex only towards the palm, which also settles the palm-facing ambiguity of a
  monocular view).

The solver is Levenberg–Marquardt with iteratively reweighted residuals, vectorised over
hands, with the analytic Jacobian of the kinematic tree: a change ``dθ`` of joint ``k``'s
axis-angle turns every descendant about joint ``k`` by ``ω = G_k · J_r(θ_k) · dθ`` (``G_k``
its global rotation, ``J_r`` the right Jacobian of SO(3)), chained with the KB projection
Jacobian. It starts from each palm-PnP candidate (:mod:`megovista_core.mano.palm_pose`)
and keeps per hand the candidate with the lower objective. The kinematics are the layer's
joint skeleton (``rest_joints`` and its shape directions): exact for the built-in skeleton;
for official MANO the fingertips are treated as rigid on their last bone during the solve
(the mesh's pose correctives move them by a few millimetres), and the returned joints are
the layer's own forward pass. Without a range the first shape coefficient (overall size)
stays 0: size and depth are not separable from one view.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from numpy.typing import NDArray

from megovista_core.camera.kannala_brandt import KannalaBrandt
from megovista_core.geometry.so3 import hat, so3_exp, so3_log
from megovista_core.mano.anatomy import joint_axes, rom_limits_rad
from megovista_core.mano.layer import NUM_BETAS, PARENTS21, HandLayer
from megovista_core.mano.skeleton import OPENPOSE_FROM_MANO21
from megovista_core.params import Params, bad

Array = NDArray[np.float64]

# A relaxed hand, anatomical angles (degrees), MANO joint order (index, middle, pinky, ring, thumb).
RELAXED_DEG = np.zeros((15, 3))
for _k in range(4):
    RELAXED_DEG[3 * _k: 3 * _k + 3, 0] = (20.0, 30.0, 15.0)
RELAXED_DEG[12] = (10.0, 20.0, 0.0)
RELAXED_DEG[13, 0] = 10.0
RELAXED_DEG[14, 0] = 10.0

# ANCESTOR[k, j]: MANO joint k (0..15) is a strict ancestor of MANO21 joint j.
ANCESTOR = np.zeros((16, 21), dtype=bool)
for _j in range(21):
    _p = int(PARENTS21[_j])
    while _p >= 0:
        ANCESTOR[_p, _j] = True
        _p = int(PARENTS21[_p])

NP_GO, NP_POSE, NP_WRIST, NP_BETAS = 3, 45, 3, NUM_BETAS
NP = NP_GO + NP_POSE + NP_WRIST + NP_BETAS   # 61 parameters per hand
S_GO, S_POSE, S_WRIST, S_BETAS = 0, 3, 48, 51


@dataclass(frozen=True, kw_only=True)
class FitParams(Params):
    """Settings of the per-frame fit.

    Attributes:
        iterations: Levenberg–Marquardt iterations.
        robust_fraction: Cauchy scale of the 2D residual, fraction of the keypoint spread.
        w_prior: weight of the relaxed-hand prior.
        prior_sigma_deg: its angular scale, degrees.
        w_rom: weight of the range-of-motion barrier (per radian²).
        depth_sigma_m: σ of the wrist-range term at confidence 1 (σ / confidence otherwise).
        w_betas: weight of the ``betas`` prior (per unit²).
        min_conf: keypoints below this confidence are ignored.
        fit_betas: fit the proportions (``betas[1:]``) always and the size (``betas[0]``)
            where a wrist range is known.
        settled_step: a hand whose step changes no parameter by more than this (radians,
            metres, shape units) stops iterating (0: every hand takes every iteration).
    """

    iterations: int = 20
    robust_fraction: float = 0.03
    w_prior: float = 0.02
    prior_sigma_deg: float = 35.0
    w_rom: float = 50.0
    depth_sigma_m: float = 0.01
    w_betas: float = 0.05
    min_conf: float = 0.05
    fit_betas: bool = True
    settled_step: float = 1e-6

    def validate(self) -> None:
        if self.iterations < 0:
            raise bad("iterations", "must be >= 0")
        if self.settled_step < 0:
            raise bad("settled_step", "must be >= 0 (0: every hand takes every iteration)")


@dataclass
class FitResult:
    """The fitted hands, in the camera frame.

    Attributes:
        global_orient: (N, 3) axis-angle ``cam_from_hand``, radians.
        hand_pose: (N, 45) axis-angle finger pose (MANO order), radians.
        betas: (N, 10) shape.
        transl: (N, 3) MANO translation, metres (the layer's wrist = rest wrist + transl).
        joints: (N, 21, 3) joints in the camera frame, metres, DESIGN 4.5 order.
        residual_px: (N,) confidence-weighted RMS 2D residual, pixels.
        objective: (N,) final objective value.
        median_residual_px: (N,) median 2D residual over the used keypoints, pixels (robust
            to the odd outlier keypoint, for accepting a fit).
    """

    global_orient: Array
    hand_pose: Array
    betas: Array
    transl: Array
    joints: Array
    residual_px: Array
    objective: Array
    median_residual_px: Array = None  # type: ignore[assignment]


def right_jacobian(w: Array) -> Array:
    """(..., 3, 3) right Jacobian of SO(3): ``exp(w + dw) ≈ exp(w) exp(J_r(w) dw)``."""
    w = np.asarray(w, dtype=np.float64)
    t2 = np.sum(w * w, axis=-1)[..., None, None]
    t = np.sqrt(t2)
    small = t2 < 1e-10
    ts = np.where(small, 1.0, t)
    a = np.where(small, 0.5 - t2 / 24.0, (1.0 - np.cos(ts)) / ts**2)
    b = np.where(small, 1.0 / 6.0 - t2 / 120.0, (ts - np.sin(ts)) / ts**3)
    K = hat(w)
    return np.eye(3) - a * K + b * (K @ K)


class _Skeleton:
    """The layer's joint skeleton in MANO21 order, numpy float64."""

    def __init__(self, layer: HandLayer) -> None:
        self.rest = layer.rest21.detach().cpu().numpy().astype(np.float64)           # (21, 3)
        self.dirs = layer.shape_dirs21.detach().cpu().numpy().astype(np.float64)     # (10, 21, 3)
        self.axes = joint_axes(layer.side)                                          # (15, 3, 3)

    def forward(self, p: Array, with_jacobian: bool) -> tuple[Array, Array | None]:
        """Joints (B, 21, 3) in MANO21 order and optionally d joints / d params (B, 21, 3, 61)."""
        B = len(p)
        go, pose, wrist, betas = (p[:, S_GO:S_POSE], p[:, S_POSE:S_WRIST].reshape(B, 15, 3),
                                  p[:, S_WRIST:S_BETAS], p[:, S_BETAS:])
        J = self.rest[None] + np.einsum("bk,kjc->bjc", betas, self.dirs)            # (B, 21, 3)
        aa = np.concatenate([go[:, None], pose], 1)                                 # (B, 16, 3)
        R = so3_exp(aa)
        GR = np.empty((B, 16, 3, 3))
        P = np.empty((B, 21, 3))
        GR[:, 0] = R[:, 0]
        P[:, 0] = wrist
        for j in range(1, 21):
            q = int(PARENTS21[j])
            P[:, j] = P[:, q] + np.einsum("bij,bj->bi", GR[:, q], J[:, j] - J[:, q])
            if j < 16:
                GR[:, j] = GR[:, q] @ R[:, j]
        if not with_jacobian:
            return P, None
        D = np.zeros((B, 21, 3, NP))
        # Rotations: ω_k = G_k J_r(θ_k) (columns per parameter), dp_j = ω × (p_j − p_k).
        W = GR @ right_jacobian(aa)                                                 # (B, 16, 3, 3)
        for k in range(16):
            desc = np.nonzero(ANCESTOR[k])[0]
            if len(desc) == 0:
                continue
            rel = P[:, desc] - P[:, k:k + 1]                                       # (B, d, 3)
            # cross(ω_c, rel) for each column c: −hat(rel) @ W_k
            blk = -np.einsum("bdij,bjc->bdic", hat(rel), W[:, k])                   # (B, d, 3, 3)
            col = S_GO if k == 0 else S_POSE + 3 * (k - 1)
            D[:, desc, :, col:col + 3] = blk
        D[:, :, :, S_WRIST:S_BETAS] = np.eye(3)
        # Shape: dp_j/dβ = dp_parent/dβ + G_parent (dirs_j − dirs_parent).
        dB = np.zeros((B, 21, 3, NP_BETAS))
        dirs = np.transpose(self.dirs, (1, 2, 0))                                    # (21, 3, 10)
        for j in range(1, 21):
            q = int(PARENTS21[j])
            dB[:, j] = dB[:, q] + np.einsum("bij,jk->bik", GR[:, q], dirs[j] - dirs[q])
        D[:, :, :, S_BETAS:] = dB
        return P, D


def _normal_equations(sk: _Skeleton, model: KannalaBrandt, p: Array, uv: Array, conf: Array, scale: Array,
                      known: NDArray[np.bool_], r_t: Array, sig: Array, params: FitParams, lim: Array,
                      relaxed: Array, with_jacobian: bool) -> tuple[Array, Array, Array | None, Array | None]:
    """The objective (B,), the RMS 2D residual (B,) px and, optionally, the Gauss–Newton
    normal equations ``H = JᵀJ`` (B, 61, 61), ``g = Jᵀr`` (B, 61) of the reweighted residuals.

    The angle terms (barrier, prior) act on one joint's three parameters each, so their blocks
    are added directly instead of through full Jacobian rows.
    """
    B = len(p)
    P, D = sk.forward(p, with_jacobian)
    P = P[:, OPENPOSE_FROM_MANO21]
    proj, valid = model.project(P)
    e = (proj - uv) / scale[:, None, None]                                          # (B, 21, 2)
    e2 = np.sum(e * e, -1)
    c = np.where(valid, conf, 0.0)
    csum = np.maximum(c.sum(1), 1e-6)
    pose = p[:, S_POSE:S_WRIST].reshape(B, 15, 3)
    ang = np.einsum("kji,bki->bkj", sk.axes, pose)                                  # (B, 15, 3)
    hi = ang - lim[..., 1]
    lo = lim[..., 0] - ang
    ps = 1.0 / np.radians(params.prior_sigma_deg)
    rng = np.linalg.norm(P[:, 0], axis=1)
    r_d = np.where(known, (rng - r_t) / sig, 0.0)
    betas = p[:, S_BETAS:]
    obj = ((c * np.log1p(e2)).sum(1) / csum
           + params.w_rom * ((np.maximum(hi, 0) ** 2).sum((1, 2)) + (np.maximum(lo, 0) ** 2).sum((1, 2)))
           + params.w_prior * ps**2 * ((ang - relaxed) ** 2).sum((1, 2)) + r_d**2
           + params.w_betas * (betas**2).sum(1))
    rms = np.sqrt((c * np.sum((proj - uv) ** 2, -1)).sum(1) / csum)
    if not with_jacobian:
        return obj, rms, None, None
    assert D is not None
    # 2D keypoints, IRLS weights of the Cauchy loss.
    w2d = c / (1.0 + e2) / csum[:, None]
    r2d = (np.sqrt(w2d)[..., None] * e).reshape(B, 42)
    D = D[:, OPENPOSE_FROM_MANO21]
    Jp = model.project_jacobian(P)                                                   # (B, 21, 2, 3)
    J2 = np.einsum("bjuc,bjcp->bjup", Jp, D, optimize=True)
    J2 = ((np.sqrt(w2d) / scale[:, None])[..., None, None] * J2).reshape(B, 42, NP)
    Jt = torch.from_numpy(J2)
    H = (Jt.transpose(1, 2) @ Jt).numpy()
    g = (Jt.transpose(1, 2) @ torch.from_numpy(r2d)[..., None])[..., 0].numpy()
    # Angle terms: residual rows c·(axis · θ_k) with per-row coefficient c.
    coef2 = (params.w_rom * ((hi > 0).astype(float) + (lo > 0).astype(float))
             + params.w_prior * ps**2)                                               # (B, 15, 3)
    grad = (params.w_rom * (np.maximum(hi, 0) - np.maximum(lo, 0))
            + params.w_prior * ps**2 * (ang - relaxed))                              # (B, 15, 3)
    Hk = np.einsum("bkj,kja,kjc->bkac", coef2, sk.axes, sk.axes, optimize=True)     # (B, 15, 3, 3)
    gk = np.einsum("bkj,kja->bka", grad, sk.axes)                                    # (B, 15, 3)
    for k in range(15):
        sl = slice(S_POSE + 3 * k, S_POSE + 3 * k + 3)
        H[:, sl, sl] += Hk[:, k]
        g[:, sl] += gk[:, k]
    # Wrist range.
    u0 = P[:, 0] / np.maximum(rng, 1e-9)[:, None]
    jd = np.where(known[:, None], np.einsum("bc,bcp->bp", u0, D[:, 0]) / sig[:, None], 0.0)
    H += jd[:, :, None] * jd[:, None, :]
    g += jd * r_d[:, None]
    # Shape prior.
    idx = np.arange(S_BETAS, NP)
    H[:, idx, idx] += params.w_betas
    g[:, S_BETAS:] += params.w_betas * betas
    return obj, rms, H, g


def _lm_step(H: Array, g: Array, lam: Array, frozen: NDArray[np.bool_]) -> Array:
    """Batched damped Gauss–Newton step ``−(H + λ diag H)⁻¹ g`` with frozen parameters (torch
    batched linear algebra: far faster than looping LAPACK over small systems)."""
    keep = torch.from_numpy(~frozen).to(torch.float64)                            # (B, P)
    A = torch.from_numpy(H) * keep[:, :, None] * keep[:, None, :]
    gt = torch.from_numpy(g) * keep
    diag = A.diagonal(dim1=1, dim2=2)
    diag.add_(torch.from_numpy(lam)[:, None] * (diag + 1e-6) + (1.0 - keep))
    # Damped Gauss–Newton matrices are positive definite: Cholesky, with LU where one is not.
    L, info = torch.linalg.cholesky_ex(A)
    step = -torch.cholesky_solve(gt[..., None], L)[..., 0]
    indefinite = info != 0
    if bool(indefinite.any()):
        step[indefinite] = -torch.linalg.solve(A[indefinite], gt[indefinite][..., None])[..., 0]
    return (step * keep).numpy()


def fit_hands(layer: HandLayer, model: KannalaBrandt, keypoints: Array, R_init: Array, wrist_init: Array,
              wrist_range: Array | None = None, range_conf: Array | None = None,
              params: FitParams = FitParams(), pose_init: Array | None = None) -> FitResult:
    """Fit one side's hands to their keypoints.

    Args:
        layer: the hand model of that side.
        model: the camera the keypoints are in.
        keypoints: (N, 21, 3) ``u, v, conf``, pixels.
        R_init: (N, K, 3, 3) candidate ``cam_from_hand`` rotations (K ≥ 1).
        wrist_init: (N, K, 3) candidate wrist positions, metres.
        wrist_range: (N,) known wrist range, metres (NaN: unknown), or None.
        range_conf: (N,) its confidence in (0, 1], or None (1).
        params: settings.
        pose_init: (N, K, 45) starting finger poses per candidate (e.g. from
            :func:`megovista_core.mano.lifting.lift_hand_pose`); None starts relaxed.

    Returns:
        :class:`FitResult`, the best candidate per hand.
    """
    kp = np.asarray(keypoints, dtype=np.float64).reshape(-1, 21, 3)
    N = len(kp)
    if N == 0:
        z = np.zeros(0)
        return FitResult(np.zeros((0, 3)), np.zeros((0, 45)), np.zeros((0, NUM_BETAS)), np.zeros((0, 3)),
                         np.zeros((0, 21, 3)), z, z, z)
    K = int(R_init.shape[1])
    B = N * K
    sk = _Skeleton(layer)
    known1 = np.zeros(N, bool) if wrist_range is None else np.isfinite(np.asarray(wrist_range, float))
    r1 = np.zeros(N) if wrist_range is None else np.nan_to_num(np.asarray(wrist_range, float))
    c1 = np.ones(N) if range_conf is None else np.clip(np.nan_to_num(np.asarray(range_conf, float)), 1e-3, 1.0)
    rep = lambda a: np.repeat(a, K, 0)  # noqa: E731
    uv = rep(kp[:, :, :2])
    conf = rep(np.where(kp[:, :, 2] >= params.min_conf, kp[:, :, 2], 0.0))
    spread = np.linalg.norm(kp[:, :, :2].max(1) - kp[:, :, :2].min(1), axis=1)
    scale = rep(np.maximum(params.robust_fraction * spread, 0.5))
    known, r_t, sig = rep(known1), rep(r1), rep(params.depth_sigma_m / c1)
    lim = rom_limits_rad()
    relaxed = np.radians(RELAXED_DEG)
    p = np.zeros((B, NP))
    p[:, S_GO:S_POSE] = so3_log(np.asarray(R_init, float).reshape(B, 3, 3))
    if pose_init is None:
        p[:, S_POSE:S_WRIST] = np.einsum("kj,kji->ki", relaxed, sk.axes).reshape(45)
    else:
        p[:, S_POSE:S_WRIST] = np.asarray(pose_init, float).reshape(B, 45)
    p[:, S_WRIST:S_BETAS] = np.asarray(wrist_init, float).reshape(B, 3)
    # Which shape coefficients are free: proportions always (if fitting), size only with a range.
    free_b = np.zeros((B, NP_BETAS), bool)
    if params.fit_betas:
        free_b[:, 1:] = True
        free_b[:, 0] = known
    frozen = np.zeros((B, NP), bool)
    frozen[:, S_BETAS:] = ~free_b
    lam = np.full(B, 1e-2)
    rows = (uv, conf, scale, known, r_t, sig)
    fixed = (params, lim, relaxed)
    # Hands whose fit has settled (a step that changes no parameter by more than
    # ``settled_step``, or damping at its bound) leave the batch: the rest iterate alone.
    active = np.arange(B)
    for _ in range(params.iterations):
        if not len(active):
            break
        args = tuple(a[active] for a in rows) + fixed
        pa = p[active]
        obj, _, H, g = _normal_equations(sk, model, pa, *args, with_jacobian=True)
        assert H is not None and g is not None
        step = _lm_step(H, g, lam[active], frozen[active])
        p_new = pa + step
        obj_new, _, _, _ = _normal_equations(sk, model, p_new, *args, with_jacobian=False)
        better = np.isfinite(obj_new) & (obj_new < obj)
        p[active[better]] = p_new[better]
        la = np.where(better, np.maximum(lam[active] / 3.0, 1e-7), np.minimum(lam[active] * 4.0, 1e7))
        lam[active] = la
        if params.settled_step > 0:
            active = active[(np.abs(step).max(1) >= params.settled_step) & (la < 1e7)]
    args = rows + fixed
    obj, rms, _, _ = _normal_equations(sk, model, p, *args, with_jacobian=False)
    tot = np.where(np.isfinite(obj), obj, np.inf).reshape(N, K)
    best = np.argmin(tot, axis=1)
    sel = np.arange(N) * K + best
    ps = p[sel]
    go, pose, wrist, betas = ps[:, S_GO:S_POSE], ps[:, S_POSE:S_WRIST], ps[:, S_WRIST:S_BETAS], ps[:, S_BETAS:]
    transl = wrist - (sk.rest[None, 0] + np.einsum("bk,kc->bc", betas, sk.dirs[:, 0]))
    with torch.no_grad():
        joints = layer.joints_numpy(go, pose, betas, transl)
    uvp, okp = model.project(joints)
    d = np.linalg.norm(uvp - kp[:, :, :2], axis=2)
    used = okp & (kp[:, :, 2] >= params.min_conf)
    med = np.array([np.median(d[i][used[i]]) if used[i].any() else np.inf for i in range(N)])
    return FitResult(go, pose, betas, transl, joints, rms.reshape(N, K)[np.arange(N), best],
                     tot[np.arange(N), best], med)


__all__ = ["FitParams", "FitResult", "RELAXED_DEG", "fit_hands", "right_jacobian"]
