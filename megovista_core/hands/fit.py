"""Per-frame articulated hand fit (IK) to 2D keypoints in a KB fisheye camera, batched (torch).

For each hand independently: find MANO ``global_orient``, ``hand_pose``, ``betas`` and the
wrist position in the camera frame that minimise

* a robust (Cauchy) 2D keypoint residual, weighted by keypoint confidence and normalised by
  the hand's box diagonal (a distant hand counts as much as a near one);
* a wrist-range term ``((‖wrist‖ − r) / σ)²`` where a metric range is known (the depth
  stage), which also makes the overall hand size (``betas``) observable;
* a weak prior pulling the fingers towards a relaxed hand and ``betas`` towards 0, and a
  C¹ ``relu²`` range-of-motion barrier on the anatomical angles of
  :mod:`megovista_core.hands.anatomy` (fingers flex only towards the palm, which also
  settles the palm-facing ambiguity of a monocular view).

The optimiser is Adam on all hands at once, started from each palm-PnP candidate
(:mod:`megovista_core.hands.palm_pose`); per hand the candidate with the lower final
objective wins. Without a range, ``betas`` stay at 0 (size and depth are not separable from
one view) and the depth comes from the model's metric size.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from numpy.typing import NDArray
from torch import Tensor

from megovista_core.camera import kannala_brandt_torch as kbt
from megovista_core.camera.kannala_brandt import KannalaBrandt
from megovista_core.geometry.so3 import so3_log
from megovista_core.hands.anatomy import joint_axes, rom_limits_rad
from megovista_core.hands.mano_layer import NUM_BETAS, HandLayer

Array = NDArray[np.float64]

# A relaxed hand, anatomical angles (degrees): MCP, PIP, DIP flexion of the four fingers and the
# thumb's CMC flexion/abduction, MCP and IP flexion (MANO joint order: index, middle, pinky,
# ring, thumb).
_RELAXED_DEG = np.zeros((15, 3))
for _k in range(4):
    _RELAXED_DEG[3 * _k: 3 * _k + 3, 0] = (20.0, 30.0, 15.0)
_RELAXED_DEG[12] = (10.0, 20.0, 0.0)
_RELAXED_DEG[13, 0] = 10.0
_RELAXED_DEG[14, 0] = 10.0


@dataclass(frozen=True)
class FitParams:
    """Settings of the per-frame fit.

    Attributes:
        iterations: Adam steps.
        lr: Adam learning rate (radians / metres per step scale).
        robust_fraction: Cauchy scale of the 2D residual, fraction of the box diagonal.
        w_prior: weight of the relaxed-hand prior (per joint angle, radians²).
        prior_sigma_deg: its angular scale.
        w_rom: weight of the range-of-motion barrier (radians²).
        depth_sigma_m: σ of the wrist-range term at confidence 1 (grows as 1/confidence).
        w_betas: weight of the ``betas`` prior (per unit²).
        min_conf: keypoints below this confidence are ignored.
        fit_betas_with_depth: fit ``betas`` where a wrist range is known.
    """

    iterations: int = 160
    lr: float = 0.03
    robust_fraction: float = 0.03
    w_prior: float = 0.02
    prior_sigma_deg: float = 35.0
    w_rom: float = 50.0
    depth_sigma_m: float = 0.01
    w_betas: float = 0.05
    min_conf: float = 0.05
    fit_betas_with_depth: bool = True


@dataclass
class FitResult:
    """The fitted hands (camera frame).

    Attributes:
        global_orient: (N, 3) axis-angle ``cam_from_hand``, radians.
        hand_pose: (N, 45) axis-angle finger pose (MANO order).
        betas: (N, 10) shape.
        transl: (N, 3) MANO translation, metres (wrist = rest wrist + transl).
        joints: (N, 21, 3) joints in the camera frame, metres, DESIGN 4.5 order.
        residual_px: (N,) confidence-weighted RMS 2D residual of the keypoints, pixels.
        objective: (N,) final objective value.
    """

    global_orient: Array
    hand_pose: Array
    betas: Array
    transl: Array
    joints: Array
    residual_px: Array
    objective: Array


def _matrix_log_torch(R: Tensor) -> Tensor:
    """Rotation matrices (..., 3, 3) -> axis-angle (...) for angles below π (init only)."""
    return torch.as_tensor(so3_log(R.detach().cpu().numpy()), dtype=R.dtype)


def fit_hands(layer: HandLayer, model: KannalaBrandt, keypoints: Array, R_init: Array, wrist_init: Array,
              wrist_range: Array | None = None, range_conf: Array | None = None,
              params: FitParams = FitParams()) -> FitResult:
    """Fit one side's hands to their keypoints.

    Args:
        layer: the hand model of that side.
        model: the camera the keypoints are in.
        keypoints: (N, 21, 3) ``u, v, conf``, pixels.
        R_init: (N, K, 3, 3) candidate ``cam_from_hand`` rotations (K ≥ 1).
        wrist_init: (N, K, 3) candidate wrist positions, metres.
        wrist_range: (N,) known wrist range, metres (NaN: unknown), or None.
        range_conf: (N,) its confidence in (0, 1], or None.
        params: settings.

    Returns:
        :class:`FitResult` with the best candidate per hand.
    """
    kp = np.asarray(keypoints, dtype=np.float64).reshape(-1, 21, 3)
    N = len(kp)
    K = R_init.shape[1]
    if N == 0:
        z = np.zeros((0,))
        return FitResult(np.zeros((0, 3)), np.zeros((0, 45)), np.zeros((0, NUM_BETAS)), np.zeros((0, 3)),
                         np.zeros((0, 21, 3)), z, z)
    dt = torch.float64
    rng_known = np.zeros(N, bool) if wrist_range is None else np.isfinite(np.asarray(wrist_range, float))
    r_val = np.zeros(N) if wrist_range is None else np.nan_to_num(np.asarray(wrist_range, float))
    r_conf = np.ones(N) if range_conf is None else np.clip(np.nan_to_num(np.asarray(range_conf, float)), 1e-3, 1)
    # Flatten the candidates: index b = i * K + k.
    B = N * K
    uv = torch.as_tensor(np.repeat(kp[:, :, :2], K, 0), dtype=dt)
    conf = np.repeat(kp[:, :, 2], K, 0)
    conf = np.where(conf >= params.min_conf, conf, 0.0)
    w = torch.as_tensor(conf, dtype=dt)
    spread = np.linalg.norm(kp[:, :, :2].max(1) - kp[:, :, :2].min(1), axis=1)
    scale = torch.as_tensor(np.repeat(np.maximum(params.robust_fraction * spread, 0.5), K), dtype=dt)
    known = torch.as_tensor(np.repeat(rng_known, K))
    r_t = torch.as_tensor(np.repeat(r_val, K), dtype=dt)
    sig = torch.as_tensor(np.repeat(params.depth_sigma_m / r_conf, K), dtype=dt)
    cam = torch.as_tensor(model.params, dtype=dt)
    axes = torch.as_tensor(joint_axes(layer.side), dtype=dt)            # (15, 3, 3)
    lim = torch.as_tensor(rom_limits_rad(), dtype=dt)                    # (15, 3, 2)
    relaxed = torch.as_tensor(np.radians(_RELAXED_DEG), dtype=dt)
    prior_sig = np.radians(params.prior_sigma_deg)

    go = _matrix_log_torch(torch.as_tensor(R_init.reshape(B, 3, 3), dtype=dt)).clone().requires_grad_(True)
    wrist = torch.as_tensor(wrist_init.reshape(B, 3), dtype=dt).clone().requires_grad_(True)
    # Start the fingers relaxed: hand_pose = Σ angle · axis (exact for single-axis rotations).
    pose0 = torch.einsum("kj,kji->ki", relaxed, axes).reshape(1, 45).expand(B, 45)
    pose = pose0.clone().requires_grad_(True)
    betas = torch.zeros(B, NUM_BETAS, dtype=dt, requires_grad=True)
    fit_b = torch.as_tensor(np.repeat(rng_known & params.fit_betas_with_depth, K))
    layer = layer.to(dt)
    opt = torch.optim.Adam([go, wrist, pose, betas], lr=params.lr)

    def objective() -> tuple[Tensor, Tensor, Tensor]:
        b = torch.where(fit_b[:, None], betas, torch.zeros_like(betas))
        transl = wrist - layer.rest_joints(b)[:, 0]
        J = layer(go, pose, b, transl).joints                            # (B, 21, 3)
        proj = kbt.project(cam, J)
        res2 = ((proj - uv) ** 2).sum(-1)                                 # (B, 21)
        robust = torch.log1p(res2 / scale[:, None] ** 2)
        wsum = w.sum(1).clamp_min(1e-6)
        e2d = (w * robust).sum(1) / wsum
        ang = torch.einsum("kji,bki->bkj", axes, pose.reshape(B, 15, 3))  # (B, 15, 3)
        rom = (torch.relu(ang - lim[..., 1]) ** 2 + torch.relu(lim[..., 0] - ang) ** 2).sum((1, 2))
        prior = (((ang - relaxed) / prior_sig) ** 2).sum((1, 2))
        rngerr = torch.where(known, ((J[:, 0].norm(dim=-1) - r_t) / sig) ** 2, torch.zeros_like(r_t))
        total = (e2d + params.w_rom * rom + params.w_prior * prior + rngerr
                 + params.w_betas * (b ** 2).sum(1))
        rms = torch.sqrt((w * res2).sum(1) / wsum)
        return total, rms, J

    for it in range(params.iterations):
        if it == int(0.6 * params.iterations):
            for g in opt.param_groups:
                g["lr"] = params.lr * 0.3
        opt.zero_grad()
        total, _, _ = objective()
        total.sum().backward()
        opt.step()
    with torch.no_grad():
        total, rms, J = objective()
        b = torch.where(fit_b[:, None], betas, torch.zeros_like(betas))
        transl = wrist - layer.rest_joints(b)[:, 0]
    tot = total.numpy().reshape(N, K)
    best = np.argmin(np.where(np.isfinite(tot), tot, np.inf), axis=1)
    sel = np.arange(N) * K + best
    return FitResult(go.detach().numpy()[sel], pose.detach().numpy()[sel], b.numpy()[sel],
                     transl.numpy()[sel], J.numpy()[sel], rms.numpy()[sel], tot[np.arange(N), best])


__all__ = ["FitParams", "FitResult", "fit_hands"]
