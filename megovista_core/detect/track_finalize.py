"""Tracks after association: jump repair, handedness split, owner, gap filling, one hand per side.

Works on the track ids of :func:`megovista_core.detect.tracker.associate`:

* :func:`repair_spikes` undoes short jumps of a track onto a neighbouring hand;
* :func:`split_by_handedness` splits a track where its handedness changes for good (two
  hands that met and were swapped); the final handedness of each track is the
  score-weighted vote of its detections, so the detector's isolated flips are outvoted;
* :func:`finalize` decides the owner per track (the asymmetric Viterbi of
  :func:`megovista_core.detect.ownership.decide_track_owner`; a track of fewer than
  ``min_wearer_frames`` detections is never the wearer's), fills short gaps between two
  detections of one owner by interpolation (``filled``, confidences halved), and per frame
  lets the weaker of two wearer hands claiming one side give way (to the free side when its
  handedness vote was weak, else to ``other``).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from itertools import combinations
from typing import Sequence

import numpy as np
from numpy.typing import NDArray

from megovista_core.detect.detections import FrameDetections, HandDetection
from megovista_core.detect.ownership import OwnershipParams, decide_track_owner, two_state_viterbi
from megovista_core.detect.tracker import DetectionFeatures, TrackerParams

Array = NDArray[np.float64]


@dataclass
class TrackResult:
    """Tracking output.

    Attributes:
        frames: per frame the detections (filled hands added) with ``track``, ``owner`` and
            the final ``handedness`` set.
        track_handedness: track id -> final handedness.
        track_margin: track id -> handedness vote margin in [0, 1].
        n_tracks: number of tracks.
        n_filled: hands added by gap filling.
        n_demoted: wearer hands made ``other`` by the one-per-side rule.
        n_side_swapped: wearer hands moved to the free side by that rule.
        n_spikes_moved: detections moved off a track they had jumped onto for one frame.
        wearer_fragments: side -> tracker tracks joined into the wearer's one track of that
            side (:func:`one_track_per_hand`).
    """

    frames: list[FrameDetections]
    track_handedness: dict[int, str]
    track_margin: dict[int, float]
    n_tracks: int
    n_filled: int
    n_demoted: int
    n_side_swapped: int
    n_spikes_moved: int = 0
    wearer_fragments: dict[str, int] = field(default_factory=lambda: {"left": 0, "right": 0})


def _interpolate(a: HandDetection, b: HandDetection, alpha: float, track: int, owner: str,
                 handedness: str) -> HandDetection:
    kp = (1 - alpha) * a.keypoints + alpha * b.keypoints
    kp[:, 2] *= 0.5
    box = (1 - alpha) * a.bbox + alpha * b.bbox
    return HandDetection(box, 0.5 * ((1 - alpha) * a.score + alpha * b.score), handedness, kp,
                         track=track, owner=owner, filled=True)


def repair_spikes(frames: Sequence[FrameDetections], track_ids: list[list[int]],
                  params: TrackerParams,
                  features: Sequence[DetectionFeatures] | None = None) -> tuple[list[list[int]], int]:
    """Undo short jumps of a track onto another hand.

    Where a track's detection at frame f lies far from the interpolation of its nearest
    detections before and after f (within ``spike_window`` frames) — the track jumped onto
    a neighbouring hand, because two hands touch or the right one was missed and the other
    carried a flipped handedness — the detection moves to the track that lacks frame f and
    whose own interpolation it matches, or becomes its own track. With ``features``, a
    smaller jump also counts when the detection's 3D forearm direction turns away (> 45°) from
    both bracketing detections (which agree): two touching hands point different ways.

    Returns:
        (new track ids per frame, number of detections moved).
    """
    ids = [list(x) for x in track_ids]
    where: dict[int, dict[int, int]] = {}
    for f, row in enumerate(ids):
        for b, t in enumerate(row):
            where.setdefault(t, {})[f] = b
    next_id = max(where, default=-1) + 1
    moved = 0

    def kp(f: int, b: int) -> Array:
        return frames[f].hands[b].keypoints[:, :2]

    def med(a: Array, b: Array) -> float:
        return float(np.median(np.linalg.norm(a - b, axis=1)))

    def around(m: dict[int, int], f: int) -> tuple[int, int] | None:
        """Nearest member frames before and after f, within the window."""
        before = [g for g in range(f - 1, f - params.spike_window - 1, -1) if g in m]
        after = [g for g in range(f + 1, f + params.spike_window + 1) if g in m]
        return (before[0], after[0]) if before and after and after[0] - before[0] <= params.spike_window else None

    def interp(m: dict[int, int], ab: tuple[int, int], f: int) -> Array:
        a, c = ab
        w = (f - a) / (c - a)
        return (1 - w) * kp(a, m[a]) + w * kp(c, m[c])

    def excess(m: dict[int, int], f: int) -> float:
        """How far the detection at f lies beyond the allowance, in box diagonals (≤ 0: fine)."""
        ab = around(m, f)
        if ab is None:
            return 0.0
        # The track's own size (the odd detection may be another, nearer hand).
        scale = max(0.5 * (frames[ab[0]].hands[m[ab[0]]].diagonal + frames[ab[1]].hands[m[ab[1]]].diagonal), 8.0)
        # The allowance grows with the track's own motion across the bracket.
        motion = med(kp(ab[0], m[ab[0]]), kp(ab[1], m[ab[1]])) / scale
        dev = med(kp(f, m[f]), interp(m, ab, f)) / scale
        out = dev - params.spike_fraction - 0.25 * motion
        if out <= 0.0 and features is not None and dev > params.spike_turn_fraction:
            fa = [np.asarray(features[g].forearm[m[g]], float) for g in (ab[0], f, ab[1])]
            if all(np.all(np.isfinite(v)) for v in fa):
                ang = lambda a, b: float(np.degrees(np.arccos(np.clip(a @ b, -1.0, 1.0))))  # noqa: E731
                if ang(fa[0], fa[2]) < 30.0 and min(ang(fa[1], fa[0]), ang(fa[1], fa[2])) > 45.0:
                    out = dev
        return out

    for t in sorted(where):
        m = where[t]
        for _ in range(len(m)):
            scores = {f: excess(m, f) for f in m}
            if not scores:
                break
            f = max(scores, key=scores.get)
            if scores[f] <= 0.0:
                break
            b = m[f]
            scale = max(frames[f].hands[b].diagonal, 8.0)
            best, best_d = None, 0.5 * params.spike_fraction * scale
            for u, mu in where.items():
                if u == t or f in mu:
                    continue
                abu = around(mu, f)
                if abu is None:
                    continue
                du = med(kp(f, b), interp(mu, abu, f))
                if du < best_d:
                    best, best_d = u, du
            if best is None:
                best = next_id
                next_id += 1
                where[best] = {}
            del m[f]
            where[best][f] = b
            ids[f][b] = best
            moved += 1
    return ids, moved


def split_by_handedness(frames: Sequence[FrameDetections], track_ids: list[list[int]],
                        params: TrackerParams) -> dict[int, list[tuple[int, int]]]:
    """Each track's members, split where its handedness changes for good.

    A two-state Viterbi pass over the per-frame handedness (evidence ``±score ·
    handedness_evidence``, a change costs ``handedness_switch_cost``) separates an identity
    switch — two hands that met and were swapped — from the detector's isolated flips;
    each segment becomes its own track.

    Returns:
        track id -> [(frame, detection index)] in time order.
    """
    members: dict[int, list[tuple[int, int]]] = {}
    for f, ids in enumerate(track_ids):
        for b, t in enumerate(ids):
            members.setdefault(t, []).append((f, b))
    out: dict[int, list[tuple[int, int]]] = {}
    next_id = max(members, default=-1) + 1
    for t in sorted(members):
        mem = members[t]
        x = np.array([frames[f].hands[b].score * (1.0 if frames[f].hands[b].handedness == "right" else -1.0)
                      for f, b in mem]) * params.handedness_evidence
        right = two_state_viterbi(x, params.handedness_switch_cost, params.handedness_switch_cost,
                                  params.handedness_evidence)
        cuts = np.nonzero(right[1:] != right[:-1])[0] + 1
        segs = np.split(np.arange(len(mem)), cuts)
        out[t] = [mem[i] for i in segs[0]]
        for seg in segs[1:]:
            out[next_id] = [mem[i] for i in seg]
            next_id += 1
    return out


def _toward(du: float | Array, side: str) -> bool | NDArray[np.bool_]:
    """Whether a hand ``du`` pixels right of another (wrist ``u``) lies on ``side`` of it."""
    return du < 0 if side == "left" else du > 0


def place_sides(frames: list[FrameDetections], hand_of: dict[int, str], margin_of: dict[int, float],
                params: TrackerParams) -> int:
    """Two wearer tracks that share frames and claim one side: the one lying on the free side
    of the other in the image (a left hand left of the right one) takes that side when its
    vote margin is below ``placed_handedness``, or when the two lie apart, consistently, with
    the free side free (``placed_separation``). Changes ``frames`` and ``hand_of`` in place.

    Returns:
        The number of detections whose handedness changed.
    """
    wrist_u: dict[int, dict[int, float]] = {}
    diag: dict[int, dict[int, float]] = {}
    for f, fr in enumerate(frames):
        for h in fr.hands:
            if h.owner == "wearer":
                wrist_u.setdefault(h.track, {})[f] = float(h.keypoints[0, 0])
                diag.setdefault(h.track, {})[f] = float(h.diagonal)
    flipped: set[int] = set()
    for a, b in combinations(sorted(wrist_u), 2):
        if hand_of[a] != hand_of[b] or a in flipped or b in flipped:
            continue
        shared = sorted(wrist_u[a].keys() & wrist_u[b].keys())
        if len(shared) < params.min_wearer_frames:
            continue
        other = "left" if hand_of[a] == "right" else "right"
        du = np.array([wrist_u[a][f] - wrist_u[b][f] for f in shared])   # a right of b: > 0
        # the one lying on the free side's side of the other may take it
        mover, du = (a, du) if _toward(float(du.mean()), other) else (b, -du)
        ok = margin_of[mover] < params.placed_handedness
        if not ok and params.placed_separation > 0:
            size = float(np.median([0.5 * (diag[a][f] + diag[b][f]) for f in shared]))
            held = {f for t, us in wrist_u.items() if hand_of[t] == other for f in us}
            ok = (float(np.mean(_toward(du, other))) >= params.placed_consistency
                  and not held.intersection(shared)
                  and abs(float(np.median(du))) >= params.placed_separation * size)
        if ok:
            hand_of[mover] = other
            flipped.add(mover)
    n = 0
    for fr in frames:
        for h in fr.hands:
            if h.track in flipped:
                h.handedness = hand_of[h.track]
                n += 1
    return n


def one_track_per_hand(frames: list[FrameDetections], hand_of: dict[int, str], margin_of: dict[int, float],
                       first_id: int) -> dict[str, int]:
    """The wearer has one left and one right hand: every wearer-left detection gets one track
    id (``first_id``) and every wearer-right one the next, whatever fragments the tracker made
    of them (a hand lost for longer than a gap, or a track split where its handedness
    changed). Ids stay unique per frame (at most one wearer hand per side); others keep theirs.

    Returns:
        side -> how many tracker fragments the side's track joined.
    """
    ids = {"left": first_id, "right": first_id + 1}
    joined: dict[str, set[int]] = {"left": set(), "right": set()}
    for fr in frames:
        for h in fr.hands:
            if h.owner == "wearer":
                joined[h.handedness].add(h.track)
                h.track = ids[h.handedness]
    for side, t in ids.items():
        if joined[side]:
            hand_of[t] = side
            margin_of[t] = min(margin_of.get(k, 1.0) for k in joined[side])
    return {side: len(v) for side, v in joined.items()}


def finalize(frames: Sequence[FrameDetections], track_ids: list[list[int]], features: Sequence[DetectionFeatures],
             fps: float, ownership: OwnershipParams = OwnershipParams(),
             params: TrackerParams = TrackerParams()) -> TrackResult:
    """Track-level handedness and owner, gap filling, one wearer hand per side and frame.

    Args:
        frames: detections per frame.
        track_ids: per frame the track of each detection (:func:`associate`).
        features: per frame the detections' features (their wearer log-odds are used).
        fps: frame rate, Hz.
        ownership: the ownership Viterbi's settings.
        params: settings.

    Returns:
        :class:`TrackResult` (new detection objects; the inputs are not modified).
    """
    track_ids, n_moved = repair_spikes(frames, track_ids, params, features)
    members = split_by_handedness(frames, track_ids, params)
    out = [FrameDetections(fr.timestamp_ns, []) for fr in frames]
    hand_of: dict[int, str] = {}
    margin_of: dict[int, float] = {}
    wearer_score: dict[tuple[int, int], float] = {}   # (frame, index in out) -> log-odds
    n_filled = 0
    max_fill = int(round(params.fill_gap_s * fps))
    for t, mem in members.items():
        dets = [frames[f].hands[b] for f, b in mem]
        vote = sum(d.score * (1.0 if d.handedness == "right" else -1.0) for d in dets)
        weight = sum(d.score for d in dets)
        side = "right" if vote >= 0 else "left"
        hand_of[t] = side
        margin_of[t] = abs(vote) / weight if weight > 0 else 0.0
        lo = np.array([features[f].log_odds[b] for f, b in mem])
        wearer = decide_track_owner(lo, ownership)
        if len(mem) < params.min_wearer_frames:
            wearer = np.zeros(len(mem), bool)   # too short to show the wearer's continuity
        prev: tuple[int, HandDetection, bool, float] | None = None
        for (f, _b), d, w, x in zip(mem, dets, wearer, lo):
            owner = "wearer" if w else "other"
            if prev is not None and prev[2] == w and 1 < f - prev[0] <= max_fill + 1:
                for g in range(prev[0] + 1, f):
                    alpha = (g - prev[0]) / (f - prev[0])
                    h = _interpolate(prev[1], d, alpha, t, owner, side)
                    out[g].hands.append(h)
                    wearer_score[(g, len(out[g].hands) - 1)] = 0.5 * (prev[3] + float(x))
                    n_filled += 1
            h = d.copy(track=t, owner=owner, handedness=side)
            out[f].hands.append(h)
            wearer_score[(f, len(out[f].hands) - 1)] = float(x)
            prev = (f, d, bool(w), float(x))
    n_swapped = place_sides(out, hand_of, margin_of, params)
    n_demoted = 0
    for f, fr in enumerate(out):
        for side in ("left", "right"):
            claim = [i for i, h in enumerate(fr.hands) if h.owner == "wearer" and h.handedness == side]
            if len(claim) <= 1:
                continue
            claim.sort(key=lambda i: -wearer_score[(f, i)])
            other = "left" if side == "right" else "right"
            free = not any(g.owner == "wearer" and g.handedness == other for g in fr.hands)
            if free and len(claim) == 2 and params.placed_separation > 0:
                # two hands apart: the one on the free side's side takes it (place_sides' rule)
                a, b = (fr.hands[i] for i in claim)
                du = float(a.keypoints[0, 0] - b.keypoints[0, 0])
                if abs(du) >= params.placed_separation * 0.5 * (a.diagonal + b.diagonal):
                    (a if _toward(du, other) else b).handedness = other
                    n_swapped += 1
                    continue
            for i in claim[1:]:
                h = fr.hands[i]
                if free and margin_of.get(h.track, 1.0) < params.weak_handedness:
                    h.handedness = other
                    n_swapped += 1
                    free = False
                else:
                    h.owner = "other"
                    n_demoted += 1
    fragments = {"left": 0, "right": 0}
    if params.one_track_per_wearer_hand:
        fragments = one_track_per_hand(out, hand_of, margin_of, max(members, default=-1) + 1)
    return TrackResult(out, hand_of, margin_of, len(members), n_filled, n_demoted, n_swapped, n_moved,
                       fragments)


__all__ = ["TrackResult", "finalize", "one_track_per_hand", "place_sides", "repair_spikes", "split_by_handedness"]
