"""The yield table (issue 14): what the pipeline publishes, and what it publishes wrongly.

Per scored episode: the QC verdict (published = ``pass``), per hand the frames its label folder
holds as present (after QC's masking) against the frames the hand is present in the
simulator's truth, and the worst wrist error among the label folder's present frames (MID
frame, against the truth; counted whatever the verdict, since a reviewer's override would
publish them). Per planted detector failure (``reference/planted_failures.json``, see
:mod:`megovista_core.sim.planted`) its outcome:

* ``masked`` — none of its frames present, QC lists a masked segment over them;
* ``held back`` — none present and nothing masked there: the front end's ownership or the
  mano stage's segment step refused the observations, so the frames were never labelled;
* ``failed QC`` — some of its frames present, but the episode's verdict is ``fail``;
* ``published`` — some of its frames present in a passing episode;

with the worst wrist error among its present frames.

The bench runs one planted episode beside the clean ones (:func:`planted_episode`), in the
quick bench as well.
"""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np

from benchmarks.episodes import BenchEpisode
from megovista_core.labels.hands_table import read_hands_csv
from megovista_core.labels.trajectory import read_tum
from megovista_core.qc.report import read_qc_json
from megovista_core.sim.episode import SimConfig
from megovista_core.sim.planted import PlantedFailure, read_planted

SIDES = ("left", "right")
# The five failure kinds of the simulator, spread over a 4 s episode (every start ≤ 2.8 s);
# a longer episode gets the same plants.
PLANTS = ("frozen:right:0.8:0.6", "swap:left:1.0:0.5", "missed:right:1.8:0.6",
          "offset:left:2.3:0.6:20,0", "bystander:right:2.8:0.6")


def planted_episode(base: SimConfig, day: int = 0, seed: int = 14) -> BenchEpisode:
    """A scored episode like ``base`` with every failure kind planted in its detections."""
    cfg = replace(base, seed=seed, day=day, plants=tuple(PlantedFailure.parse(p) for p in PLANTS))
    return BenchEpisode(f"planted{seed}-d{day}", day, False, cfg)


def _truth_mid(episode: Path) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """side -> (present (T,), wrist (T, 3) in the MID frame) of the simulator's truth."""
    truth = read_hands_csv(episode / "truth" / "hands_world.csv")
    head = read_tum(episode / "truth" / "world_from_rig.tum")
    out = {}
    for side in SIDES:
        wrist = np.einsum("tji,tj->ti", head.R, truth[side].joints[:, 0] - head.t)
        out[side] = (np.asarray(truth[side].present, bool), wrist)
    return out


def yield_rows(name: str, episode: Path, labels: Path) -> dict[str, Any]:
    """One episode's yield: verdict, per-hand frames and worst wrist error, planted outcomes.

    Args:
        name: the episode's name. episode: its simulated folder (``truth/``, ``reference/``).
        labels: its label folder (``qc.json``, ``hands_mid.csv``).
    """
    qc = read_qc_json(labels)
    lab = read_hands_csv(labels / "hands_mid.csv")
    truth = _truth_mid(episode)
    masked = {s: np.zeros(len(lab[s].present), bool) for s in SIDES}
    for m in qc.masked:
        masked[m["hand"]][m["frames"][0]:m["frames"][1] + 1] = True
    hands, err = {}, {}
    for side in SIDES:
        present = np.asarray(lab[side].present, bool)
        t_present, t_wrist = truth[side]
        e = 1e3 * np.linalg.norm(lab[side].joints[:, 0] - t_wrist, axis=1)
        err[side] = np.where(present, e, np.nan)
        hands[side] = {"label_frames": int(present.sum()), "reference_frames": int(t_present.sum()),
                       "published_frames": int(present.sum()) if qc.verdict == "pass" else 0,
                       "masked_frames": int(masked[side].sum()),
                       "worst_wrist_mm": float(np.nanmax(err[side])) if present.any() else None}
    planted = []
    for f in read_planted(episode / "reference"):
        side, sl = f["hand"], slice(f["first_frame"], f["last_frame"] + 1)
        shown = np.asarray(lab[side].present, bool)[sl]
        if shown.any():
            outcome = "published" if qc.verdict == "pass" else "failed QC"
        else:
            outcome = "masked" if masked[side][sl].any() else "held back"
        planted.append({"kind": f["kind"], "hand": side, "frames": [f["first_frame"], f["last_frame"]],
                        "outcome": outcome, "present_frames": int(shown.sum()),
                        "worst_wrist_mm": float(np.nanmax(err[side][sl])) if shown.any() else None})
    return {"name": name, "verdict": qc.verdict, "failed": qc.failed, "published": qc.verdict == "pass",
            "hands": hands, "planted": planted}


def _mm(v: float | None) -> str:
    return "—" if v is None else f"{v:.1f}"


def format_yield_table(rows: list[dict[str, Any]]) -> str:
    """The yield table and the planted failures' outcomes, as text."""
    published = sum(r["published"] for r in rows)
    lines = [f"Yield: {published} of {len(rows)} episodes published",
             f"{'episode':<16} {'verdict':<8} {'hand':<6} {'labelled':>9} {'reference':>9} "
             f"{'share':>6} {'masked':>7} {'worst wrist mm':>15}"]
    for r in rows:
        for side in SIDES:
            h = r["hands"][side]
            share = h["label_frames"] / h["reference_frames"] if h["reference_frames"] else float("nan")
            lines.append(f"{r['name']:<16} {r['verdict']:<8} {side:<6} {h['label_frames']:>9} "
                         f"{h['reference_frames']:>9} {share:>6.1%} {h['masked_frames']:>7} "
                         f"{_mm(h['worst_wrist_mm']):>15}")
    planted = [(r["name"], p) for r in rows for p in r["planted"]]
    if planted:
        lines += ["", f"{'episode':<16} {'planted':<10} {'hand':<6} {'frames':<10} {'outcome':<10} "
                      f"{'present':>7} {'worst wrist mm':>15}"]
        for name, p in planted:
            lines.append(f"{name:<16} {p['kind']:<10} {p['hand']:<6} {p['frames'][0]}-{p['frames'][1]:<7} "
                         f"{p['outcome']:<10} {p['present_frames']:>7} {_mm(p['worst_wrist_mm']):>15}")
    worst = [h["worst_wrist_mm"] for r in rows for h in r["hands"].values() if h["worst_wrist_mm"] is not None]
    lines.append(f"worst labelled wrist error, all episodes: {_mm(max(worst) if worst else None)} mm; "
                 f"planted failures published unmasked: "
                 f"{sum(p['outcome'] == 'published' for _, p in planted)} of {len(planted)}")
    return "\n".join(lines)


__all__ = ["PLANTS", "format_yield_table", "planted_episode", "yield_rows"]
