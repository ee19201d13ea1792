"""The head table (the paper's Table 2 shape): ours full / steady and the monocular baseline,
per capture day, hand-eye aligned with each day's calibration capture."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np

from megovista_core.eval.association import interpolate_poses
from megovista_core.eval.head import HeadParams, sim3_metrics
from megovista_core.eval.protocol import HEAD_REFERENCE, mocap_from_rig_samples
from megovista_core.geometry.se3 import Rigid3
from megovista_core.labels.trajectory import read_tum

# The paper's rows (Table 2), to print beside ours: (session, method, n, window, ATE mm,
# rotation deg, RPE mm / deg, fitted scale).
PAPER_ROWS = [
    ("S1", "ORB-SLAM3 (refined)", 22, "full", 3.27, 0.184, (3.77, 0.219), 0.9923),
    ("S1", "ORB-SLAM3 (refined)", 22, "steady", 2.12, 0.154, (2.64, 0.188), 0.9945),
    ("S1", "EgoVista (paper)", 22, "full", 2.87, 0.158, (3.66, 0.194), 1.0118),
    ("S1", "EgoVista (paper)", 22, "steady", 2.83, 0.160, (3.67, 0.196), 1.0117),
    ("S2", "ORB-SLAM3 (refined)", 20, "full", 1.00, 0.260, (1.34, 0.308), 1.0008),
    ("S2", "ORB-SLAM3 (refined)", 20, "steady", 0.92, 0.263, (1.29, 0.317), 1.0026),
    ("S2", "EgoVista (paper)", 20, "full", 0.75, 0.258, (1.06, 0.307), 0.9951),
    ("S2", "EgoVista (paper)", 20, "steady", 0.65, 0.262, (1.04, 0.316), 0.9969),
]


def baseline_scores(estimate, reference_dir: Path, cluster_from_rig: Rigid3) -> dict[str, Any] | None:
    """Sim3 scores of a monocular trajectory against the reference."""
    if estimate is None:
        return None
    ref = mocap_from_rig_samples(read_tum(reference_dir / HEAD_REFERENCE), cluster_from_rig)
    ref_at, ok = interpolate_poses(ref, estimate.timestamps_ns)
    if ok.sum() < 3:
        return None
    return sim3_metrics(estimate.subset(ok), ref_at, HeadParams())


def _mean(rows: list[dict], key: str) -> float | None:
    vals = [r[key] for r in rows if r is not None and r.get(key) is not None]
    return float(np.mean(vals)) if vals else None


def session_rows(results: list[dict]) -> list[dict]:
    """Average per-episode results into table rows per day: ours full, ours steady, baseline."""
    rows = []
    for day in sorted({r["day"] for r in results}):
        eps = [r for r in results if r["day"] == day]
        for window in ("full", "steady"):
            secs = [e["eval"]["head"][window] for e in eps if e["eval"].get("head") and e["eval"]["head"].get(window)]
            rows.append({"session": f"day {day}", "method": "MEgoVista (ours)", "n": len(secs), "window": window,
                         "ate_mm": _mean(secs, "ate_rmse_mm"), "rotation_deg": _mean(secs, "rotation_deg"),
                         "rpe_mm": _mean(secs, "rpe1s_trans_mm"), "rpe_deg": _mean(secs, "rpe1s_rot_deg"),
                         "scale": _mean(secs, "fitted_scale"), "wall_s": _mean(eps, "head_wall_s")})
        base = [e.get("baseline") for e in eps if e.get("baseline")]
        rows.append({"session": f"day {day}", "method": "monocular MID, COLMAP default (Sim3)", "n": len(base),
                     "window": "full", "ate_mm": _mean(base, "ate_rmse_mm"), "rotation_deg": _mean(base, "rotation_deg"),
                     "rpe_mm": _mean(base, "rpe1s_trans_mm"), "rpe_deg": _mean(base, "rpe1s_rot_deg"),
                     "scale": _mean(base, "fitted_scale"), "wall_s": _mean(eps, "baseline_wall_s")})
    return rows


def _f(v: Any, fmt: str) -> str:
    return "—" if v is None else format(v, fmt)


def format_head_table(rows: list[dict]) -> str:
    """Ours beside the paper's rows, in the paper's columns."""
    head = f"{'session':<7} {'head-pose source':<38} {'n':>3} {'window':<7} {'ATE mm':>7} {'rot deg':>8} {'RPE@1s mm / deg':>17} {'scale':>8} {'wall s':>7}"
    lines = ["HEAD — hand-eye aligned per capture day, scale fixed at 1 (baseline: Sim3)", head, "-" * len(head)]
    for r in rows:
        rpe = f"{_f(r['rpe_mm'], '.2f')} / {_f(r['rpe_deg'], '.3f')}"
        lines.append(f"{r['session']:<7} {r['method']:<38} {r['n']:>3} {r['window']:<7} {_f(r['ate_mm'], '.2f'):>7} "
                     f"{_f(r['rotation_deg'], '.3f'):>8} {rpe:>17} {_f(r['scale'], '.4f'):>8} {_f(r['wall_s'], '.1f'):>7}")
    lines.append("paper (real mocap, for reference):")
    for s, m, n, w, ate, rot, (rt, rr), sc in PAPER_ROWS:
        lines.append(f"{s:<7} {m:<38} {n:>3} {w:<7} {ate:>7.2f} {rot:>8.3f} {f'{rt:.2f} / {rr:.3f}':>17} {sc:>8.4f} {'':>7}")
    return "\n".join(lines)


def load_json(path: Path) -> dict:
    return json.loads(Path(path).read_text())
