"""Benchmarks of the hand front end (issue 5's table), for ``megovista bench``.

:func:`hands_frontend_bench` simulates an episode with bystanders (``megovista simulate``),
runs the ``detect`` stage on the simulator's stand-in detections (replay backend), scores
ownership, tracking and handedness against ``truth/``
(:mod:`~megovista_core.hands.scoring`), runs the per-frame initialisation
(:func:`~megovista_core.hands.init.init_frames`, no depth stage: depth from hand size),
writes its wearer joints as ``hands_mid.csv`` and scores them with the paper's protocol
(:func:`megovista_core.eval.protocol.evaluate_labels`: detection P/R/F1, PA-MPJPE-p, CT-p).
:func:`mediapipe_timing` times the ``mediapipe`` backend per MID frame of a recording.
Timings are wall-clock on whatever machine runs it; state the machine with the numbers.
"""

from __future__ import annotations

import json
import os
import time
from dataclasses import asdict
from pathlib import Path
from typing import Any

import numpy as np

from megovista_core.eval.hands import procrustes_errors
from megovista_core.eval.protocol import evaluate_labels, read_cluster_from_rig
from megovista_core.hands.detections import read_detections, read_tracks
from megovista_core.hands.init import InitParams, init_frames
from megovista_core.hands.scoring import TruthHands, frontend_scores, input_handedness_error
from megovista_core.labels.hands_table import HandTrack, write_hands_csv
from megovista_core.sim.episode import SimConfig

TARGETS = {"precision": (0.98, 1.0), "recall": (0.97, 0.99), "f1": (0.98, 0.995),
           "bystander_as_wearer": (0.01, 0.0), "handedness_error": (0.005, 0.0),
           "init_pa_mpjpe_mm": (12.0, 8.0), "mediapipe_ms_per_frame": (80.0, 30.0)}


def simulate_cached(cfg: SimConfig, out: Path) -> Path:
    """Simulate ``cfg`` into ``out`` unless a finished episode of the same configuration is there."""
    from megovista_core.sim.episode import simulate_episode

    done = out / "simulation.json"
    if done.is_file():
        try:
            if json.loads(done.read_text()).get("config") == json.loads(json.dumps(asdict(cfg))):
                return out
        except ValueError:
            pass
    simulate_episode(cfg, out)
    return out


def init_labels(inits: dict, out_dir: Path) -> Path:
    """Write the per-frame init's wearer joints as ``hands_mid.csv`` (label format, DESIGN 4.4)."""
    out_dir.mkdir(parents=True, exist_ok=True)
    hands = {side: HandTrack(h.timestamps_ns, h.valid, np.where(h.valid[:, None, None], h.joints, 0.0),
                             h.valid.astype(float)) for side, h in inits.items()}
    path = out_dir / "hands_mid.csv"
    write_hands_csv(path, hands)
    return path


