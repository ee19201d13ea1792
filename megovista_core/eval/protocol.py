"""``megovista eval``: the paper's protocol over one episode (DESIGN 5).

Reads a labels folder (DESIGN 4.4), a reference folder (4.3), the day's ``cluster_from_rig``
and the MID calibration, and returns the JSON-serialisable report::

    {"head": {"full": {...}, "steady": {...}} | None,
     "hands": {precision, recall, f1, pa_mpjpe_p_mm, ct_p_mm, epe_p_px, jitter_mm_per_frame2,
               n_scored, ..., per_hand: {left: {...}, right: {...}}, audit: {...}} | None,
     "notes": [...]}

Frames: the reference rig poses are ``mocap_from_cluster · X`` formed at the reference's
samples and interpolated to the rig frames (no extrapolation, no bridging of reference
dropouts longer than ``max_reference_gap_s``). The reference hands are interpolated to the
rig frames the same way and carried into the MID frame by ``rig_from_mocap(t)``.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from megovista_core.camera.rig import RigCalibration
from megovista_core.errors import InputError
from megovista_core.eval.association import (interpolate_flags, interpolate_hand,
                                             interpolate_poses, bracket)
from megovista_core.eval.audit import AuditParams, FingertipMarkers, audit_hand
from megovista_core.eval.hands import HandFrames, HandParams, score_hands
from megovista_core.eval.head import HeadParams, head_report
from megovista_core.geometry.se3 import Rigid3
from megovista_core.labels.hands_table import (WEARER_HANDS, HandsTable, HandTrack,
                                               read_hands_csv)
from megovista_core.labels.trajectory import PoseTrajectory, read_tum

HEAD_LABEL = "head_trajectory.tum"
HANDS_MID_LABEL = "hands_mid.csv"
HANDS_WORLD_LABEL = "hands_world.csv"
HEAD_REFERENCE = "head_cluster.tum"
HANDS_REFERENCE = "hands.csv"


@dataclass(frozen=True)
class EvalParams:
    """Every threshold of the protocol, with DESIGN 5's defaults.

    Attributes:
        head: head-metric thresholds.
        hands: hand-metric thresholds.
        audit: reference-screen thresholds.
        max_reference_gap_s: reference samples further apart than this are not interpolated
            across (a mocap dropout is not bridged), seconds.
    """

    head: HeadParams = field(default_factory=HeadParams)
    hands: HandParams = field(default_factory=HandParams)
    audit: AuditParams = field(default_factory=AuditParams)
    max_reference_gap_s: float = 0.1


# --------------------------------------------------------------------------- inputs
def read_cluster_from_rig(path: Path) -> Rigid3:
    """Read ``cluster_from_rig.json`` (``{"qvec_wxyz": [4], "tvec": [3]}``; an identity file
    written by an importer is the same shape).

    Raises:
        InputError: naming the file and field on a missing or malformed value.
    """
    p = Path(path)
    try:
        d = json.loads(p.read_text())
    except OSError as e:
        raise InputError(f"cannot read {p}: {e}", topic=str(p)) from None
    except ValueError as e:
        raise InputError(f"{p} is not JSON: {e}", topic=str(p), rule="JSON object") from None
    if not isinstance(d, dict):
        raise InputError(f"{p} must be a JSON object", topic=str(p),
                         rule='{"qvec_wxyz": [w, x, y, z], "tvec": [x, y, z]}')
    for key, n in (("qvec_wxyz", 4), ("tvec", 3)):
        v = d.get(key)
        if (not isinstance(v, list) or len(v) != n
                or not all(isinstance(x, (int, float)) and not isinstance(x, bool)
                           and math.isfinite(x) for x in v)):
            raise InputError(f"{p}: {key} must be a list of {n} finite numbers", topic=str(p),
                             field=key, rule='{"qvec_wxyz": [w, x, y, z], "tvec": [x, y, z]}')
    if abs(float(np.linalg.norm(d["qvec_wxyz"])) - 1.0) > 1e-3:
        raise InputError(f"{p}: qvec_wxyz must be a unit quaternion", topic=str(p),
                         field="qvec_wxyz", rule="unit quaternion (w, x, y, z)")
    return Rigid3.from_dict(d)


def mocap_from_rig_samples(cluster: PoseTrajectory, cluster_from_rig: Rigid3) -> PoseTrajectory:
    """``mocap_from_cluster(t) · X`` at the reference's own samples."""
    R = cluster.R @ cluster_from_rig.R
    t = cluster.t + cluster.R @ cluster_from_rig.t
    return PoseTrajectory(cluster.timestamps_ns, R, t)


