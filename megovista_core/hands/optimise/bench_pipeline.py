"""Benchmark of the sequence optimiser on real pipeline inputs.

The synthetic benchmark (:mod:`~megovista_core.hands.optimise.bench`) perturbs the truth
independently per frame; the pipeline's inputs are harder (replay detections with outliers and
misses, the depth stage's ranges, the front end's per-frame fit). This one reads exactly what
the ``mano`` stage reads from a finished run of ``megovista process`` (``detect/tracks.jsonl``,
``depth/hands.csv``, ``head/head_trajectory.tum``), makes the per-frame initialisation once,
solves with each solver variant and scores the labels with DESIGN 5's metrics (coverage-aware,
``megovista eval``'s code) against the episode's reference::

    python -m megovista_core.hands.optimise.bench_pipeline OUT/work EPISODE \\
        [--methods lbfgs lbfgs-kinds] [--threads 1] [--max-iterations N]

``OUT/work`` is the runner's artifact root, ``EPISODE`` a simulated episode folder
(``recording.mcap``, ``reference/``, ``truth/cluster_from_rig.json``). It prints, per variant,
the per-frame initialisation's and the optimiser's wall time, iterations (shape pass and
chunks), whether every solve stopped on a tolerance, peak memory and the hand metrics. Long:
keep it out of unit tests.
"""

from __future__ import annotations

import argparse
import shutil
import tempfile
import time
from pathlib import Path

import numpy as np
import torch
from threadpoolctl import threadpool_limits

from megovista_core.eval.protocol import evaluate_labels, read_cluster_from_rig
from megovista_core.hands.detections import read_tracks
from megovista_core.hands.init import InitParams, WristRanges, init_frames
from megovista_core.hands.mano_layer import hand_layer
from megovista_core.hands.optimise.bench import VARIANTS, solver_variant
from megovista_core.hands.optimise.config import OptimiseConfig, SolverConfig
from megovista_core.hands.optimise.sequence import optimise_sequence
from megovista_core.labels.hands_table import write_hands_csv
from megovista_core.labels.trajectory import read_tum
from megovista_core.pipeline import MANIFEST, PeakMemory
from megovista_core.recording.reader import Recording

SIDES = ("left", "right")
WRIST_SURFACE_OFFSET_M = 0.02  # the mano stage's default (ManoParams.wrist_surface_offset_m)


def stage_folder(work: Path, stage: str) -> Path:
    """The newest finished run of ``stage`` under the runner's root ``work``."""
    done = [p for p in (Path(work) / stage).iterdir() if (p / MANIFEST).is_file()]
    if not done:
        raise FileNotFoundError(f"no finished {stage} stage under {work}")
    return max(done, key=lambda p: (p / MANIFEST).stat().st_mtime)


def benchmark_pipeline(work: Path, episode: Path, methods: tuple[str, ...] = ("lbfgs",),
                       base: SolverConfig | None = None, threads: int = 1) -> list[dict]:
    """Run the optimiser with each variant on one episode's pipeline inputs.

    Args:
        work: the runner's artifact root (``OUT/work``) with finished head, detect and depth.
        episode: the episode folder (recording, reference, ``truth/cluster_from_rig.json``).
        methods: solver variants (:data:`~megovista_core.hands.optimise.bench.VARIANTS`).
        base: base solver settings. threads: torch and BLAS threads for the whole run.

    Returns:
        One row per variant.
    """
    from megovista_core.hands.optimise_stage import _optimiser_init, joint_ranges, observations_from_tracks

    work, episode = Path(work), Path(episode)
    torch.set_num_threads(threads)
    with Recording(episode / "recording.mcap") as rec:
        calib = rec.calibration
        ts = np.asarray(rec.frame_timestamps_ns, dtype=np.int64).copy()
    tracks = read_tracks(stage_folder(work, "detect") / "tracks.jsonl", ts)
    ranges = joint_ranges(WristRanges.read_csv(stage_folder(work, "depth") / "hands.csv"),
                          WRIST_SURFACE_OFFSET_M)
    head = stage_folder(work, "head") / "head_trajectory.tum"
    traj = read_tum(head)
    layers = {s: hand_layer(s, None) for s in SIDES}
    t0 = time.perf_counter()
    with threadpool_limits(threads):
        fi = init_frames(tracks, ranges, calib, layers, InitParams())
    init_s = time.perf_counter() - t0
    obs = observations_from_tracks(tracks, ranges, ts)
    init = {s: _optimiser_init(fi[s]) for s in SIDES}
    X = read_cluster_from_rig(episode / "truth" / "cluster_from_rig.json")
    rows = []
    for method in methods:
        cfg = OptimiseConfig(solver=solver_variant(base or SolverConfig(), method))
        t0 = time.perf_counter()
        with PeakMemory() as mem:
            res = optimise_sequence(obs, init, traj, calib, layers, cfg)
        wall = time.perf_counter() - t0
        labels = Path(tempfile.mkdtemp(prefix="mano-bench-"))
        try:
            write_hands_csv(labels / "hands_world.csv", res.hands_table("world"))
            write_hands_csv(labels / "hands_mid.csv", res.hands_table("mid"))
            shutil.copy(head, labels / "head_trajectory.tum")
            hands = evaluate_labels(labels, episode / "reference", X, calib, ts)["hands"]
        finally:
            shutil.rmtree(labels, ignore_errors=True)
        rec = res.convergence
        sp = rec.shape_pass
        rows.append({
            "method": method, "frames": len(ts), "init_s": init_s, "wall_s": wall,
            "peak_rss_mib": mem.peak_bytes / 2 ** 20,
            "shape_iterations": sp.iterations if sp else 0, "shape_s": sp.wall_s if sp else 0.0,
            "chunk_iterations": "/".join(str(c.solve.iterations) for c in rec.chunks),
            "converged": rec.converged and (sp is None or sp.converged),
            "pa_mpjpe_p_mm": hands["pa_mpjpe_p_mm"], "ct_p_mm": hands["ct_p_mm"],
            "epe_p_px": hands["epe_p_px"], "jitter_mm_per_frame2": hands["jitter_mm_per_frame2"],
            "f1": hands["f1"]})
    return rows


def format_table(rows: list[dict]) -> str:
    """The rows as a plain-text table."""
    cols = ["method", "frames", "init_s", "wall_s", "shape_iterations", "shape_s",
            "chunk_iterations", "converged", "peak_rss_mib", "pa_mpjpe_p_mm", "ct_p_mm",
            "epe_p_px", "jitter_mm_per_frame2", "f1"]

    def fmt(v: object) -> str:
        if isinstance(v, float):
            return f"{v:.3f}" if abs(v) < 1e4 else f"{v:.4g}"
        return "" if v is None else str(v)

    return "\n".join([" | ".join(cols)] + [" | ".join(fmt(r.get(c)) for c in cols) for r in rows])


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("work", type=Path, help="the runner's artifact root (OUT/work)")
    ap.add_argument("episode", type=Path, help="the episode folder (recording, reference, truth)")
    ap.add_argument("--methods", nargs="+", default=["lbfgs"], choices=sorted(VARIANTS))
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--max-iterations", type=int, default=None)
    a = ap.parse_args(argv)
    base = SolverConfig(threads=a.threads)
    if a.max_iterations:
        base = SolverConfig(threads=a.threads, max_iterations=a.max_iterations)
    print(format_table(benchmark_pipeline(a.work, a.episode, tuple(a.methods), base, a.threads)))


if __name__ == "__main__":
    main()
