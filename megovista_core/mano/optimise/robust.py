"""Robust per-observation weights of the reprojection terms, re-estimated between solves (IRLS).

After a solve every used keypoint has a residual ``e = |project(joint) − keypoint|`` in units of
its expected error ``σ = reproj · box_scale / sqrt(confidence)`` (a low-confidence keypoint is
expected to be further off). Its robust weight is Geman–McClure's

    w(e) = 1 / (1 + (e / c)²)²

(``c`` in the same σ units), which redescends: a keypoint far from what the rest of the
sequence says gets almost no weight, unlike the solve's own Huber scaling, whose pull never
vanishes. A frame whose keypoints *all* lose their weight is not a bad keypoint but a bad
observation: its confidence-weighted mean weight *collapses* below ``collapse_weight``.
:func:`collapsed_segments` groups such frames into segments (runs, joined over short gaps, kept
from ``min_frames`` up), which the sequence optimiser drops and re-solves from its good
neighbours (:mod:`~megovista_core.mano.optimise.sequence`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from megovista_core.params import Params, bad

Array = NDArray[np.float64]
BoolArray = NDArray[np.bool_]


@dataclass(frozen=True, kw_only=True)
class RobustConfig(Params):
    """IRLS on the reprojection terms, and the segment step.

    Attributes:
        enabled: re-estimate the weights after the solve and re-solve what they change.
        rounds: IRLS rounds (each: weights from the current solution, then a re-solve of the
            windows around the frames whose weights changed).
        gm_scale: Geman–McClure scale ``c``, in units of a keypoint's expected error.
        min_weight: keypoint weights above this are left at 1 (only clear outliers change the
            problem, so a clean sequence is not re-solved for nothing).
        collapse_weight: a frame whose confidence-weighted mean keypoint weight falls below
            this has collapsed: the whole observation is inconsistent with the sequence.
        min_frames: shortest run of collapsed frames taken as a segment.
        join_gap_frames: collapsed runs at most this many frames apart are one segment.
        margin_frames: frames on each side of a segment (or of a changed keypoint weight)
            that are re-solved with it; the two outermost of them are held fixed as anchors.
    """

    enabled: bool = True
    rounds: int = 1
    gm_scale: float = 4.0
    min_weight: float = 0.1
    collapse_weight: float = 0.25
    min_frames: int = 2
    join_gap_frames: int = 2
    margin_frames: int = 8

    def validate(self) -> None:
        for name in ("gm_scale", "collapse_weight"):
            if not getattr(self, name) > 0:
                raise bad(name, "must be > 0")
        if not 0 < self.min_weight <= 1:
            raise bad("min_weight", "must be in (0, 1]")
        for name in ("rounds", "min_frames", "join_gap_frames"):
            if getattr(self, name) < 0:
                raise bad(name, "must be >= 0")
        if self.margin_frames < 3:
            raise bad("margin_frames", "must be >= 3 (two anchors and a free frame)")


def geman_mcclure_weights(e: Array, scale: float) -> Array:
    """Geman–McClure IRLS weights ``1 / (1 + (e/c)²)²`` of normalised residuals ``e``."""
    u = (np.asarray(e, dtype=np.float64) / scale) ** 2
    return 1.0 / (1.0 + u) ** 2


def keypoint_weights(uv: Array, keypoints: Array, kp_weight: Array, box_scale: Array, sigma: float,
                     cfg: RobustConfig) -> Array:
    """(N, 21) robust weight of every keypoint (1 where unused or not clearly an outlier).

    Args:
        uv: (N, 21, 2) the solution's projected joints, pixels.
        keypoints: (N, 21, 2) the observed keypoints. kp_weight: (N, 21) their selection weight
            (the keypoint's confidence; 0 unused). box_scale: (N,) ``sqrt(box area)``, pixels.
        sigma: expected error as a fraction of ``box_scale`` (``TermScales.reproj``).
        cfg: settings.
    """
    used = kp_weight > 0
    err = np.linalg.norm(uv - keypoints, axis=-1)
    expected = sigma * np.maximum(box_scale, 1.0)[:, None] / np.sqrt(np.where(used, kp_weight, 1.0))
    w = geman_mcclure_weights(err / expected, cfg.gm_scale)
    w = np.where(~np.isfinite(w), 0.0, w)
    return np.where(used & (w < cfg.min_weight), w, 1.0)


def frame_weights(weights: Array, kp_weight: Array) -> Array:
    """(N,) confidence-weighted mean robust weight of each frame's used keypoints (1 where none)."""
    tot = kp_weight.sum(1)
    return np.where(tot > 0, (weights * kp_weight).sum(1) / np.maximum(tot, 1e-12), 1.0)


def runs(mask: BoolArray) -> list[tuple[int, int]]:
    """Inclusive ``(first, last)`` frames of the runs of True."""
    m = np.asarray(mask, bool)
    d = np.diff(np.concatenate([[0], m.astype(np.int8), [0]]))
    return list(zip(np.nonzero(d == 1)[0].tolist(), (np.nonzero(d == -1)[0] - 1).tolist()))


def collapsed_segments(collapsed: BoolArray, cfg: RobustConfig) -> list[tuple[int, int]]:
    """Runs of collapsed frames joined over gaps of at most ``join_gap_frames``, kept when they
    span at least ``min_frames``; inclusive ``(first, last)``."""
    out: list[list[int]] = []
    for a, b in runs(collapsed):
        if out and a - out[-1][1] - 1 <= cfg.join_gap_frames:
            out[-1][1] = b
        else:
            out.append([a, b])
    return [(a, b) for a, b in out if b - a + 1 >= cfg.min_frames]


__all__ = ["RobustConfig", "collapsed_segments", "frame_weights", "geman_mcclure_weights",
           "keypoint_weights", "runs"]
