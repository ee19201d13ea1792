"""The joint objective of both hands over a stretch of frames, in the metric world frame.

A *slot* is one hand at one frame. The variables of a slot are its world-frame MANO root
orientation (3), finger pose (45) and translation (3): ``x (N, 51)``; ``betas (2, 10)`` are per
hand. Slots are ordered by hand (left first), then frame, so each hand's slots are one
contiguous block. Temporal terms act on the ``pairs`` and ``triplets`` of consecutive frames
inside a hand's track. :meth:`SequenceObjective.residuals` returns every term's residuals with
the slots each row depends on (its *window*), which is all a Gauss–Newton solver needs to
assemble the block-banded normal equations; L-BFGS minimises the sum of squares.
"""

from __future__ import annotations

import copy
from dataclasses import dataclass, fields

import numpy as np
import torch
from torch import Tensor

from megovista_core.geometry.so3_torch import axis_angle_to_matrix
from megovista_core.mano.anatomy import joint_axes_torch, pose_to_anatomical_torch, rom_limits_rad
from megovista_core.mano.layer import HandLayer
from megovista_core.mano.optimise import terms
from megovista_core.mano.optimise.config import OptimiseConfig
from megovista_core.mano.optimise.torch_geometry import BEND_KIND

SIDES = ("left", "right")
NUM_VARS = 51  # orient 3 | pose 45 | transl 3
DATA_TERMS = ("reproj", "sdepth")


@dataclass
class ChunkProblem:
    """The data of one solve (tensors of the solver's dtype).

    Attributes:
        side: (N,) long, 0 left, 1 right (non-decreasing).
        frame: (N,) long, absolute frame index.
        cam_R, cam_t: (N, 3, 3), (N, 3) ``mid_from_world`` at the slot's frame.
        keypoints: (N, 21, 2) pixels. kp_weight: (N, 21). box_scale: (N,) pixels.
        range_m: (N,) metres (0 where unused). range_weight: (N,).
        pose_init: (N, 45). pose_weight: (N,).
        pairs: (P, 2) long slot indices (t, t+1). triplets: (Q, 3) long (t−1, t, t+1).
        x0: (N, 51) start values (and the values of fixed slots).
        free: (N,) bool, slots the solver may move.
        betas: (2, 10) per hand. betas_init: (2, 10) the prior's centre.
        cam_params: (8,) MID intrinsics. dt: frame period, seconds.
    """

    side: Tensor
    frame: Tensor
    cam_R: Tensor
    cam_t: Tensor
    keypoints: Tensor
    kp_weight: Tensor
    box_scale: Tensor
    range_m: Tensor
    range_weight: Tensor
    pose_init: Tensor
    pose_weight: Tensor
    pairs: Tensor
    triplets: Tensor
    x0: Tensor
    free: Tensor
    betas: Tensor
    betas_init: Tensor
    cam_params: Tensor
    dt: float

    @property
    def num_slots(self) -> int:
        return int(self.side.shape[0])

    def side_slices(self) -> list[tuple[int, slice]]:
        """(side index, slot slice) for each hand present in the chunk."""
        out = []
        counts = torch.bincount(self.side, minlength=2).tolist()
        start = 0
        for s, c in enumerate(counts):
            if c:
                out.append((s, slice(start, start + c)))
            start += c
        return out


@dataclass
class Residual:
    """One term's residual rows.

    Attributes:
        name: term name (a field of :class:`~megovista_core.mano.optimise.config.TermWeights`).
        values: (R, m) residuals (the term's cost is their sum of squares).
        window: (R, w) long, the slots each row depends on (w = 1, 2 or 3); empty (R, 0) for
            rows that depend on ``betas`` only.
    """

    name: str
    values: Tensor
    window: Tensor


def prepare_layers(layers: dict[str, HandLayer], dtype: torch.dtype) -> list[HandLayer]:
    """Copies of the two layers in the solver's dtype, in :data:`SIDES` order (the caller's
    modules are left untouched)."""
    return [copy.deepcopy(layers[s]).to(dtype) for s in SIDES]


