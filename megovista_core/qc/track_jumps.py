"""Observations judged against their own track: out-and-back jumps and stuck runs.

A detector that jumps to another hand (a bystander's, the wearer's other hand) or shifts the
whole skeleton does so for a *segment*: the observed keypoints jump away in one step and come
back a fraction of a second later, while the optimiser's labels follow them smoothly (no
residual spike, no out-and-back of the labels). A stuck detector repeats its keypoints
exactly. Both are visible on the observed MID keypoints alone:

* :func:`jump_segments` — a step of the hand's median keypoint position larger than
  ``jump_factor`` × the track's median step and ``jump_min_hand_fraction`` of the hand's image
  extent, followed within ``jump_max_segment_s`` by a return (the displacement over at most
  three observed steps pointing back by at least half the jump, and less than twice its
  size): the frames in between are one segment;
* :func:`stuck_runs` — runs of consecutive observations whose finger keypoints (relative to the
  wrist) move less than a threshold, lasting at least ``min_s``.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from megovista_core.eval.audit import finger_speed

BoolArray = NDArray[np.bool_]


def _frame_period_ns(timestamps_ns: NDArray[np.int64]) -> float:
    d = np.diff(np.asarray(timestamps_ns, dtype=np.int64))
    return float(np.median(d)) if len(d) else 1e9 / 60.0


def _runs(mask: BoolArray) -> list[tuple[int, int]]:
    m = np.asarray(mask, bool)
    d = np.diff(np.concatenate([[0], m.astype(np.int8), [0]]))
    return list(zip(np.nonzero(d == 1)[0].tolist(), (np.nonzero(d == -1)[0] - 1).tolist()))


def jump_segments(keypoints: NDArray, timestamps_ns: NDArray[np.int64], *, jump_factor: float,
                  jump_min_hand_fraction: float, max_segment_s: float, max_gap_frames: int = 2
                  ) -> tuple[BoolArray, NDArray[np.float64]]:
    """Segments where the observations jumped away and back.

    Args:
        keypoints: (T, 21, 2) observed MID keypoints, pixels; NaN where the hand was not
            observed.
        timestamps_ns: (T,) frame times.
        jump_factor: a jump is larger than this multiple of the median step.
        jump_min_hand_fraction: ... and than this fraction of the hand's extent in the image.
        max_segment_s: the return must come within this long.
        max_gap_frames: steps over at most this many unobserved frames count as steps.

    Returns:
        (flags (T,) — frames of a segment, from the jump to the frame before the return;
        values (T,) — the jump's size in pixels on those frames, NaN elsewhere).
    """
    kp = np.asarray(keypoints, dtype=np.float64)
    T = len(kp)
    flags = np.zeros(T, bool)
    values = np.full(T, np.nan)
    seen = np.isfinite(kp).all(axis=(1, 2))
    idx = np.nonzero(seen)[0]
    if len(idx) < 3:
        return flags, values
    centre = np.full((T, 2), np.nan)
    centre[idx] = np.median(kp[idx], axis=1)
    extent = np.full(T, np.nan)
    extent[idx] = np.ptp(kp[idx], axis=1).max(axis=1)
    prev = np.full(T, -1)  # the previous observed frame, where the step is one
    disp = np.full((T, 2), np.nan)
    for a, b in zip(idx[:-1], idx[1:]):
        if b - a <= max_gap_frames + 1:
            prev[b] = a
            disp[b] = centre[b] - centre[a]
    size = np.linalg.norm(disp, axis=1)
    ok = np.isfinite(size)
    if not ok.any():
        return flags, values
    med = float(np.median(size[ok]))
    thr = np.maximum(jump_factor * med, jump_min_hand_fraction * np.nan_to_num(extent[np.maximum(prev, 0)]))
    jumps = np.nonzero(ok & (size > thr))[0]
    horizon = int(round(max_segment_s * 1e9 / _frame_period_ns(timestamps_ns)))
    i = 0
    while i < len(jumps):
        a = int(jumps[i])
        D = disp[a]
        back = -D / np.linalg.norm(D)
        end = None
        for b in range(a + 1, min(T, a + horizon + 1)):
            if prev[b] < 0:
                continue
            c, k = b, 0
            while k < 3 and prev[c] >= a:
                c = int(prev[c])
                k += 1
                ret = centre[b] - centre[c]
                if (float(np.dot(ret, back)) > 0.5 * float(np.linalg.norm(D))
                        and float(np.linalg.norm(ret)) < 2.0 * float(np.linalg.norm(D))):
                    end = b
                    break
            if end is not None:
                break
        if end is None:
            i += 1
            continue
        flags[a:end] = True
        values[a:end] = float(np.linalg.norm(D))
        while i < len(jumps) and jumps[i] <= end:
            i += 1
    return flags, values


def stuck_runs(keypoints: NDArray, timestamps_ns: NDArray[np.int64], *, px_per_frame: float,
               min_s: float) -> tuple[BoolArray, NDArray[np.float64]]:
    """Runs of repeated observations (a stuck detector).

    Args:
        keypoints: (T, 21, 2) observed MID keypoints, pixels; NaN where not observed.
        timestamps_ns: (T,) frame times.
        px_per_frame: finger keypoints (relative to the wrist) moving less than this are still.
        min_s: shortest run flagged.

    Returns:
        (flags (T,) — frames of runs of at least ``min_s`` of still consecutive observations,
        the run's first frame included; values (T,) — the finger speed on those frames, px/frame).
    """
    kp = np.asarray(keypoints, dtype=np.float64)
    T = len(kp)
    seen = np.isfinite(kp).all(axis=(1, 2))
    speed, ok = finger_speed(np.nan_to_num(kp), seen)
    still = ok & (speed < px_per_frame)
    flags = np.zeros(T, bool)
    values = np.full(T, np.nan)
    need = int(np.ceil(min_s * 1e9 / _frame_period_ns(timestamps_ns)))
    for a, b in _runs(still):
        if b - a + 2 >= need:  # the run of still steps a..b spans frames a-1..b
            lo = max(0, a - 1)
            flags[lo:b + 1] = True
            values[lo:b + 1] = speed[a:b + 1].max()
    return flags, values
