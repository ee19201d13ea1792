"""Scoring the hand front end against a simulated episode's truth (benchmarks and tests).

The simulator's ``truth/`` says where every hand is (``hands_world.csv`` for the wearer,
``bystanders_world.csv`` for the others) and where the rig is (``world_from_rig.tum``). Each
detection is matched to the truth hand it shows (Hungarian on the mean keypoint distance
to the projected truth joints, gated by the box size), which gives:

* wearer-slot detection P / R / F1 in the image, with DESIGN 5's rule (a scored reference
  wrist inside the image at incidence < 95°; TP within 40 px of the predicted wrist);
* bystander hands assigned to the wearer, as a fraction of bystander detections;
* handedness errors after tracking (final per-track handedness against the truth side).

Truth is read here only to score; nothing in the pipeline reads it.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import numpy as np
from numpy.typing import NDArray
from scipy.optimize import linear_sum_assignment

from megovista_core.camera.kannala_brandt import KannalaBrandt
from megovista_core.detect.detections import FrameDetections
from megovista_core.labels.hands_table import read_hands_csv
from megovista_core.labels.trajectory import read_tum

Array = NDArray[np.float64]


@dataclass
class TruthHands:
    """Every truth hand in the MID frame at the rig frames.

    Attributes:
        names: hand names: ``wearer_left``, ``wearer_right``, ``bystander{k}_{side}``.
        timestamps_ns: (F,) rig frames.
        joints_mid: (F, H, 21, 3) metres.
    """

    names: list[str]
    timestamps_ns: NDArray[np.int64]
    joints_mid: Array

    @staticmethod
    def read(episode_dir: str | Path) -> "TruthHands":
        truth = Path(episode_dir) / "truth"
        traj = read_tum(truth / "world_from_rig.tum")
        tables = {f"wearer_{k}": v for k, v in read_hands_csv(truth / "hands_world.csv").items()}
        by = truth / "bystanders_world.csv"
        if by.is_file():
            tables.update(read_hands_csv(by))
        names = sorted(tables)
        ts = traj.timestamps_ns
        J = np.full((len(ts), len(names), 21, 3), np.nan)
        Rt = np.transpose(traj.R, (0, 2, 1))
        for h, n in enumerate(names):
            tr = tables[n]
            pos = np.searchsorted(tr.timestamps_ns, ts)
            pos = np.minimum(pos, len(tr) - 1)
            hit = (tr.timestamps_ns[pos] == ts) & tr.present[pos]
            w = tr.joints[pos]
            mid = np.einsum("fij,fnj->fni", Rt, w - traj.t[:, None, :])
            J[hit, h] = mid[hit]
        return TruthHands(names, ts, J)

    def side(self, h: int) -> str:
        return self.names[h].rsplit("_", 1)[1]

    def is_wearer(self, h: int) -> bool:
        return self.names[h].startswith("wearer")


def label_detections(frames: Sequence[FrameDetections], truth: TruthHands, model: KannalaBrandt,
                     gate: float = 0.5) -> list[list[int]]:
    """Which truth hand each detection shows (-1: none).

    Args:
        frames: detections per rig frame (same frames as ``truth``).
        truth: the truth hands.
        model: the MID camera.
        gate: largest mean keypoint distance of a match, in box diagonals.

    Returns:
        Per frame, the truth-hand index of each detection.
    """
    out: list[list[int]] = []
    uv_all, ok_all = model.project(np.nan_to_num(truth.joints_mid))
    present = np.isfinite(truth.joints_mid).all(axis=(2, 3))
    for f, fr in enumerate(frames):
        n = len(fr.hands)
        lab = [-1] * n
        if n:
            C = np.full((n, len(truth.names)), np.inf)
            for i, d in enumerate(fr.hands):
                for h in range(len(truth.names)):
                    if not present[f, h]:
                        continue
                    ok = ok_all[f, h]
                    if ok.sum() < 5:
                        continue
                    dist = np.linalg.norm(d.keypoints[:, :2] - uv_all[f, h], axis=1)[ok]
                    C[i, h] = float(np.median(dist)) / max(d.diagonal, 8.0)
            fin = np.isfinite(C) & (C <= gate)
            if fin.any():
                r, c = linear_sum_assignment(np.where(fin, C, 1e6))
                for i, h in zip(r, c):
                    if fin[i, h]:
                        lab[i] = int(h)
        out.append(lab)
    return out


def frontend_scores(frames: Sequence[FrameDetections], truth: TruthHands, model: KannalaBrandt,
                    radius_px: float = 40.0, max_incidence_deg: float = 95.0) -> dict[str, float | int | None]:
    """Front-end scores of tracked detections (``owner`` and final ``handedness`` set).

    Returns:
        wearer slot ``precision``/``recall``/``f1`` (2D, the wrist keypoint), ``tp``/``fp``/``fn``,
        ``bystander_as_wearer`` (fraction of bystander detections owned by the wearer) with its
        counts, ``handedness_error`` over all matched detections and ``handedness_error_wearer``.
    """
    labels = label_detections(frames, truth, model)
    tp = fp = fn = 0
    by_total = by_wearer = 0
    hd_total = hd_wrong = hw_total = hw_wrong = 0
    for f, (fr, lab) in enumerate(zip(frames, labels)):
        for d, h in zip(fr.hands, lab):
            if h < 0:
                continue
            hd_total += 1
            wrong = d.handedness != truth.side(h)
            hd_wrong += wrong
            if truth.is_wearer(h):
                hw_total += 1
                hw_wrong += wrong
            else:
                by_total += 1
                by_wearer += d.owner == "wearer"
        for side in ("left", "right"):
            h = truth.names.index(f"wearer_{side}")
            J = truth.joints_mid[f, h]
            scored = False
            if np.isfinite(J).all():
                uv, ok = model.project(J[0])
                inc = np.degrees(np.arctan2(np.hypot(J[0, 0], J[0, 1]), J[0, 2]))
                scored = bool(ok and model.in_image(uv) and inc < max_incidence_deg)
            preds = [d for d in fr.hands if d.owner == "wearer" and d.handedness == side]
            if preds:
                near = scored and float(np.linalg.norm(preds[0].wrist - uv)) <= radius_px
                tp += int(near)
                fp += int(not near)
                fn += int(scored and not near)
            elif scored:
                fn += 1
    p = tp / (tp + fp) if tp + fp else None
    r = tp / (tp + fn) if tp + fn else None
    f1 = 2 * p * r / (p + r) if p and r else None
    return {"precision": p, "recall": r, "f1": f1, "tp": tp, "fp": fp, "fn": fn,
            "bystander_detections": by_total, "bystander_as_wearer_count": by_wearer,
            "bystander_as_wearer": by_wearer / by_total if by_total else None,
            "matched_detections": hd_total, "handedness_errors": hd_wrong,
            "handedness_error": hd_wrong / hd_total if hd_total else None,
            "handedness_error_wearer": hw_wrong / hw_total if hw_total else None}


def input_handedness_error(frames: Sequence[FrameDetections], truth: TruthHands, model: KannalaBrandt) -> float | None:
    """Handedness error rate of raw detections (before tracking), for comparison."""
    labels = label_detections(frames, truth, model)
    n = w = 0
    for fr, lab in zip(frames, labels):
        for d, h in zip(fr.hands, lab):
            if h >= 0:
                n += 1
                w += d.handedness != truth.side(h)
    return w / n if n else None


__all__ = ["TruthHands", "frontend_scores", "input_handedness_error", "label_detections"]