class SequenceObjective:
    """Residuals and cost of one :class:`ChunkProblem`.

    Args:
        problem: the data.
        layers: the two hand layers (:func:`prepare_layers`), left then right.
        config: weights, scales and limits.
    """

    def __init__(self, problem: ChunkProblem, layers: list[HandLayer], config: OptimiseConfig) -> None:
        self.p = problem
        self.layers = layers
        self.cfg = config
        dtype = problem.x0.dtype
        self.dtype = dtype
        self.axes = [joint_axes_torch(s, dtype) for s in SIDES]  # (15, 3, 3) each
        margin = np.radians(config.limits.rom_margin_deg)
        lim = torch.as_tensor(rom_limits_rad(), dtype=dtype)
        self.rom_lo, self.rom_hi = lim[..., 0] - margin, lim[..., 1] + margin
        L = config.limits
        mcp = torch.tensor([k == "mcp" for k in BEND_KIND])
        deg = lambda a, b: torch.where(mcp, torch.tensor(np.radians(a), dtype=dtype),
                                       torch.tensor(np.radians(b), dtype=dtype))
        self.flex_lo = deg(L.bend_mcp_flex_deg[0], L.bend_flex_deg[0])
        self.flex_hi = deg(L.bend_mcp_flex_deg[1], L.bend_flex_deg[1])
        self.lat_lo = deg(L.bend_mcp_lateral_deg[0], L.bend_lateral_deg[0])
        self.lat_hi = deg(L.bend_mcp_lateral_deg[1], L.bend_lateral_deg[1])
        self.slots = torch.arange(problem.num_slots)[:, None]

    def to_dtype(self, dtype: torch.dtype) -> SequenceObjective:
        """This objective with its data and layers in ``dtype`` (made once, then cached), e.g.
        a float32 twin for Jacobians that only precondition."""
        if dtype == self.dtype:
            return self
        twins = self.__dict__.setdefault("_twins", {})
        if dtype not in twins:
            data = {}
            for f in fields(ChunkProblem):
                v = getattr(self.p, f.name)
                data[f.name] = v.to(dtype) if isinstance(v, Tensor) and v.is_floating_point() else v
            twins[dtype] = SequenceObjective(ChunkProblem(**data),
                                             [copy.deepcopy(layer).to(dtype) for layer in self.layers],
                                             self.cfg)
        return twins[dtype]

    # ------------------------------------------------------------------ forward model
    def joints(self, x: Tensor, betas: Tensor) -> Tensor:
        """(N, 21, 3) world joints of every slot."""
        out = []
        for s, sl in self.p.side_slices():
            xs = x[sl]
            out.append(self.layers[s](xs[:, 0:3], xs[:, 3:48], betas[s], xs[:, 48:51]).joints)
        if not out:
            return x.new_zeros((0, 21, 3))
        return torch.cat(out, 0)

    def anatomical(self, pose: Tensor) -> Tensor:
        """(N, 15, 3) anatomical angles of every slot's finger pose (its hand's axes)."""
        out = [pose_to_anatomical_torch(pose[sl], self.axes[s]) for s, sl in self.p.side_slices()]
        if not out:
            return pose.new_zeros((0, 15, 3))
        return torch.cat(out, 0)

    # ------------------------------------------------------------------ residuals
    def _slot_terms(self, J: Tensor, pose: Tensor, anat: Tensor) -> list[Residual]:
        """The terms whose rows depend on one slot only (observations, priors, barriers).

        Args:
            J: (N, 21, 3) world joints. pose: (N, 45) finger pose. anat: (N, 15, 3) its
                anatomical angles.
        """
        p, w, sc = self.p, self.cfg.weights, self.cfg.scales
        out: list[Residual] = []
        slot = self.slots

        def add(name: str, r: Tensor) -> None:
            weight = getattr(w, name)
            if weight > 0 and r.shape[0] > 0:
                out.append(Residual(name, (r * weight ** 0.5).reshape(r.shape[0], -1), slot))

        add("reproj", terms.reprojection_residuals(J, p.cam_R, p.cam_t, p.cam_params, p.keypoints,
                                                   p.kp_weight, p.box_scale, sc.reproj,
                                                   sc.reproj_huber))
        add("sdepth", terms.depth_residuals(J[:, 0], p.cam_R, p.cam_t, p.range_m, p.range_weight,
                                            sc.sdepth_m, sc.sdepth_huber))
        add("pose", terms.pose_residuals(pose, p.pose_init, p.pose_weight, sc.pose_rad))
        add("rom", terms.rom_residuals(anat, self.rom_lo, self.rom_hi, sc.barrier_rad))
        if w.bend > 0:
            bends = [terms.bend_residuals(J[sl], SIDES[s], self.flex_lo, self.flex_hi, self.lat_lo,
                                          self.lat_hi, sc.barrier_rad)
                     for s, sl in p.side_slices()]
            if bends:
                add("bend", torch.cat(bends, 0))
        return out

    def slot_residuals(self, x: Tensor, betas: Tensor | None = None) -> Tensor:
        """(N, m) the rows of every per-slot term (reprojection, depth, pose, ROM, bend) side by
        side: row n depends on slot n's variables (and its hand's ``betas``) only, so one
        forward-mode pass per variable gives all the slots' Jacobian blocks at once.

        Args:
            x: (N, 51) slot variables. betas: (2, 10) (default: the problem's).
        """
        betas = self.p.betas if betas is None else betas
        pose = x[:, 3:48]
        rows = self._slot_terms(self.joints(x, betas), pose, self.anatomical(pose))
        if not rows:
            return x.new_zeros((x.shape[0], 0))
        return torch.cat([r.values for r in rows], 1)

    def residuals(self, x: Tensor, betas: Tensor | None = None,
                  with_shape: bool = True) -> list[Residual]:
        """Every term's residuals at ``x`` (N, 51) and ``betas`` (2, 10).

        Args:
            x: slot variables.
            betas: per-hand shape (default: the problem's).
            with_shape: include the shape prior (a function of ``betas`` only).

        Returns:
            The terms with a non-zero weight, each scaled by ``sqrt(weight)``.
        """
        p, w, sc, L = self.p, self.cfg.weights, self.cfg.scales, self.cfg.limits
        betas = p.betas if betas is None else betas
        dt = p.dt
        orient, pose = x[:, 0:3], x[:, 3:48]
        J = self.joints(x, betas)
        wrist = J[:, 0]
        anat = self.anatomical(pose)
        out = self._slot_terms(J, pose, anat)

        def add(name: str, r: Tensor, window: Tensor) -> None:
            weight = getattr(w, name)
            if weight > 0 and r.shape[0] > 0:
                out.append(Residual(name, (r * weight ** 0.5).reshape(r.shape[0], -1), window))

        if p.pairs.shape[0] or p.triplets.shape[0]:
            Rot = axis_angle_to_matrix(orient)
        if p.triplets.shape[0]:
            a, b, c = p.triplets[:, 0], p.triplets[:, 1], p.triplets[:, 2]
            add("smooth", terms.smooth_residuals(wrist[a], wrist[b], wrist[c], Rot[a], Rot[b], Rot[c],
                                                 dt, sc.smooth_acc_m_s2, sc.smooth_angacc_rad_s2),
                p.triplets)
        if p.pairs.shape[0]:
            a, b = p.pairs[:, 0], p.pairs[:, 1]
            add("wrootvel", terms.root_velocity_residuals(wrist[a], wrist[b], dt, sc.wrootvel_m_s,
                                                          sc.wrootvel_huber), p.pairs)
            add("wrootang", terms.root_angular_residuals(Rot[a], Rot[b], dt, sc.wrootang_rad_s,
                                                         sc.wrootang_huber), p.pairs)
            add("fingervel", terms.finger_velocity_residuals(pose[a], pose[b], dt,
                                                             sc.fingervel_rad_s), p.pairs)
            add("omega", terms.omega_residuals(anat[a], anat[b], Rot[a], Rot[b], dt,
                                               L.finger_omega_max_rad_s, L.root_omega_max_rad_s,
                                               sc.barrier_rad_s), p.pairs)
        if with_shape:
            present = torch.bincount(p.side, minlength=2) > 0
            r = terms.shape_residuals(betas, p.betas_init, sc.shape)[present]
            add("shape", r, torch.zeros((r.shape[0], 0), dtype=torch.long))
        return out

    def cost(self, x: Tensor, betas: Tensor | None = None) -> Tensor:
        """The objective: Σ of every term's squared residuals (a scalar)."""
        return sum((terms.cost(r.values) for r in self.residuals(x, betas)),
                   x.new_zeros(()))

    def term_costs(self, x: Tensor, betas: Tensor | None = None) -> dict[str, float]:
        """Each term's cost at ``x`` (floats, for the convergence record)."""
        with torch.no_grad():
            return {r.name: float(terms.cost(r.values)) for r in self.residuals(x, betas)}

    def slot_data_residuals(self, x: Tensor, betas: Tensor | None = None) -> Tensor:
        """(N,) per-slot RMS of the observation residuals (reprojection and depth, in σ units,
        robustified); NaN where the slot has no observation."""
        with torch.no_grad():
            ss = torch.zeros(self.p.num_slots, dtype=self.dtype)
            n = torch.zeros(self.p.num_slots, dtype=self.dtype)
            for r in self.residuals(x, betas, with_shape=False):
                if r.name not in DATA_TERMS:
                    continue
                weight = getattr(self.cfg.weights, r.name)
                v = r.values / weight ** 0.5
                ss += (v * v).sum(1)
                if r.name == "reproj":
                    n += 2 * (self.p.kp_weight > 0).sum(1)
                else:
                    n += (self.p.range_weight > 0).to(self.dtype)
            return torch.where(n > 0, torch.sqrt(ss / n.clamp_min(1)), torch.full_like(ss, float("nan")))
