"""The README's main job on the embedded default: simulate an episode and check it.

Until the processing stages land this is: simulate → validate the recording → score the
simulator's own truth as labels (a self-check of the metrics, which must read ≈ 0).
"""

from __future__ import annotations

import json
import shutil
import time
from pathlib import Path

from megovista_core.progress import progress_printer


def run_demo(out: Path, seconds: float = 4.0, size: tuple[int, int] = (400, 400)) -> int:
    """Run the demo into ``out`` and print what happened; returns the exit code."""
    from megovista_core.recording.validate import validate_recording
    from megovista_core.sim.episode import SimConfig, simulate_episode

    out = Path(out)
    episode = out / "episode"
    t0 = time.perf_counter()
    print(f"[1/3] simulating a {seconds:g} s episode at {size[0]}x{size[1]} into {episode}", flush=True)
    report = simulate_episode(SimConfig(seed=1, seconds=seconds, width=size[0], height=size[1],
                                        bystanders=1), episode, progress=progress_printer("render"))
    print(f"      {report['frames']} frames, {report['recording_bytes'] / 2**20:.1f} MiB, "
          f"{report['wall_time_s']:.1f} s", flush=True)
    print("[2/3] validating the recording", flush=True)
    summary = validate_recording(episode / "recording.mcap")
    print("      " + summary.text().replace("\n", "\n      "), flush=True)
    print("[3/3] scoring the simulator's truth as labels (the metrics' self-check)", flush=True)
    labels = out / "truth_labels"
    labels.mkdir(parents=True, exist_ok=True)
    truth = episode / "truth"
    shutil.copy(truth / "world_from_rig.tum", labels / "head_trajectory.tum")
    shutil.copy(truth / "hands_world.csv", labels / "hands_world.csv")
    _write_truth_hands_mid(episode, labels)
    from megovista_core.eval.protocol import evaluate_episode, format_report

    result = evaluate_episode(labels, episode / "reference", truth / "cluster_from_rig.json",
                              episode / "recording.mcap")
    print(format_report(result), flush=True)
    (out / "demo_report.json").write_text(json.dumps(result, indent=2) + "\n")
    print(f"done in {time.perf_counter() - t0:.1f} s; outputs in {out}", flush=True)
    return 0


def _write_truth_hands_mid(episode: Path, labels: Path) -> None:
    """Express the truth hands in the MID camera frame (what hands_mid.csv holds)."""
    import numpy as np

    from megovista_core.labels.hands_table import HandTrack, read_hands_csv, write_hands_csv
    from megovista_core.labels.trajectory import read_tum

    traj = read_tum(episode / "truth" / "world_from_rig.tum")
    hands = read_hands_csv(episode / "truth" / "hands_world.csv")
    out = {}
    for name, h in hands.items():
        idx = np.searchsorted(traj.timestamps_ns, h.timestamps_ns)
        R, t = traj.R[idx], traj.t[idx]
        local = np.einsum("nji,nkj->nki", R, h.joints - t[:, None, :])
        out[name] = HandTrack(h.timestamps_ns, h.present, local, h.confidence)
    write_hands_csv(labels / "hands_mid.csv", out)
