"""The head stage end to end on a small rendered episode (other frame and IMU rates)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from megovista_core.cli import main
from megovista_core.eval.protocol import evaluate_episode
from megovista_core.sim.episode import SimConfig, simulate_episode

pytestmark = pytest.mark.slow  # the head stage end to end

CFG = SimConfig(seed=7, day=0, seconds=2.0, fps=30.0, width=320, height=320, imu_rate_hz=200.0,
                bystanders=0, workers=1)


@pytest.fixture(scope="module")
def episode(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("head_episode")
    simulate_episode(CFG, out)
    return out


def test_process_head_writes_a_metric_gravity_aligned_trajectory(episode: Path, tmp_path: Path) -> None:
    out = tmp_path / "labels"
    assert main(["process", str(episode / "recording.mcap"), str(out), "--stages", "head"]) == 0
    assert (out / "head_trajectory.tum").exists()
    manifest = json.loads((out / "manifest.json").read_text())
    head = manifest["stages"]["head"]["summary"]
    assert head["vertical"] == "gravity"
    assert len(head["interpolated_frames"]) <= 0.005 * head["frames"] + 1
    assert 0.97 < head["seed_scale"] < 1.03
    report = evaluate_episode(out, episode / "reference", episode / "truth" / "cluster_from_rig.json",
                              episode / "recording.mcap")
    full = report["head"]["full"]
    assert full["n_frames"] == 60
    assert full["ate_rmse_mm"] < 5.0
    assert full["rotation_deg"] < 0.3
    # The world is z-up: compare the estimated vertical with the truth's through the rotations.
    from megovista_core.labels.trajectory import read_tum

    est = read_tum(out / "head_trajectory.tum")
    truth = read_tum(episode / "truth" / "world_from_rig.tum")
    # Gravity direction in the rig frame, estimated vs true, at every frame.
    g_est = np.einsum("nji,j->ni", est.R, [0, 0, -1.0])
    g_true = np.einsum("nji,j->ni", truth.R, [0, 0, -1.0])
    err = np.degrees(np.arccos(np.clip((g_est * g_true).sum(1), -1, 1)))
    assert np.median(err) < 0.5
    assert np.allclose(est.t[0], 0, atol=1e-9)          # origin at the first frame
    # A re-run is a no-op: the stage is reused.
    assert main(["process", str(episode / "recording.mcap"), str(out), "--stages", "head"]) == 0
    assert json.loads((out / "manifest.json").read_text())["stages"]["head"]["reused"] is True


def test_without_imu_the_world_is_the_first_frame(tmp_path: Path) -> None:
    from dataclasses import replace

    ep = tmp_path / "ep"
    simulate_episode(replace(CFG, seed=8, with_imu=False, seconds=1.5), ep)
    out = tmp_path / "labels"
    assert main(["process", str(ep / "recording.mcap"), str(out), "--stages", "head"]) == 0
    head = json.loads((out / "manifest.json").read_text())["stages"]["head"]["summary"]
    assert head["vertical"] == "unknown"
    from megovista_core.labels.trajectory import read_tum

    est = read_tum(out / "head_trajectory.tum")
    assert np.allclose(est.R[0], np.eye(3), atol=1e-9) and np.allclose(est.t[0], 0, atol=1e-9)
    report = evaluate_episode(out, ep / "reference", ep / "truth" / "cluster_from_rig.json", ep / "recording.mcap")
    assert report["head"]["full"]["ate_rmse_mm"] < 8.0