def hands_frontend_bench(out: str | Path, seconds: float = 10.0, fps: float = 60.0,
                         size: tuple[int, int] = (800, 800), seed: int = 11, day: int = 0,
                         bystanders: int = 2, workers: int = 1,
                         init_params: InitParams = InitParams()) -> dict[str, Any]:
    """The issue-5 table on one simulated episode (replay detections).

    Args:
        out: working folder (the episode is cached there by configuration).
        seconds, fps, size, seed, day, bystanders: the episode.
        workers: rendering processes of the simulator.
        init_params: per-frame initialisation settings.

    Returns:
        A JSON-serialisable report: ``frontend`` (2D slot P/R/F1, bystander-as-wearer,
        handedness errors before and after tracking), ``protocol`` (the eval module's hands
        section on the init's joints), ``init`` (PA-MPJPE on initialised wearer slots),
        ``timing`` and ``targets``.
    """
    from megovista_core.pipeline import run_local
    from megovista_core.recording.reader import Recording

    out = Path(out)
    cfg = SimConfig(seed=seed, day=day, seconds=seconds, fps=fps, width=size[0], height=size[1],
                    bystanders=bystanders, workers=workers)
    t0 = time.perf_counter()
    ep = simulate_cached(cfg, out / "episode")
    t_sim = time.perf_counter() - t0
    rec_path = ep / "recording.mcap"
    with Recording(rec_path) as rec:
        calib = rec.calibration
        frames_ns = np.asarray(rec.frame_timestamps_ns, dtype=np.int64).copy()
    model = calib.mid.model
    t0 = time.perf_counter()
    runs = run_local(rec_path, out / "work", ["detect"], {}, {"detections": ep / "detections.jsonl"})
    t_detect = float(runs["detect"].manifest["wall_time_s"])
    tracks = read_tracks(runs["detect"].folder / "tracks.jsonl", frames_ns)
    truth = TruthHands.read(ep)
    raw = read_detections(ep / "detections.jsonl", frames_ns)
    front = frontend_scores(tracks, truth, model)
    front["input_handedness_error"] = input_handedness_error(raw, truth, model)
    front["input_hands"] = int(sum(len(f.hands) for f in raw))
    front["tracked_hands"] = int(sum(len(f.hands) for f in tracks))
    t0 = time.perf_counter()
    inits = init_frames(tracks, None, calib, None, init_params)
    t_init = time.perf_counter() - t0
    labels = init_labels(inits, out / "labels")
    X = read_cluster_from_rig(ep / "truth" / "cluster_from_rig.json")
    report = evaluate_labels(labels.parent, ep / "reference", X, calib, frames_ns)
    hands = report["hands"] or {}
    # Plain PA-MPJPE of the initialised wearer hands against the truth (no placeholders).
    pa, n_init = [], 0
    for side, h in inits.items():
        k = truth.names.index(f"wearer_{side}")
        ok = h.valid & np.isfinite(truth.joints_mid[:, k]).all(axis=(1, 2))
        n_init += int(h.valid.sum())
        if ok.any():
            pa.append(procrustes_errors(h.joints[ok], truth.joints_mid[ok, k]) * 1e3)
    pa_all = np.concatenate(pa) if pa else np.zeros(0)
    init = {"pa_mpjpe_mm": float(pa_all.mean()) if len(pa_all) else None,
            "pa_mpjpe_median_mm": float(np.median(pa_all)) if len(pa_all) else None,
            "pa_mpjpe_p90_mm": float(np.percentile(pa_all, 90)) if len(pa_all) else None,
            "initialised": n_init,
            "wearer_tracked_slots": int(sum(sum(1 for h in f.hands if h.owner == "wearer") for f in tracks)),
            "hand_model": next(iter(inits.values())).source, "depth": "hand size (no depth stage)"}
    return {"episode": {"seconds": seconds, "fps": fps, "size": list(size), "seed": seed, "day": day,
                        "bystanders": bystanders, "frames": int(len(frames_ns))},
            "frontend": front,
            "protocol": {k: hands.get(k) for k in ("precision", "recall", "f1", "tp", "fp", "fn",
                                                    "pa_mpjpe_p_mm", "ct_p_mm", "epe_p_px", "coverage",
                                                    "n_scored")},
            "init": init,
            "timing": {"simulate_s": round(t_sim, 1), "detect_stage_s": round(t_detect, 2),
                       "init_s": round(t_init, 1), "init_ms_per_hand": round(1e3 * t_init / max(n_init, 1), 2),
                       "cpu_count": os.cpu_count()},
            "targets": TARGETS}


def mediapipe_timing(recording: str | Path, frames: int = 60, warmup: int = 5,
                     static_image_mode: bool = False) -> dict[str, Any]:
    """Wall time of the ``mediapipe`` backend per MID frame (views, inference, mapping back).

    Args:
        recording: a recording (its MID images).
        frames: frames timed (after ``warmup`` untimed ones).
        static_image_mode: palm detection on every frame (True) or tracking (False).

    Returns:
        ``ms_per_frame`` (mean), ``p90_ms``, the image size, views, hands found per frame.
    """
    from megovista_core.hands.backend_mediapipe import MediaPipeDetector, MediaPipeParams
    from megovista_core.recording.reader import Recording

    with Recording(Path(recording)) as rec:
        model = rec.calibration.mid.model
        params = MediaPipeParams(static_image_mode=static_image_mode)
        times, found = [], []
        with MediaPipeDetector(model, params) as det:
            for i, fr in enumerate(rec.iter_frames(0, warmup + frames, cameras=["mid"])):
                img = fr.image("mid")
                t = time.perf_counter()
                hands = det.detect(img, fr.timestamp_ns, fr.sequence)
                dt = time.perf_counter() - t
                if i >= warmup:
                    times.append(dt)
                    found.append(len(hands))
    ms = np.asarray(times) * 1e3
    return {"ms_per_frame": float(ms.mean()) if len(ms) else None,
            "p90_ms": float(np.percentile(ms, 90)) if len(ms) else None,
            "frames": len(ms), "image": [model.width, model.height],
            "views": len(params.layout.directions_deg), "view_size": params.layout.size,
            "static_image_mode": static_image_mode,
            "hands_per_frame": float(np.mean(found)) if found else None, "cpu_count": os.cpu_count()}


