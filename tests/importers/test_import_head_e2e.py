"""Import -> ``megovista process --stages head`` -> ``megovista eval`` recovers the truth.

* EuRoC-like: a simulated ASL folder (two 320×240 pinhole-radtan cameras, IMU at 200 Hz,
  2 s at 20 fps) imported with its ground truth; the head stage's trajectory is scored
  against the imported reference with the imported ``cluster_from_rig`` (no hand-eye).
* KITTI-like (issue 9): a rectified stereo pair (320×120, 12 cm baseline, no IMU) flying one
  10.04 m lap of a circle through the simulated room, noise-free, looking across the room
  through the circle's centre (the room is 5 × 4 m: a 10 m path is a closed lap inside it,
  and looking inward keeps the room 1.5–4 m away in view; looking along the path puts walls
  0.4–1 m ahead, 25 cm per frame); ATE ≤ 1 % of the path and |fitted scale − 1| ≤ 0.005.
"""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from megovista_core.cli import main
from megovista_core.sim.episode import SimConfig

from .synth import make_asl, make_kitti, radtan_pair

pytestmark = pytest.mark.slow  # import then the head stage


def _process_and_eval(recording: Path, reference: Path, out: Path,
                      capsys: pytest.CaptureFixture[str]) -> dict:
    assert main(["process", str(recording), str(out), "--stages", "head"]) == 0
    capsys.readouterr()
    assert (out / "head_trajectory.tum").is_file()
    assert main(["eval", str(out), str(reference), "--cluster-from-rig",
                 str(reference / "cluster_from_rig.json"), "--recording", str(recording),
                 "--json"]) == 0
    return json.loads(capsys.readouterr().out)["head"]["full"]


def test_euroc_import_then_head_recovers_the_simulated_trajectory(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    ds = make_asl(tmp_path / "asl", radtan_pair(320, 240),
                  cfg=SimConfig(seed=8, day=1, seconds=2.0, width=64, height=64, workers=1))
    rec, ref = tmp_path / "rec.mcap", tmp_path / "reference"
    assert main(["import", "euroc", str(ds.root), str(rec), "--reference", str(ref)]) == 0
    head = _process_and_eval(rec, ref, tmp_path / "labels", capsys)
    assert head["n_frames"] >= 0.95 * len(ds.frame_ns)
    assert head["ate_rmse_mm"] <= 10.0
    assert head["rotation_deg"] <= 0.5


def test_kitti_import_then_head_recovers_a_10m_path(tmp_path: Path,
                                                    capsys: pytest.CaptureFixture[str]) -> None:
    ds = make_kitti(tmp_path / "seq", n=40, width=320, height=120, fx=150.0, baseline=0.12,
                    look="inward")
    assert ds.path_length_m == pytest.approx(10.04, abs=0.02)
    rec, ref = tmp_path / "rec.mcap", tmp_path / "reference"
    assert main(["import", "kitti", str(ds.root), str(rec), "--reference", str(ref)]) == 0
    head = _process_and_eval(rec, ref, tmp_path / "labels", capsys)
    assert head["n_frames"] >= 38
    assert head["ate_rmse_mm"] <= 0.01 * ds.path_length_m * 1000.0
    assert abs(head["fitted_scale"] - 1.0) <= 0.005
