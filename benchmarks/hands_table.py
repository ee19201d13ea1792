"""The hand table (the paper's Table 3 shape): ours, the per-frame initialisation without
sequence optimisation, and a monocular per-frame baseline with no stereo depth.

Rows are scored with ``megovista eval`` on label folders that share the head trajectory:

* ours — the ``mano`` stage's labels;
* per-frame init — the front end's per-frame fit with the depth stage's wrist ranges, before
  the sequence optimiser (the stage keeps it as ``init_hands_*.csv``);
* monocular per-frame — the same fit with the depth taken from the hand's apparent size (a
  metric hand-size prior), as single-crop regressors with weak-perspective cameras do.
"""

from __future__ import annotations

import shutil
import time
from pathlib import Path
from typing import Any

import numpy as np

from megovista_core.detect.detections import read_tracks
from megovista_core.eval.protocol import evaluate_episode
from megovista_core.labels.hands_table import write_hands_csv
from megovista_core.labels.trajectory import read_tum
from megovista_core.mano.frame_init import init_frames
from megovista_core.mano.layer import hand_layer
from megovista_core.mano.stage import init_tables
from megovista_core.recording.reader import Recording

PAPER_ROWS = [("Dyn-HaMR", 0.73, 1.00, 0.84, 49.18, 184.38, 96.42, 3.50),
              ("HaWoR", 0.96, 0.99, 0.98, 16.30, 46.70, 83.10, 16.71),
              ("EgoVista (paper)", 1.00, 1.00, 1.00, 4.29, 14.30, 9.90, 1.11)]
COLUMNS = ("precision", "recall", "f1", "pa_mpjpe_p_mm", "ct_p_mm", "epe_p_px", "jitter_mm_per_frame2")


def _variant_folder(labels: Path, out: Path, hands_mid: Path, hands_world: Path) -> Path:
    out.mkdir(parents=True, exist_ok=True)
    shutil.copy(labels / "head_trajectory.tum", out / "head_trajectory.tum")
    shutil.copy(hands_mid, out / "hands_mid.csv")
    shutil.copy(hands_world, out / "hands_world.csv")
    return out


def hand_rows_for_episode(episode: Path, labels: Path, cluster_from_rig: Path, mano_folder: Path,
                          detect_folder: Path, mano_wall_s: float, front_wall_s: float) -> dict[str, dict]:
    """Score the three rows on one episode; returns row name -> hands report + wall time."""
    rec_path = episode / "recording.mcap"
    rows: dict[str, dict] = {}
    rep = evaluate_episode(labels, episode / "reference", cluster_from_rig, rec_path)
    rows["MEgoVista (ours)"] = {**(rep.get("hands") or {}), "wall_s": front_wall_s + mano_wall_s}
    init = _variant_folder(labels, labels.parent / (labels.name + "-init"), mano_folder / "init_hands_mid.csv",
                           mano_folder / "init_hands_world.csv")
    rep = evaluate_episode(init, episode / "reference", cluster_from_rig, rec_path)
    rows["per-frame init, no sequence optimisation"] = {**(rep.get("hands") or {}), "wall_s": front_wall_s}
    # Monocular per-frame: depth from the hand's size, no stereo.
    t0 = time.perf_counter()
    with Recording(rec_path) as rec:
        calib, ts = rec.calibration, rec.frame_timestamps_ns
    tracks = read_tracks(detect_folder / "tracks.jsonl", ts)
    mono = init_frames(tracks, None, calib, {s: hand_layer(s) for s in ("left", "right")})
    traj = read_tum(labels / "head_trajectory.tum")
    mid, world = init_tables(mono, traj)
    folder = labels.parent / (labels.name + "-mono")
    folder.mkdir(parents=True, exist_ok=True)
    write_hands_csv(folder / "mid.csv", mid)
    write_hands_csv(folder / "world.csv", world)
    mono_wall = time.perf_counter() - t0
    _variant_folder(labels, folder, folder / "mid.csv", folder / "world.csv")
    rep = evaluate_episode(folder, episode / "reference", cluster_from_rig, rec_path)
    rows["monocular per-frame, hand-size depth"] = {**(rep.get("hands") or {}), "wall_s": mono_wall}
    return rows


def average_rows(per_episode: list[dict[str, dict]]) -> list[dict[str, Any]]:
    """Mean over episodes, weighted by scored slots for the errors."""
    out = []
    for name in per_episode[0] if per_episode else []:
        reps = [e[name] for e in per_episode if name in e]
        row: dict[str, Any] = {"method": name, "episodes": len(reps)}
        w = np.array([r.get("n_scored") or 0 for r in reps], dtype=float)
        for key in COLUMNS:
            vals = [(r.get(key), wi) for r, wi in zip(reps, w) if r.get(key) is not None]
            if vals:
                v, ww = np.array([x for x, _ in vals], float), np.array([x for _, x in vals], float)
                row[key] = float(np.average(v, weights=ww if ww.sum() > 0 else None))
            else:
                row[key] = None
        row["wall_s"] = float(np.mean([r["wall_s"] for r in reps]))
        out.append(row)
    return out


def format_hand_table(rows: list[dict[str, Any]]) -> str:
    h = (f"{'method':<44} {'P':>5} {'R':>5} {'F1':>5} {'PA-MPJPE-p':>10} {'CT-p':>7} {'EPE-P':>7} "
         f"{'jitter':>7} {'wall s':>7}")
    lines = ["HANDS — coverage-aware, replay detections (DESIGN 4.6); mm, px, mm/frame²", h, "-" * len(h)]

    def f(v, fmt):
        return "—" if v is None else format(v, fmt)

    for r in rows:
        lines.append(f"{r['method']:<44} {f(r['precision'], '.2f'):>5} {f(r['recall'], '.2f'):>5} "
                     f"{f(r['f1'], '.2f'):>5} {f(r['pa_mpjpe_p_mm'], '.2f'):>10} {f(r['ct_p_mm'], '.2f'):>7} "
                     f"{f(r['epe_p_px'], '.2f'):>7} {f(r['jitter_mm_per_frame2'], '.2f'):>7} {f(r['wall_s'], '.1f'):>7}")
    lines.append("paper (real mocap, for reference):")
    for name, p, rr, f1, pa, ct, epe, jit in PAPER_ROWS:
        lines.append(f"{name:<44} {p:>5.2f} {rr:>5.2f} {f1:>5.2f} {pa:>10.2f} {ct:>7.2f} {epe:>7.2f} {jit:>7.2f} {'':>7}")
    return "\n".join(lines)