def format_frontend_table(report: dict[str, Any]) -> str:
    """The issue-5 table as text (value, target, goal)."""
    f, p, i = report["frontend"], report["protocol"], report["init"]
    rows = [("wearer detection P (protocol, init joints)", p.get("precision"), "precision"),
            ("wearer detection R (protocol, init joints)", p.get("recall"), "recall"),
            ("wearer detection F1 (protocol, init joints)", p.get("f1"), "f1"),
            ("wearer slot P (2D wrist keypoint)", f.get("precision"), "precision"),
            ("wearer slot R (2D wrist keypoint)", f.get("recall"), "recall"),
            ("wearer slot F1 (2D wrist keypoint)", f.get("f1"), "f1"),
            ("bystander hands assigned to wearer", f.get("bystander_as_wearer"), "bystander_as_wearer"),
            ("handedness errors after tracking", f.get("handedness_error"), "handedness_error"),
            ("handedness errors in the input", f.get("input_handedness_error"), None),
            ("per-frame init PA-MPJPE (mm)", i.get("pa_mpjpe_mm"), "init_pa_mpjpe_mm"),
            ("per-frame init PA-MPJPE-p (mm, protocol)", p.get("pa_mpjpe_p_mm"), "init_pa_mpjpe_mm")]
    if "mediapipe" in report:
        rows.append(("mediapipe ms / frame", report["mediapipe"].get("ms_per_frame"), "mediapipe_ms_per_frame"))
    lines = [f"{'metric':46s} {'value':>9s} {'target':>8s} {'goal':>8s}"]
    for name, v, key in rows:
        tgt = TARGETS.get(key) if key else None
        val = "—" if v is None else f"{v:.4f}"
        lines.append(f"{name:46s} {val:>9s} {'' if tgt is None else f'{tgt[0]:g}':>8s} "
                     f"{'' if tgt is None else f'{tgt[1]:g}':>8s}")
    e = report["episode"]
    lines.append(f"episode: {e['seconds']} s, {e['fps']} fps, {e['size'][0]}x{e['size'][1]}, "
                 f"{e['bystanders']} bystanders, seed {e['seed']}, {e['frames']} frames")
    return "\n".join(lines)


def main() -> None:  # pragma: no cover - a convenience entry point
    import argparse

    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("out")
    ap.add_argument("--seconds", type=float, default=10.0)
    ap.add_argument("--fps", type=float, default=60.0)
    ap.add_argument("--size", type=int, nargs=2, default=(800, 800))
    ap.add_argument("--seed", type=int, default=11)
    ap.add_argument("--bystanders", type=int, default=2)
    ap.add_argument("--workers", type=int, default=1)
    ap.add_argument("--mediapipe-frames", type=int, default=0)
    a = ap.parse_args()
    rep = hands_frontend_bench(a.out, a.seconds, a.fps, tuple(a.size), a.seed, 0, a.bystanders, a.workers)
    if a.mediapipe_frames:
        rep["mediapipe"] = mediapipe_timing(Path(a.out) / "episode" / "recording.mcap", a.mediapipe_frames)
    Path(a.out, "report.json").write_text(json.dumps(rep, indent=2) + "\n")
    print(format_frontend_table(rep))


if __name__ == "__main__":  # pragma: no cover
    main()


__all__ = ["TARGETS", "format_frontend_table", "hands_frontend_bench", "init_labels", "mediapipe_timing",
           "simulate_cached"]