def _on_frames(track: HandTrack | None, frames: NDArray[np.int64]
               ) -> tuple[NDArray[np.bool_], NDArray[np.float64]]:
    """Label rows at the rig frames by exact timestamp: (present (F,), joints (F, 21, 3))."""
    present = np.zeros(len(frames), bool)
    joints = np.full((len(frames), 21, 3), np.nan)
    if track is None or len(track) == 0:
        return present, joints
    pos = np.searchsorted(track.timestamps_ns, frames)
    pos_c = np.minimum(pos, len(track) - 1)
    hit = track.timestamps_ns[pos_c] == frames
    present[hit] = track.present[pos_c[hit]]
    joints[hit] = track.joints[pos_c[hit]]
    joints[~present] = np.nan
    return present, joints


# --------------------------------------------------------------------------- sections
def _head_section(labels_dir: Path, ref_rig: PoseTrajectory, params: EvalParams,
                  notes: list[str]) -> dict[str, Any] | None:
    path = labels_dir / HEAD_LABEL
    if not path.is_file():
        notes.append(f"no {HEAD_LABEL} in the labels: head not scored")
        return None
    est = read_tum(path)
    gap = int(round(params.max_reference_gap_s * 1e9))
    ref, valid = interpolate_poses(ref_rig, est.timestamps_ns, gap)
    n_out = int((~valid).sum())
    if n_out:
        notes.append(f"head: {n_out} of {len(est)} estimate frames outside the reference "
                     "(its span or a dropout) were dropped")
    est = est.subset(valid)
    if len(est) < params.head.min_frames:
        raise InputError(f"head: only {len(est)} estimate frames overlap the reference in time",
                         topic=str(path), rule="estimate and reference share a clock")
    out = head_report(est, ref, params.head)
    out["n_estimate_frames"] = int(len(valid))
    out["n_dropped_outside_reference"] = n_out
    return out


def _hands_section(labels_dir: Path, reference_dir: Path, ref_rig: PoseTrajectory,
                   calibration: RigCalibration, frames: NDArray[np.int64] | None,
                   params: EvalParams, markers: dict[str, FingertipMarkers] | None,
                   notes: list[str]) -> dict[str, Any] | None:
    mid_path = labels_dir / HANDS_MID_LABEL
    if not mid_path.is_file():
        notes.append(f"no {HANDS_MID_LABEL} in the labels: hands not scored")
        return None
    ref_path = reference_dir / HANDS_REFERENCE
    if not ref_path.is_file():
        notes.append(f"no {HANDS_REFERENCE} in the reference: hands not scored")
        return None
    pred_mid: HandsTable = read_hands_csv(mid_path)
    world_path = labels_dir / HANDS_WORLD_LABEL
    pred_world: HandsTable | None = read_hands_csv(world_path) if world_path.is_file() else None
    if pred_world is None:
        notes.append(f"no {HANDS_WORLD_LABEL} in the labels: jitter not computed")
    reference: HandsTable = read_hands_csv(ref_path)
    if frames is None:
        frames = np.unique(np.concatenate(
            [pred_mid[h].timestamps_ns for h in pred_mid] or [np.zeros(0, np.int64)]))
    frames = np.asarray(frames, dtype=np.int64)

    gap = int(round(params.max_reference_gap_s * 1e9))
    rig_at, head_ok = interpolate_poses(ref_rig, frames, gap)
    R_rm = np.full((len(frames), 3, 3), np.nan)
    t_rm = np.full((len(frames), 3), np.nan)
    inv = rig_at.inverse()  # rig_from_mocap at the valid frames
    R_rm[head_ok], t_rm[head_ok] = inv.R, inv.t

    camera = calibration.mid.model
    hands: dict[str, HandFrames] = {}
    audit_report: dict[str, Any] = {}
    for hand in WEARER_HANDS:
        track = reference.get(hand)
        if track is None:
            track = HandTrack(np.zeros(0, np.int64), np.zeros(0, bool), np.zeros((0, 21, 3)))
        audit = audit_hand(track, (markers or {}).get(hand), params.audit)
        in_span = bracket(track.timestamps_ns, frames).valid
        excluded = interpolate_flags(track.timestamps_ns, audit.excluded, frames) & in_span
        considered = head_ok & in_span & ~excluded
        ref_present, joints_mocap = interpolate_hand(track, frames)
        ref_present &= head_ok
        ref_mid = np.einsum("fij,fnj->fni", R_rm, joints_mocap) + t_rm[:, None, :]
        p_present, p_joints = _on_frames(pred_mid.get(hand), frames)
        w_present = w_joints = None
        if pred_world is not None:
            w_present, w_joints = _on_frames(pred_world.get(hand), frames)
        hands[hand] = HandFrames(hand, considered, ref_present, ref_mid, p_present, p_joints,
                                 w_joints, w_present)
        counts = audit.counts()
        counts.update(reference_samples=int(len(track)),
                      excluded_frames=int(excluded.sum()),
                      no_head_reference_frames=int((in_span & ~head_ok).sum()),
                      outside_reference_frames=int((~in_span).sum()))
        audit_report[hand] = counts
    out = score_hands(hands, camera, params.hands)
    out["n_frames"] = int(len(frames))
    totals: dict[str, int] = {}
    for c in audit_report.values():
        for k, v in c.items():
            totals[k] = totals.get(k, 0) + int(v)
    out["audit"] = {"excluded_by_reason": {k: totals.get(k, 0) for k in
                                           ("frozen", "spike", "marker", "excluded")},
                    "excluded_frames": totals.get("excluded_frames", 0),
                    "no_head_reference_frames": totals.get("no_head_reference_frames", 0),
                    "outside_reference_frames": totals.get("outside_reference_frames", 0),
                    "per_hand": audit_report}
    return out


