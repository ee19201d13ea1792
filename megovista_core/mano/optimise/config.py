"""The one typed configuration of the full-sequence hand optimiser (paper, Hand Reconstruction C).

Every residual of the objective is divided by a *scale* (its expected size, in natural units:
box-normalised pixels, metres, radians, seconds) and multiplied by the square root of a
dimensionless *weight*, so a term's cost reads as a weighted χ². Rates are per second, not per
frame, so the same configuration serves 30 and 60 fps recordings. The anatomical barriers are
``relu²`` of the excess beyond a limit, divided by a (small) softness scale.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from megovista_core.mano.optimise.consistency import ConsistencyConfig
from megovista_core.mano.optimise.robust import RobustConfig
from megovista_core.params import Params, bad


@dataclass(frozen=True, kw_only=True)
class TermWeights(Params):
    """Dimensionless multipliers of the terms (0 switches a term off).

    Attributes:
        reproj: L_reproj, 2D keypoints through the KB model, normalised by box size.
        sdepth: L_sdepth, wrist range from the depth stage.
        pose: L_pose, finger pose anchored to the per-frame initialisation.
        smooth: L_smooth, second-order smoothness of the root (wrist position and orientation).
        wrootvel: L_wrootvel, Huber on the wrist's linear velocity.
        wrootang: L_wrootang, Huber on the root's angular velocity.
        fingervel: L_fingervel, finger articulation velocity.
        rom: L_rom, per-joint range of motion (parameter space, anatomical angles).
        bend: L_bend, bending limits in output space (angles between output bones).
        omega: L_omega, angular-velocity bounds (fingers and root).
        shape: prior tying ``betas`` to the initialisation's.
    """

    reproj: float = 1.0
    sdepth: float = 1.0
    pose: float = 1.0
    smooth: float = 1.0
    wrootvel: float = 1.0
    wrootang: float = 1.0
    fingervel: float = 1.5
    rom: float = 1.0
    bend: float = 1.0
    omega: float = 1.0
    shape: float = 1.0


@dataclass(frozen=True, kw_only=True)
class TermScales(Params):
    """Expected residual sizes (the σ each residual is divided by) and Huber thresholds.

    Attributes:
        reproj: keypoint error as a fraction of ``sqrt(box area)`` (the stand-in detector's
            σ is 1.5 % of the box diagonal, about 2.1 % of the side of a square box).
        reproj_huber: Huber threshold of a keypoint's normalised error, in units of ``reproj``.
        sdepth_m: wrist range error, metres.
        sdepth_huber: Huber threshold, in units of ``sdepth_m``.
        pose_rad: finger pose deviation from the initialisation, radians (per component).
        smooth_acc_m_s2: wrist acceleration, m/s² (second difference / dt²).
        smooth_angacc_rad_s2: root angular acceleration, rad/s².
        wrootvel_m_s: wrist speed, m/s, and ``wrootvel_huber`` its Huber threshold in those units.
        wrootang_rad_s: root angular speed, rad/s, and ``wrootang_huber`` likewise.
        fingervel_rad_s: finger articulation speed, rad/s (per pose component).
        barrier_rad: softness of the angle barriers (ROM, bend), radians.
        barrier_rad_s: softness of the angular-velocity barrier, rad/s.
        shape: deviation of each beta from the initialisation's.
    """

    reproj: float = 0.02
    reproj_huber: float = 3.0
    sdepth_m: float = 0.006
    sdepth_huber: float = 2.5
    pose_rad: float = 0.25
    smooth_acc_m_s2: float = 1.5
    smooth_angacc_rad_s2: float = 10.0
    wrootvel_m_s: float = 1.0
    wrootvel_huber: float = 1.0
    wrootang_rad_s: float = 6.0
    wrootang_huber: float = 1.0
    fingervel_rad_s: float = 1.5
    barrier_rad: float = 0.02
    barrier_rad_s: float = 0.5
    shape: float = 1.0


@dataclass(frozen=True, kw_only=True)
class AnatomyLimits(Params):
    """Anatomical limits beyond :func:`megovista_core.mano.anatomy.rom_limits_rad`.

    Attributes:
        rom_margin_deg: slack added on both sides of every parameter-space range of motion
            (the linear angle decomposition is first-order for multi-axis rotations).
        bend_flex_deg: (min, max) flexion of the finger hinge joints (PIP, DIP) and of the
            thumb's IP joint, measured between output bones (negative = hyperextension).
        bend_mcp_flex_deg: (min, max) flexion of the four fingers' MCP joints in output space.
        bend_lateral_deg: largest sideways deviation of a hinge joint's distal bone out of its
            flexion plane, output space.
        bend_mcp_lateral_deg: same for the MCP joints (they abduct).
        finger_omega_max_rad_s: largest finger joint angular speed (physiological bound).
        root_omega_max_rad_s: largest wrist/forearm angular speed.
    """

    rom_margin_deg: float = 3.0
    bend_flex_deg: tuple[float, float] = (-15.0, 115.0)
    bend_mcp_flex_deg: tuple[float, float] = (-30.0, 100.0)
    bend_lateral_deg: tuple[float, float] = (-25.0, 25.0)
    bend_mcp_lateral_deg: tuple[float, float] = (-35.0, 35.0)
    finger_omega_max_rad_s: float = 25.0
    root_omega_max_rad_s: float = 20.0


@dataclass(frozen=True, kw_only=True)
class SelectionConfig(Params):
    """Observation selection (paper: confidence, depth validity and dispersion, joint spread,
    bone-ratio consistency, left–right agreement).

    Attributes:
        min_score: smallest detection score of a usable observation.
        min_keypoint_conf: keypoints below this confidence leave L_reproj.
        min_keypoints: fewest usable keypoints of a usable 2D observation.
        outlier_box_fraction: a keypoint further than this fraction of the box diagonal from
            the initialisation's projection (after a robust 2D similarity fit) is an outlier.
        min_depth_conf: smallest depth confidence of a usable wrist range.
        min_valid_fraction: smallest fraction of valid depth pixels in the wrist's patch.
        max_depth_spread_m: largest dispersion of the depth samples around the wrist.
        depth_range_m: (min, max) plausible wrist range.
        depth_window: frames of the window a range is predicted from (a robust local
            quadratic through its neighbours, not itself).
        depth_max_dev_m: largest deviation from that prediction, plus ``depth_mad_factor``
            times the neighbours' robust residual scale.
        depth_mad_factor: see ``depth_max_dev_m``.
        depth_init_tolerance: largest relative disagreement between the measured range and
            the initialisation's (a per-frame regressor's depth is off by centimetres, not by
            tens of per cent).
        depth_size_tolerance: largest disagreement (|log|) between a measured range and the
            one the palm keypoints imply at the hand's size, as a running median over
            ``depth_size_window`` measured frames on each side (the hand's size is the median
            ratio over the track). A range measured on another surface — the other hand in
            front of the wrist in a side camera, say — can be confident and steady, so the
            other depth tests pass it; against the hand's image size it is tens of per cent
            off, while the palm's own noise (≈ 4 % a frame) averages out in the window.
        depth_size_window: see ``depth_size_tolerance`` (0: no size test).
        occluded_size_tolerance: a range measured where another hand covers the wrist
            (``HandObservations.wrist_range_occluded``) is used only where it is within this
            (|log|) of the range the hand's image size implies, frame by frame; without a
            size (no palm range), not at all. On the simulator's 40 s ep102 the left hand
            crossing in front of the right one gave the right wrist ranges 12 % short for a
            quarter of a second, which pass the running median of ``depth_size_tolerance``.
        depth_size_min_frames: the size test needs this many frames with both ranges.
        size_range_weight: where no range is accepted, the range the hand's image size implies
            (the palm's PnP range at the hand's size, smoothed like the size test) enters
            L_sdepth with this weight (a measured range weighs its confidence, 0.3–1); 0: none,
            the default. Measured: on 800² episodes (seed 102, 12 s and 40 s) 0.5 took the worst
            wrist without a range from 23 to 16 mm and from 58 to 28 mm (PA-MPJPE-p within
            0.2 %), but on the 4 s 256² episode of the masking test it moved the left wrist's
            median error from 7.5 to 16 mm and its worst from 20 to 41 mm: the size learnt from
            few measured frames of a small hand is a few per cent off, and the term follows it.
        spread_range: (min, max) RMS distance of the keypoints from their centroid over the
            box diagonal.
        bone_ratio_log_tol: largest median |log| of the ratio between 2D bone lengths and the
            initialisation's projected bones, after removing their common scale; and largest
            median over fingers of |log| of (finger / metacarpal length), 2D over the init's.
        lr_min_wrist_box_fraction: two hands whose 2D wrists are closer than this fraction of
            the mean box diagonal disagree (the same hand claimed twice).
        lr_max_iou: boxes overlapping more than this disagree as well.
        lr_min_wrist_3d_m: initialisations whose wrists are closer than this disagree.
        max_gap_frames: missing frames inside a track are filled by the optimiser up to this
            gap; longer gaps split the track (the hand is absent there).
        min_track_frames: shorter tracks are dropped (too little evidence to publish).
    """

    min_score: float = 0.4
    min_keypoint_conf: float = 0.2
    min_keypoints: int = 8
    outlier_box_fraction: float = 0.2
    min_depth_conf: float = 0.3
    min_valid_fraction: float = 0.3
    max_depth_spread_m: float = 0.03
    depth_range_m: tuple[float, float] = (0.08, 1.5)
    depth_window: int = 9
    depth_max_dev_m: float = 0.02
    depth_mad_factor: float = 4.0
    depth_init_tolerance: float = 0.35
    depth_size_tolerance: float = 0.18
    depth_size_window: int = 5
    depth_size_min_frames: int = 15
    size_range_weight: float = 0.0
    occluded_size_tolerance: float = 0.06
    spread_range: tuple[float, float] = (0.08, 0.6)
    bone_ratio_log_tol: float = 0.35
    lr_min_wrist_box_fraction: float = 0.2
    lr_max_iou: float = 0.6
    lr_min_wrist_3d_m: float = 0.03
    max_gap_frames: int = 8
    min_track_frames: int = 3

    def validate(self) -> None:
        if not self.depth_size_tolerance > 0:
            raise bad("depth_size_tolerance", "must be > 0")
        if not self.occluded_size_tolerance > 0:
            raise bad("occluded_size_tolerance", "must be > 0")
        if self.size_range_weight < 0:
            raise bad("size_range_weight", "must be >= 0 (0: none)")
        if self.depth_size_window < 0 or self.depth_size_min_frames < 1:
            raise bad("depth_size_window", "must be >= 0 (0: no size test), with depth_size_min_frames >= 1")


@dataclass(frozen=True, kw_only=True)
class SolverConfig(Params):
    """The solver (batched torch), chunked with overlap so memory stays bounded.

    Attributes:
        method: ``"lbfgs"`` (torch L-BFGS, strong Wolfe) or ``"gn"`` (Levenberg–Marquardt on
            the block-banded normal equations, Jacobian by forward-mode colouring).
        chunk_frames: frames per chunk.
        overlap_frames: frames shared by consecutive chunks; the later chunk holds the first
            ``anchor_frames`` of them fixed at the earlier chunk's solution and takes over at the
            middle of the overlap.
        anchor_frames: see ``overlap_frames`` (≥ 2 so second differences cross the seam).
        max_iterations: bound on solver iterations per chunk (L-BFGS iterations or LM steps);
            a preconditioned chunk stops on a tolerance after 20–50 (real pipeline inputs).
        max_evaluations: bound on objective evaluations per chunk (L-BFGS).
        tolerance_change: stop when an iteration changes the cost by less than this fraction
            of its value at the chunk's start (L-BFGS: or its largest step, in preconditioned
            units, is below it; LM: the relative decrease of an accepted step).
        tolerance_grad: stop when the largest gradient component is below this (L-BFGS: of
            the normalised cost in preconditioned variables, where ``½ g²`` is what a single
            direction could still gain).
        history_size: L-BFGS memory.
        precondition: L-BFGS in preconditioned variables (otherwise merely scaled).
        preconditioner: ``"gauss_newton"`` (the exact per-slot Gauss–Newton blocks and the
            temporal stencils, :mod:`~megovista_core.mano.optimise.gn_preconditioner`) or
            ``"kinds"`` (per variable kind, data curvature from typical lever arms,
            :mod:`~megovista_core.mano.optimise.preconditioner`).
        jacobian_dtype: dtype of the Gauss–Newton preconditioner's Jacobian (``float32``:
            twice as fast, and a preconditioner needs no more digits; the solve itself is in
            ``dtype``).
        lm_lambda: initial Levenberg–Marquardt damping (relative to the diagonal).
        warm_smooth_s: Gaussian σ (seconds) of the temporal smoothing of the warm start along
            each track (0: the raw per-frame initialisation).
        shape_pass: estimate ``betas`` first on a subsample of frames (then hold them fixed).
        shape_pass_frames: most frames of that pass.
        shape_pass_iterations: bound on the L-BFGS iterations of that pass.
        shape_pass_round: that pass runs in rounds of at most this many iterations, each
            re-linearised (its preconditioner rebuilt) where the previous one stopped: the
            shape moves far from the start and the per-frame problems are stiff (no motion
            priors, barrier walls).
        shape_tolerance_m: the pass has converged when a round moves no joint of either
            hand's rest pose by more than this (metres), or on the solver's tolerances.
        shape_pass_window: 1 (default): that pass takes isolated frames and only the per-frame
            terms, so the shape is not biased by the motion priors (an exact observation gives
            the exact shape). Larger: runs of this many consecutive frames with the temporal
            terms inside each run; that converges in fewer iterations but lets the smoothness
            priors pull on the shape.
        dtype: ``"float64"`` or ``"float32"``.
        threads: torch (intra-op) and BLAS threads while solving (0: leave them as they are).
            The solve is thousands of small tensor operations per evaluation: on a shared
            2-core machine one thread is several times faster than two.
    """

    method: str = "lbfgs"
    chunk_frames: int = 600
    overlap_frames: int = 40
    anchor_frames: int = 3
    max_iterations: int = 200
    max_evaluations: int = 300
    tolerance_change: float = 1e-8
    tolerance_grad: float = 1e-7
    history_size: int = 20
    precondition: bool = True
    preconditioner: str = "gauss_newton"
    jacobian_dtype: str = "float32"
    lm_lambda: float = 1e-3
    warm_smooth_s: float = 0.05
    shape_pass: bool = True
    shape_pass_frames: int = 240
    shape_pass_iterations: int = 200
    shape_pass_round: int = 25
    shape_tolerance_m: float = 1e-4
    shape_pass_window: int = 1
    dtype: str = "float64"
    threads: int = 1


@dataclass(frozen=True, kw_only=True)
class OptimiseConfig(Params):
    """Everything the sequence optimiser is told (built once, passed down).

    Attributes:
        weights: term weights. scales: residual scales. limits: anatomical limits.
        selection: observation selection. solver: the solver.
        consistency: the segment step before the solve (observations against their track).
        robust: IRLS on the reprojection terms after the solve, and the re-solve of what it
            changes.
    """

    weights: TermWeights = field(default_factory=TermWeights)
    scales: TermScales = field(default_factory=TermScales)
    limits: AnatomyLimits = field(default_factory=AnatomyLimits)
    selection: SelectionConfig = field(default_factory=SelectionConfig)
    solver: SolverConfig = field(default_factory=SolverConfig)
    consistency: ConsistencyConfig = field(default_factory=ConsistencyConfig)
    robust: RobustConfig = field(default_factory=RobustConfig)

    def validate(self) -> None:
        """Raise ``InputError`` naming the field on a nonsensical setting."""
        from megovista_core.errors import InputError

        for name, v in vars(self.weights).items():
            if not v >= 0:
                raise InputError(f"weight {name} must be >= 0, got {v}", field=f"weights.{name}",
                                 rule="weights are non-negative")
        for name, v in vars(self.scales).items():
            if not v > 0:
                raise InputError(f"scale {name} must be > 0, got {v}", field=f"scales.{name}",
                                 rule="scales are positive")
        s = self.solver
        if s.method not in ("lbfgs", "gn"):
            raise InputError(f"unknown solver {s.method!r}", field="solver.method",
                             rule="lbfgs or gn")
        if s.chunk_frames < 8 or not 0 <= s.overlap_frames < s.chunk_frames // 2:
            raise InputError("chunks need >= 8 frames and an overlap below half a chunk",
                             field="solver.chunk_frames", rule="8 <= chunk, 0 <= overlap < chunk/2")
        if s.overlap_frames and not 2 <= s.anchor_frames <= s.overlap_frames // 2:
            raise InputError("anchor frames must be >= 2 and at most half the overlap",
                             field="solver.anchor_frames", rule="2 <= anchor <= overlap/2")
        if s.max_iterations < 1:
            raise InputError("max_iterations must be >= 1", field="solver.max_iterations",
                             rule="bounded, positive")
        if s.preconditioner not in ("gauss_newton", "kinds"):
            raise InputError(f"unknown preconditioner {s.preconditioner!r}",
                             field="solver.preconditioner", rule="gauss_newton or kinds")
        if s.jacobian_dtype not in ("float64", "float32"):
            raise InputError("jacobian_dtype must be float64 or float32",
                             field="solver.jacobian_dtype", rule="float64 or float32")
        if s.dtype not in ("float64", "float32"):
            raise InputError("dtype must be float64 or float32", field="solver.dtype",
                             rule="float64 or float32")
