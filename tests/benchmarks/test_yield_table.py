"""The bench's yield table on hand-made episode and label folders (no simulation, no pipeline):
the outcome of each planted failure, the frame counts and the worst labelled wrist error."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from benchmarks.yield_table import PLANTS, format_yield_table, planted_episode, yield_rows
from megovista_core.labels.hands_table import HandTrack, write_hands_csv
from megovista_core.labels.trajectory import PoseTrajectory, write_tum
from megovista_core.qc.gates import GateResult
from megovista_core.qc.report import QcReport
from megovista_core.sim.episode import SimConfig

T = 40
TS = (10**12 + np.arange(T) * 33_333_333).astype(np.int64)


def _episode(root: Path, failures: list[dict]) -> tuple[Path, dict[str, np.ndarray]]:
    """Truth: the head at the world origin turned 90° about z, both hands present throughout."""
    ep = root / "ep"
    (ep / "truth").mkdir(parents=True)
    (ep / "reference").mkdir()
    Rz = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    write_tum(ep / "truth" / "world_from_rig.tum", PoseTrajectory(TS, np.tile(Rz, (T, 1, 1)), np.zeros((T, 3))))
    rng = np.random.default_rng(3)
    mid = {s: rng.uniform(-0.2, 0.2, (T, 21, 3)) + [0, 0, 0.4] for s in ("left", "right")}
    world = {s: HandTrack(TS, np.ones(T, bool), np.einsum("ij,tkj->tki", Rz, j), np.ones(T))
             for s, j in mid.items()}
    write_hands_csv(ep / "truth" / "hands_world.csv", world)
    (ep / "reference" / "planted_failures.json").write_text(json.dumps({"format_version": 1, "failures": failures}))
    return ep, mid


def _labels(root: Path, mid: dict[str, np.ndarray], present: dict[str, np.ndarray], off_mm: dict[str, np.ndarray],
            passed: bool, masked: list[dict]) -> Path:
    lab = root / "labels"
    lab.mkdir()
    tracks = {}
    for s in ("left", "right"):
        j = mid[s].copy()
        j[:, :, 0] += off_mm[s][:, None] * 1e-3
        tracks[s] = HandTrack(TS, present[s], np.where(present[s][:, None, None], j, np.nan), present[s] * 1.0)
    write_hands_csv(lab / "hands_mid.csv", tracks)
    gates = [GateResult("masked_share", 0.0, 0.05, passed)]
    QcReport(gates, masked).write(lab)
    return lab


def _failure(kind: str, hand: str, a: int, b: int) -> dict:
    return {"kind": kind, "hand": hand, "first_frame": a, "last_frame": b}


def test_outcomes_counts_and_the_worst_labelled_wrist(tmp_path: Path) -> None:
    failures = [_failure("frozen", "right", 5, 9), _failure("swap", "left", 12, 16),
                _failure("offset", "left", 25, 29)]
    ep, mid = _episode(tmp_path, failures)
    present = {"left": np.ones(T, bool), "right": np.ones(T, bool)}
    present["right"][5:10] = False        # masked by QC
    present["left"][12:17] = False        # never labelled (held back)
    off = {"left": np.zeros(T), "right": np.zeros(T)}
    off["left"][25:30] = 45.0             # the offset is labelled, 45 mm off
    off["right"][30] = 12.0
    masked = [{"hand": "right", "frames": [3, 11], "gate": "frozen_fingers", "value": 0.0}]
    row = yield_rows("ep", ep, _labels(tmp_path, mid, present, off, True, masked))
    assert row["published"] and row["verdict"] == "pass"
    left = row["hands"]["left"]
    assert (left["label_frames"], left["reference_frames"], left["published_frames"],
            left["masked_frames"]) == (T - 5, T, T - 5, 0)
    assert abs(left["worst_wrist_mm"] - 45.0) < 1e-3
    assert row["hands"]["right"]["masked_frames"] == 9
    assert abs(row["hands"]["right"]["worst_wrist_mm"] - 12.0) < 1e-3
    outcomes = {p["kind"]: (p["outcome"], p["present_frames"], p["worst_wrist_mm"]) for p in row["planted"]}
    assert outcomes["frozen"] == ("masked", 0, None)
    assert outcomes["swap"] == ("held back", 0, None)
    assert outcomes["offset"][:2] == ("published", 5) and abs(outcomes["offset"][2] - 45.0) < 1e-3
    text = format_yield_table([row])
    assert "Yield: 1 of 1 episodes published" in text
    assert "planted failures published unmasked: 1 of 3" in text


def test_a_failing_verdict_publishes_nothing(tmp_path: Path) -> None:
    ep, mid = _episode(tmp_path, [_failure("offset", "left", 25, 29)])
    ones = {s: np.ones(T, bool) for s in ("left", "right")}
    row = yield_rows("ep", ep, _labels(tmp_path, mid, ones, {s: np.zeros(T) for s in ones}, False, []))
    assert not row["published"] and row["failed"] == ["masked_share"]
    assert all(h["published_frames"] == 0 and h["label_frames"] == T for h in row["hands"].values())
    assert row["planted"][0]["outcome"] == "failed QC"
    assert "Yield: 0 of 1 episodes published" in format_yield_table([row])


def test_the_bench_episode_plants_every_kind() -> None:
    ep = planted_episode(SimConfig(seconds=4.0, width=320, height=320, bystanders=1), day=0)
    assert not ep.calibration and ep.cfg.width == 320
    assert sorted(p.kind for p in ep.cfg.plants) == sorted(p.split(":")[0] for p in PLANTS)
    assert max(p.start_s + p.duration_s for p in ep.cfg.plants) <= ep.cfg.seconds