# --------------------------------------------------------------------------- entry points
def _json_clean(x: Any) -> Any:
    if isinstance(x, dict):
        return {str(k): _json_clean(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_json_clean(v) for v in x]
    if isinstance(x, (bool, np.bool_)):
        return bool(x)
    if isinstance(x, (int, np.integer)):
        return int(x)
    if isinstance(x, (float, np.floating)):
        return float(x) if math.isfinite(float(x)) else None
    return x


def evaluate_labels(labels_dir: Path, reference_dir: Path, cluster_from_rig: Rigid3,
                    calibration: RigCalibration,
                    frame_timestamps_ns: NDArray[np.int64] | None = None,
                    params: EvalParams | None = None,
                    markers: dict[str, FingertipMarkers] | None = None) -> dict[str, Any]:
    """Score one episode's labels against its reference.

    Args:
        labels_dir: the labels folder (``head_trajectory.tum``, ``hands_mid.csv``,
            ``hands_world.csv``; any may be missing and its section is then None).
        reference_dir: the reference folder (``head_cluster.tum`` required, ``hands.csv``).
        cluster_from_rig: X from the day's hand-eye calibration.
        calibration: the recording's rig calibration (its MID camera is used).
        frame_timestamps_ns: (F,) the rig frames, ns; default: the labels' hand timestamps.
        params: thresholds (DESIGN 5 defaults).
        markers: optional fingertip markers per hand for the audit's marker screen.

    Returns:
        The JSON-serialisable report (see the module docstring).

    Raises:
        InputError: a missing reference trajectory, a malformed file, or no time overlap.
    """
    params = params or EvalParams()
    labels_dir, reference_dir = Path(labels_dir), Path(reference_dir)
    ref_head = reference_dir / HEAD_REFERENCE
    if not ref_head.is_file():
        raise InputError(f"the reference has no {HEAD_REFERENCE}", topic=str(ref_head),
                         rule="reference folder (DESIGN 4.3)")
    ref_rig = mocap_from_rig_samples(read_tum(ref_head), cluster_from_rig)
    notes: list[str] = []
    head = _head_section(labels_dir, ref_rig, params, notes)
    hands = _hands_section(labels_dir, reference_dir, ref_rig, calibration,
                           frame_timestamps_ns, params, markers, notes)
    return _json_clean({"head": head, "hands": hands, "notes": notes})


def evaluate_episode(labels_dir: Path, reference_dir: Path, cluster_from_rig_path: Path,
                     recording_path: Path) -> dict:
    """``megovista eval``: open the recording for its calibration and rig frames, then
    :func:`evaluate_labels`.

    Raises:
        InputError: unreadable inputs.
    """
    from megovista_core.recording.reader import Recording

    X = read_cluster_from_rig(Path(cluster_from_rig_path))
    with Recording(Path(recording_path)) as rec:
        calibration = rec.calibration
        frames = np.asarray(rec.frame_timestamps_ns, dtype=np.int64).copy()
    return evaluate_labels(Path(labels_dir), Path(reference_dir), X, calibration, frames)


# --------------------------------------------------------------------------- text
def _fmt(v: Any, digits: int = 3) -> str:
    if v is None:
        return "—"
    if isinstance(v, bool):
        return "yes" if v else "no"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        return f"{v:.{digits}f}"
    return str(v)


def _table(header: list[str], rows: list[list[str]]) -> list[str]:
    widths = [max(len(header[i]), *(len(r[i]) for r in rows)) for i in range(len(header))]
    line = "  ".join(h.ljust(w) if i == 0 else h.rjust(w)
                     for i, (h, w) in enumerate(zip(header, widths)))
    out = [line, "-" * len(line)]
    for r in rows:
        out.append("  ".join(c.ljust(w) if i == 0 else c.rjust(w)
                             for i, (c, w) in enumerate(zip(r, widths))))
    return out


def format_report(report: dict) -> str:
    """Readable tables of an :func:`evaluate_labels` report."""
    lines: list[str] = []
    head = report.get("head")
    lines.append("HEAD (hand-eye aligned, scale fixed at 1)")
    if head is None:
        lines.append("  not scored")
    else:
        keys = [("n_frames", "frames", 0), ("ate_rmse_mm", "ATE RMSE (mm)", 2),
                ("rotation_deg", "rotation (deg)", 3),
                ("rpe1s_trans_mm", "RPE@1s trans (mm)", 2),
                ("rpe1s_rot_deg", "RPE@1s rot (deg)", 3), ("rpe1s_pairs", "RPE pairs", 0),
                ("fitted_scale", "fitted scale", 4), ("ill_conditioned", "ill-conditioned", 0)]
        sections = [s for s in ("full", "steady")]
        rows = []
        for key, label, d in keys:
            rows.append([label] + [_fmt((head.get(s) or {}).get(key), d) for s in sections])
        lines += ["  " + s for s in _table(["metric", *sections], rows)]
    hands = report.get("hands")
    lines.append("")
    lines.append("HANDS (wearer, coverage-aware)")
    if hands is None:
        lines.append("  not scored")
    else:
        keys = [("n_scored", "scored slots", 0), ("coverage", "coverage", 3),
                ("pa_mpjpe_p_mm", "PA-MPJPE-p (mm)", 2), ("ct_p_mm", "CT-p (mm)", 2),
                ("epe_p_px", "EPE-P (px)", 2), ("jitter_mm_per_frame2", "jitter (mm/f²)", 3),
                ("precision", "precision", 3), ("recall", "recall", 3), ("f1", "F1", 3)]
        per = hands.get("per_hand", {})
        cols = ["all", *per.keys()]
        rows = []
        for key, label, d in keys:
            rows.append([label, _fmt(hands.get(key), d)]
                        + [_fmt(per[h].get(key), d) for h in per])
        lines += ["  " + s for s in _table(["metric", *cols], rows)]
        audit = hands.get("audit", {})
        by = audit.get("excluded_by_reason", {})
        lines.append("")
        lines.append("  reference audit (reference samples): "
                     + ", ".join(f"{k} {v}" for k, v in by.items()))
        lines.append(f"  excluded rig-frame slots {audit.get('excluded_frames', 0)}, "
                     f"without head reference {audit.get('no_head_reference_frames', 0)}, "
                     f"outside the reference {audit.get('outside_reference_frames', 0)}")
    notes = report.get("notes") or []
    if notes:
        lines.append("")
        lines += [f"note: {n}" for n in notes]
    return "\n".join(lines)
