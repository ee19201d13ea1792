"""``megovista bench --head-short``: the head on short episodes and on real KITTI stereo clips.

Short simulated episodes (12 s, 800², 60 fps, one bystander; six over two capture days,
hand-eye from each day's calibration capture) are scored by DESIGN 5's protocol, and also
against the simulator's exact ``truth/world_from_rig.tum`` — the protocol's fitted scale is a
ratio to the day's hand-eye, whose lever arm comes from the calibration capture's own head
estimate, so the two columns separate the head's scale from the gauge's. Beside ours, the
plain stereo-VO peer (``benchmarks.stereo_vo``) on the same recordings, scored the same way.

KITTI clips (``--kitti FOLDER``, default the shared ``kitti_seq2`` when present) are
imported, run through the head stage and the peer, and scored against their GPS/INS poses
(camera 0 = our ``mid``; the whole-pose gauge; ATE as a share of the path length).
"""

from __future__ import annotations

import json
import time
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np

from benchmarks.episodes import BenchEpisode, ensure_episode
from benchmarks.runner import _process
from benchmarks.stereo_vo import stereo_vo
from megovista_core.eval.handeye import handeye_from_folders
from megovista_core.eval.head import HeadParams, head_metrics
from megovista_core.eval.protocol import HEAD_REFERENCE, mocap_from_rig_samples, read_cluster_from_rig
from megovista_core.eval.association import interpolate_poses
from megovista_core.geometry.se3 import Rigid3
from megovista_core.geometry.so3 import so3_log
from megovista_core.geometry.umeyama import umeyama
from megovista_core.head.stage import TRAJECTORY_FILE, read_summary
from megovista_core.labels.trajectory import PoseTrajectory, read_tum, write_tum
from megovista_core.progress import progress_printer
from megovista_core.sim.episode import SimConfig

DEFAULT_KITTI = Path(__file__).resolve().parents[1].parent / "shared" / "realdata" / "kitti_seq2"


def short_plan(seconds: float = 12.0, size: int = 800, episodes: int = 6,
               calib_seconds: float = 12.0) -> list[BenchEpisode]:
    """A calibration capture per day, then ``episodes`` scored ones (seeds 201…) on days 0/1."""
    base = SimConfig(seconds=seconds, width=size, height=size, bystanders=1)
    plan = [BenchEpisode(f"calib-d{d}", d, True,
                         replace(base, seed=900 + d, day=d, seconds=calib_seconds,
                                 calibration_capture=True, bystanders=0)) for d in (0, 1)]
    days = (0, 0, 1, 1, 0, 1)
    for i in range(episodes):
        seed, day = 201 + i, days[i % len(days)]
        plan.append(BenchEpisode(f"ep{seed}-d{day}", day, False, replace(base, seed=seed, day=day)))
    return plan


def protocol_scores(est: PoseTrajectory, reference_dir: Path, cluster_from_rig: Rigid3) -> dict[str, Any]:
    """DESIGN 5's head metrics of ``est`` (scale fixed at 1; fitted scale beside)."""
    ref = mocap_from_rig_samples(read_tum(reference_dir / HEAD_REFERENCE), cluster_from_rig)
    ref_at, ok = interpolate_poses(ref, est.timestamps_ns)
    m = head_metrics(est.subset(ok), ref_at.subset(ok), HeadParams())
    path = float(np.sum(np.linalg.norm(np.diff(ref_at.t[ok], axis=0), axis=1)))
    return {"ate_mm": m.ate_rmse_mm, "rotation_deg": m.rotation_deg, "scale": m.fitted_scale,
            "path_m": path, "ate_pct_path": 100 * m.ate_rmse_mm / 1e3 / path if path > 0 else None}


def truth_scale(est: PoseTrajectory, truth: Path) -> float:
    """Umeyama scale of the rig positions against the simulator's exact rig trajectory."""
    ref = read_tum(truth)
    ref_at, ok = interpolate_poses(ref, est.timestamps_ns)
    return float(umeyama(ref_at.t[ok], est.t[ok]).s)


def _row(name: str, method: str, scores: dict, true_s: float | None, wall: float) -> dict:
    return {"episode": name, "method": method, **scores, "truth_scale": true_s, "wall_s": wall}


