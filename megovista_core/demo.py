"""The README's main job on the embedded default: simulate → process → eval, no servers.

A short three-fisheye episode with a bystander is simulated, every stage of the pipeline
runs in-process on it (the simulator's stand-in detections replayed, as the benchmark
does), and the labels are scored against the episode's mocap-like reference with the
day's ``cluster_from_rig``. The QC verdict and the headline metrics are printed.
"""

from __future__ import annotations

import json
import time
from pathlib import Path

from megovista_core.progress import progress_printer


def run_demo(out: Path, seconds: float = 4.0, size: tuple[int, int] = (400, 400)) -> int:
    """Run the demo into ``out``; returns the exit code (0: labels passed QC)."""
    from megovista_core.eval.protocol import evaluate_episode, format_report
    from megovista_core.pipeline import local_plan, publish_labels, run_local
    from megovista_core.recording.validate import validate_recording
    from megovista_core.sim.episode import SimConfig, simulate_episode

    out = Path(out)
    episode = out / "episode"
    labels = out / "labels"
    t0 = time.perf_counter()
    print(f"[1/3] simulating a {seconds:g} s episode at {size[0]}x{size[1]} into {episode}", flush=True)
    report = simulate_episode(SimConfig(seed=1, seconds=seconds, width=size[0], height=size[1], bystanders=1),
                              episode, progress=progress_printer("render"))
    print(f"      {report['frames']} frames, {report['recording_bytes'] / 2**20:.1f} MiB, "
          f"{report['wall_time_s']:.1f} s; " + validate_recording(episode / "recording.mcap").text().splitlines()[0],
          flush=True)
    print(f"[2/3] processing in embedded mode into {labels}", flush=True)
    plan = local_plan()
    runs = run_local(episode / "recording.mcap", labels / "work", plan,
                     inputs={"detections": episode / "detections.jsonl"}, progress_factory=progress_printer)
    publish_labels(plan, runs, labels)
    for name, r in runs.items():
        took = "reused" if r.skipped else f"{r.manifest['wall_time_s']:.1f} s"
        print(f"      {name:>7}: {took}", flush=True)
    print("[3/3] scoring the labels against the reference (DESIGN 5)", flush=True)
    result = evaluate_episode(labels, episode / "reference", episode / "truth" / "cluster_from_rig.json",
                              episode / "recording.mcap")
    print(format_report(result), flush=True)
    verdict = "n/a"
    qc = labels / "qc.json"
    if qc.exists():
        d = json.loads(qc.read_text())
        verdict = d["verdict"]
        failed = [g["name"] for g in d["gates"] if not g["passed"]]
        print(f"QC verdict: {verdict}" + (f" (failed: {', '.join(failed)})" if failed else ""), flush=True)
    head = (result.get("head") or {}).get("full") or {}
    hands = result.get("hands") or {}
    print("headline: " + ", ".join(f"{k} {v}" for k, v in (
        ("ATE mm", _r(head.get("ate_rmse_mm"))), ("rotation deg", _r(head.get("rotation_deg"), 3)),
        ("fitted scale", _r(head.get("fitted_scale"), 4)), ("PA-MPJPE-p mm", _r(hands.get("pa_mpjpe_p_mm"))),
        ("CT-p mm", _r(hands.get("ct_p_mm"))), ("EPE-P px", _r(hands.get("epe_p_px"))),
        ("jitter", _r(hands.get("jitter_mm_per_frame2"))), ("F1", _r(hands.get("f1"), 3)))), flush=True)
    (out / "demo_report.json").write_text(json.dumps({"eval": result, "qc_verdict": verdict}, indent=2) + "\n")
    print(f"done in {time.perf_counter() - t0:.0f} s; labels in {labels}", flush=True)
    return 0 if verdict in ("pass", "n/a") else 1


def _r(v, digits: int = 2):
    return "—" if v is None else round(float(v), digits)
