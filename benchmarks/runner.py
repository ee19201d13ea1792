"""``megovista bench``: simulate the held-out-style episodes, run the pipeline, score, print.

Per capture day the calibration capture goes through the head stage and hand-eye
calibration; every scored episode goes through every available stage (replay detections,
DESIGN 4.6) and ``megovista eval`` with its day's ``cluster_from_rig``; the monocular
baseline reconstructs the same keyframes from MID alone. One more episode, like the scored
ones but with every kind of detector failure planted in its detections, goes through the
pipeline for the yield table only (:mod:`benchmarks.yield_table`; it stays out of the head and
hand tables, whose rows are clean episodes). Tables are printed side by side
with the paper's and written to ``OUT/bench.md`` and ``OUT/bench.json``, with the profile of
every scored episode (:mod:`benchmarks.profile_table`: per stage wall, CPU and decode time and
peak memory, the whole against the episode's decode floor). The stages run within a CPU budget
(``cpus``, default the machine's cores; :func:`megovista_core.pipeline.run_local`).
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np

from benchmarks.episodes import bench_plan, ensure_episode
from benchmarks.hands_table import average_rows, format_hand_table, hand_rows_for_episode
from benchmarks.head_table import baseline_scores, format_head_table, session_rows
from benchmarks.profile_table import decode_floor, format_profile_table, profile_rows
from benchmarks.yield_table import format_yield_table, planted_episode, yield_rows
from megovista_core.eval.handeye import handeye_from_folders
from megovista_core.eval.protocol import evaluate_episode, read_cluster_from_rig
from megovista_core.geometry.so3 import so3_log
from megovista_core.head.baseline import monocular_baseline
from megovista_core.pipeline import local_plan, publish_labels, run_local
from megovista_core.progress import progress_printer


def _process(recording: Path, out: Path, names: list[str] | None, detections: Path | None,
             cpus: int | None = None) -> tuple[dict, dict, float, list[str]]:
    """Run the plan; (manifests, folders, the run's wall time in seconds, the stages reused)."""
    plan = local_plan(names)
    t0 = time.perf_counter()
    runs = run_local(recording, out / "work", plan, inputs={"detections": detections},
                     progress_factory=progress_printer, cpus=cpus)
    wall = time.perf_counter() - t0
    publish_labels(plan, runs, out)
    return ({n: r.manifest for n, r in runs.items()}, {n: r.folder for n, r in runs.items()}, wall,
            [n for n, r in runs.items() if r.skipped])


def run_bench(out: Path, quick: bool = False, with_baseline: bool = True, with_depth: bool = True,
              cpus: int | None = None) -> dict:
    """Run the benchmark into ``out`` and return everything measured (``cpus``: the stages'
    CPU budget, default the machine's cores)."""
    t_start = time.perf_counter()
    out.mkdir(parents=True, exist_ok=True)
    plan = bench_plan(quick)
    scored = [ep for ep in plan if not ep.calibration]
    if scored:
        plan.append(planted_episode(scored[0].cfg, day=scored[0].day))
    X: dict[int, object] = {}  # the day's cluster_from_rig from its calibration capture
    handeye: dict[int, dict] = {}
    results = []
    yields = []
    for ep in plan:
        folder = ensure_episode(ep, out / "episodes", progress=progress_printer(f"sim {ep.name}"))
        labels = out / "labels" / ep.name
        if ep.calibration:
            _process(folder / "recording.mcap", labels, ["head"], None, cpus)
            he = handeye_from_folders(labels, folder / "reference")
            (labels / "cluster_from_rig.json").write_text(json.dumps(he.cluster_from_rig.to_dict(), indent=2) + "\n")
            X[ep.day] = he.cluster_from_rig
            truth = read_cluster_from_rig(folder / "truth" / "cluster_from_rig.json")
            err = truth.inverse() @ he.cluster_from_rig
            handeye[ep.day] = {"pairs": he.num_pairs, "rotation_residual_deg": he.rotation_residual_deg,
                               "translation_residual_mm": he.translation_residual_mm,
                               "error_vs_truth_deg": float(np.degrees(np.linalg.norm(so3_log(err.R)))),
                               "error_vs_truth_mm": float(1000 * np.linalg.norm(err.t))}
            continue
        manifests, folders, wall, reused = _process(folder / "recording.mcap", labels, None, folder / "detections.jsonl",
                                                    cpus)
        if "qc" in manifests:
            yields.append(yield_rows(ep.name, folder, labels))
        if ep.cfg.plants:
            continue
        report = evaluate_episode(labels, folder / "reference", labels.parent / f"calib-d{ep.day}" / "cluster_from_rig.json",
                                  folder / "recording.mcap")
        row = {"name": ep.name, "day": ep.day, "eval": report,
               "head_wall_s": manifests["head"]["wall_time_s"],
               "stage_wall_s": {n: m["wall_time_s"] for n, m in manifests.items()},
               "stage_peak_rss_gib": {n: m["peak_rss_bytes"] / 2**30 for n, m in manifests.items()},
               "head_timings_s": manifests["head"]["summary"].get("timings_s"),
               "mano_timings_s": manifests.get("mano", {}).get("summary", {}).get("timings_s"),
               "profile": profile_rows(manifests, wall, decode_floor(folder / "recording.mcap")),
               "reused_stages": reused}
        if "mano" in folders:
            row["hands_rows"] = hand_rows_for_episode(
                folder, labels, labels.parent / f"calib-d{ep.day}" / "cluster_from_rig.json", folders["mano"],
                folders["detect"], manifests["mano"]["wall_time_s"],
                manifests["detect"]["wall_time_s"] + manifests["depth"]["wall_time_s"])
        if with_baseline:
            kf = json.loads((folders["head"] / "head.json").read_text())["keyframe_indices"]
            est, summ = monocular_baseline(folder / "recording.mcap", kf, out / "baseline" / ep.name)
            row["baseline"] = baseline_scores(est, folder / "reference", X[ep.day])
            row["baseline_wall_s"] = summ["wall_time_s"]
            row["baseline_registered"] = summ.get("registered", 0)
        results.append(row)
    tables = {"head": session_rows(results)}
    text = [format_head_table(tables["head"]), ""]
    hand_eps = [r["hands_rows"] for r in results if "hands_rows" in r]
    if hand_eps:
        tables["hands"] = average_rows(hand_eps)
        text += [format_hand_table(tables["hands"]), ""]
    if yields:
        tables["yield"] = yields
        text += [format_yield_table(yields), ""]
    if with_depth:
        from benchmarks.depth import depth_bench, format_depth_table

        tables["depth"] = depth_bench(quick=quick)
        text += [format_depth_table(tables["depth"]), ""]
    if results:
        tables["profile"] = {r["name"]: r["profile"] for r in results}
        text += [format_profile_table(tables["profile"]), ""]
        reused = {r["name"]: r["reused_stages"] for r in results if r["reused_stages"]}
        if reused:
            text += [f"(stages reused from an earlier run, their times are that run's: {reused})", ""]
    text.append("hand-eye per day: " + json.dumps(handeye))
    for r in results:
        text.append(f"{r['name']}: stage wall s {r['stage_wall_s']}, peak GiB "
                    f"{ {k: round(v, 2) for k, v in r['stage_peak_rss_gib'].items()} }, head steps s {r['head_timings_s']}, "
                    f"mano steps s {r['mano_timings_s']}")
    text.append(f"bench wall time {time.perf_counter() - t_start:.0f} s ({'quick' if quick else 'full'})")
    report = "\n".join(text)
    (out / "bench.md").write_text("```\n" + report + "\n```\n")
    (out / "bench.json").write_text(json.dumps({"tables": tables, "episodes": results, "handeye": handeye},
                                               indent=2, default=str) + "\n")
    print(report)
    return {"tables": tables, "episodes": results, "handeye": handeye}