def run_short(out: Path, plan: list[BenchEpisode], kitti: list[Path]) -> dict[str, Any]:
    """Everything measured; ``OUT/head_short.{md,json}``."""
    out.mkdir(parents=True, exist_ok=True)
    X: dict[int, Rigid3] = {}
    handeye: dict[int, dict] = {}
    rows: list[dict] = []
    for ep in plan:
        folder = ensure_episode(ep, out / "episodes", progress=progress_printer(f"sim {ep.name}"))
        labels = out / "labels" / ep.name
        manifests, _, _, _ = _process(folder / "recording.mcap", labels, ["head"], None)
        est = read_tum(labels / TRAJECTORY_FILE)
        true_s = truth_scale(est, folder / "truth" / "world_from_rig.tum")
        if ep.calibration:
            he = handeye_from_folders(labels, folder / "reference")
            X[ep.day] = he.cluster_from_rig
            err = read_cluster_from_rig(folder / "truth" / "cluster_from_rig.json").inverse() @ he.cluster_from_rig
            handeye[ep.day] = {"pairs": he.num_pairs, "calibration_truth_scale": true_s,
                               "error_vs_truth_deg": float(np.degrees(np.linalg.norm(so3_log(err.R)))),
                               "error_vs_truth_mm": float(1000 * np.linalg.norm(err.t)),
                               "error_vs_truth_t_mm": [round(1000 * v, 3) for v in err.t]}
            continue
        rows.append(_row(ep.name, "MEgoVista head", protocol_scores(est, folder / "reference", X[ep.day]),
                         true_s, manifests["head"]["wall_time_s"]))
        vo, summ = stereo_vo(folder / "recording.mcap")
        if vo is not None:
            write_tum(labels / "stereo_vo.tum", vo)
            rows.append(_row(ep.name, "stereo VO (cv2, frame-to-frame)",
                             protocol_scores(vo, folder / "reference", X[ep.day]),
                             truth_scale(vo, folder / "truth" / "world_from_rig.tum"), summ["wall_time_s"]))
    for src in kitti:
        rows += _kitti_rows(Path(src), out / "kitti" / Path(src).name)
    report = {"rows": rows, "handeye": handeye, "summary": summarise(rows)}
    text = format_short(report)
    (out / "head_short.md").write_text("```\n" + text + "\n```\n")
    (out / "head_short.json").write_text(json.dumps(report, indent=2, default=str) + "\n")
    print(text)
    return report


def _kitti_rows(src: Path, work: Path) -> list[dict]:
    from megovista_core.importers.kitti import import_kitti

    work.mkdir(parents=True, exist_ok=True)
    rec, ref = work / "recording.mcap", work / "reference"
    if not rec.exists():
        import_kitti(src, rec, reference_dir=ref)
    X = read_cluster_from_rig(ref / "cluster_from_rig.json")
    t0 = time.perf_counter()
    manifests, folders, _, _ = _process(rec, work / "labels", ["head"], None)
    est = read_tum(work / "labels" / TRAJECTORY_FILE)
    rows = [_row(f"kitti/{src.name}", "MEgoVista head", protocol_scores(est, ref, X), None,
                 manifests["head"]["wall_time_s"])]
    rows[0]["head_steps_s"] = read_summary(folders["head"]).get("timings_s")
    vo, summ = stereo_vo(rec)
    if vo is not None:
        rows.append(_row(f"kitti/{src.name}", "stereo VO (cv2, frame-to-frame)", protocol_scores(vo, ref, X),
                         None, summ["wall_time_s"]))
    rows[0]["bench_wall_s"] = time.perf_counter() - t0
    return rows


def summarise(rows: list[dict]) -> dict[str, dict]:
    """Per method over the simulated episodes: mean s − 1, signs, mean |s − 1|, mean ATE."""
    out = {}
    for method in sorted({r["method"] for r in rows}):
        sim = [r for r in rows if r["method"] == method and not r["episode"].startswith("kitti/")
               and r.get("scale") is not None]
        if not sim:
            continue
        d = np.array([r["scale"] - 1 for r in sim])
        dt = np.array([r["truth_scale"] - 1 for r in sim if r.get("truth_scale") is not None])
        out[method] = {"n": len(sim), "mean_s_minus_1": float(d.mean()), "mean_abs_s_minus_1": float(np.abs(d).mean()),
                       "above_1": int((d > 0).sum()), "mean_ate_mm": float(np.mean([r["ate_mm"] for r in sim])),
                       "truth_mean_s_minus_1": float(dt.mean()) if len(dt) else None,
                       "truth_mean_abs_s_minus_1": float(np.abs(dt).mean()) if len(dt) else None}
    return out


def _f(v: Any, fmt: str) -> str:
    return "—" if v is None else format(v, fmt)


def format_short(report: dict) -> str:
    head = (f"{'episode':<18} {'method':<32} {'ATE mm':>8} {'ATE %path':>9} {'rot deg':>8} {'s (protocol)':>12} "
            f"{'s (truth)':>9} {'wall s':>7}")
    lines = ["HEAD, short episodes and KITTI — scale fixed at 1; s: Umeyama, estimate ≈ s·reference",
             head, "-" * len(head)]
    for r in report["rows"]:
        lines.append(f"{r['episode']:<18} {r['method']:<32} {_f(r['ate_mm'], '.2f'):>8} {_f(r.get('ate_pct_path'), '.3f'):>9} "
                     f"{_f(r['rotation_deg'], '.3f'):>8} {_f(r['scale'], '.4f'):>12} {_f(r['truth_scale'], '.4f'):>9} "
                     f"{_f(r['wall_s'], '.1f'):>7}")
    lines.append("simulated episodes, per method: " + json.dumps(
        {m: {k: (round(v, 5) if isinstance(v, float) else v) for k, v in s.items()}
         for m, s in report["summary"].items()}))
    lines.append("hand-eye per day (from the day's calibration capture): " + json.dumps(report["handeye"]))
    return "\n".join(lines)
