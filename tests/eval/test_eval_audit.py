"""The reference self-audit: frozen fingers, out-and-back spikes, fingertip markers."""

from __future__ import annotations

import copy
from pathlib import Path

import numpy as np

from megovista_core.eval.audit import (FINGERTIPS, AuditParams, FingertipMarkers, audit_hand,
                                       frozen_frames, spike_frames)
from megovista_core.eval.protocol import evaluate_labels
from megovista_core.labels.hands_table import HandTrack

from eval_synth import Episode


def _right(ep: Episode) -> HandTrack:
    return copy.deepcopy(ep.ref_hands["right"])


def test_clean_reference_passes(episode: Episode) -> None:
    for hand in episode.ref_hands.values():
        a = audit_hand(hand)
        assert a.counts()["excluded"] == 0


def test_frozen_segment_is_flagged(episode: Episode) -> None:
    tr = _right(episode)
    s, e = 300, 600  # 2.5 s at 120 Hz: fingers locked to the moving wrist
    rel = tr.joints[s] - tr.joints[s, 0]
    tr.joints[s:e + 1] = tr.joints[s:e + 1, :1] + rel[None]
    f = frozen_frames(tr)
    idx = np.nonzero(f)[0]
    # A window's mean may include a couple of moving steps at the segment's edges.
    assert idx.min() >= s - 3 and idx.max() <= e + 3
    assert f[s:e + 1].mean() > 0.95
    # A 0.5 s freeze is shorter than the window: not flagged.
    tr2 = _right(episode)
    tr2.joints[700:760] = tr2.joints[700:760, :1] + (tr2.joints[700] - tr2.joints[700, 0])[None]
    assert not frozen_frames(tr2).any()


def test_spike_is_flagged_at_its_frame_only(episode: Episode) -> None:
    tr = _right(episode)
    tr.joints[500, 8] += np.array([0.0, 0.02, 0.0])  # index fingertip jumps 20 mm and back
    tr.joints[900, 0] += np.array([0.03, 0.0, 0.0])  # the wrist jumps (fingers follow it)
    sp = spike_frames(tr)
    assert np.nonzero(sp)[0].tolist() == [500, 900]


def test_fast_smooth_motion_is_not_a_spike(episode: Episode) -> None:
    tr = _right(episode)
    # A fast flick: the fingertip sweeps 80 mm in 50 ms on a smooth ramp and stays there.
    n = len(tr)
    ramp = np.clip((np.arange(n) - 400) / 6.0, 0, 1)
    ramp = 0.5 - 0.5 * np.cos(np.pi * ramp)
    tr.joints[:, 8] += ramp[:, None] * np.array([0.08, 0.0, 0.0])
    # ... and the whole hand swings 0.5 m in 0.2 s.
    swing = np.clip((np.arange(n) - 1000) / 24.0, 0, 1)
    tr.joints += (0.5 - 0.5 * np.cos(np.pi * swing))[:, None, None] * np.array([0.0, 0.5, 0.0])
    steps = np.linalg.norm(np.diff(tr.joints[:, 8] - tr.joints[:, 0], axis=0), axis=1)
    assert steps.max() > 6 * np.median(steps)  # large steps, but all in one direction
    assert not spike_frames(tr).any()


def test_fingertip_marker_distance(episode: Episode) -> None:
    tr = _right(episode)
    markers = tr.joints[:, list(FINGERTIPS)].copy()
    markers[100:110, 2] += np.array([0.045, 0.0, 0.0])  # 45 mm off
    markers[200:210, 3] += np.array([0.0, 0.030, 0.0])  # 30 mm off: fine
    markers[300, :] = np.nan  # missing markers say nothing
    a = audit_hand(tr, FingertipMarkers(tr.timestamps_ns, markers))
    assert np.nonzero(a.marker)[0].tolist() == list(range(100, 110))
    strict = audit_hand(tr, FingertipMarkers(tr.timestamps_ns, markers),
                        AuditParams(marker_distance_mm=25.0))
    assert strict.marker.sum() == 20


def test_excluded_frames_are_counted_and_not_scored(tmp_path: Path, episode: Episode) -> None:
    ep = copy.deepcopy(episode)
    tr = ep.ref_hands["right"]
    s, e = 300, 600
    tr.joints[s:e + 1] = tr.joints[s:e + 1, :1] + (tr.joints[s] - tr.joints[s, 0])[None]
    tr.joints[900, 12] += np.array([0.0, 0.0, 0.02])
    # The prediction is bad exactly where the reference is frozen: it must not be charged.
    ep.hands_mid["right"].joints[(ep.frames >= ep.ref_ts[s + 20]) & (ep.frames <= ep.ref_ts[e - 20])] += 0.3
    lab, ref = ep.write_labels(tmp_path), ep.write_reference(tmp_path)
    h = evaluate_labels(lab, ref, ep.cluster_from_rig, ep.calibration, ep.frames)["hands"]
    audit = h["audit"]["per_hand"]["right"]
    assert audit["frozen"] > 250 and audit["spike"] == 1
    assert audit["excluded_frames"] > 125
    right = h["per_hand"]["right"]
    assert right["n_considered"] == len(ep.frames) - audit["excluded_frames"]
    assert right["pa_mpjpe_p_mm"] < 0.01 and right["ct_p_mm"] < 0.01
    assert right["fp"] == 0 and right["fn"] == 0
    assert h["audit"]["excluded_by_reason"]["frozen"] == audit["frozen"]
