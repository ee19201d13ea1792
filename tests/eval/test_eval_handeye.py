"""Hand-eye calibration AX = XB: synthetic recovery, noise, degeneracy, the CLI."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from megovista_core.cli import main
from megovista_core.errors import QualityError
from megovista_core.eval.handeye import handeye, handeye_from_folders, solve_ax_xb
from megovista_core.geometry.se3 import Rigid3, compose_poses, invert_poses
from megovista_core.geometry.so3 import angle_between, so3_exp
from megovista_core.labels.trajectory import PoseTrajectory, write_tum

from eval_synth import Episode, random_rigid


def _errors(X: Rigid3, truth: Rigid3) -> tuple[float, float]:
    return (float(np.degrees(angle_between(X.R, truth.R))),
            float(np.linalg.norm(X.t - truth.t) * 1e3))


def test_closed_form_and_refinement_recover_y_from_random_motions() -> None:
    rng = np.random.default_rng(7)
    Y = random_rigid(rng, 0.1)
    RB = so3_exp(rng.normal(size=(50, 3)) * 0.5)
    tB = rng.normal(size=(50, 3)) * 0.2
    # A = Y B Y⁻¹
    Yi_R, Yi_t = invert_poses(Y.R, Y.t)
    R1, t1 = compose_poses(Y.R, Y.t, RB, tB)
    RA, tA = compose_poses(R1, t1, Yi_R, Yi_t)
    for refine in (False, True):
        got = solve_ax_xb(RA, tA, RB, tB, refine=refine)
        dr, dt = _errors(got, Y)
        assert dr < 1e-9 and dt < 1e-9


def test_calibration_capture_recovers_x(episode: Episode) -> None:
    res = handeye(episode.world_from_rig, episode.mocap_from_cluster)
    dr, dt = _errors(res.cluster_from_rig, episode.cluster_from_rig)
    assert dr < 0.01 and dt < 0.1
    assert res.num_pairs > 500
    assert res.rotation_residual_deg < 1e-6 and res.translation_residual_mm < 1e-6
    assert "pairs" in res.text()


def test_noisy_capture_recovers_x_within_the_noise(episode: Episode) -> None:
    rng = np.random.default_rng(11)
    est = episode.world_from_rig
    n = len(est)
    noisy = PoseTrajectory(est.timestamps_ns, est.R @ so3_exp(rng.normal(size=(n, 3)) * np.radians(0.05)),
                           est.t + rng.normal(size=(n, 3)) * 0.0005)
    res = handeye(noisy, episode.mocap_from_cluster)
    dr, dt = _errors(res.cluster_from_rig, episode.cluster_from_rig)
    assert dr < 0.05 and dt < 0.5
    assert 0.02 < res.rotation_residual_deg < 0.5 and 0.3 < res.translation_residual_mm < 5


def test_rotation_about_one_axis_is_refused(episode: Episode) -> None:
    ts = episode.frames
    t = (ts - ts[0]) * 1e-9
    R = so3_exp(np.outer(0.6 * np.sin(2 * np.pi * 0.5 * t), [0.0, 0.0, 1.0]))
    cl = PoseTrajectory(ts, R, np.zeros((len(ts), 3)) + [1.0, 2.0, 1.5])
    X = episode.cluster_from_rig
    rig_R, rig_t = compose_poses(cl.R, cl.t, X.R, X.t)
    with pytest.raises(QualityError):
        handeye(PoseTrajectory(ts, rig_R, rig_t), cl)
    still = PoseTrajectory(ts, np.broadcast_to(np.eye(3), (len(ts), 3, 3)), np.zeros((len(ts), 3)))
    with pytest.raises(QualityError):
        handeye(still, still)


def test_cli_writes_cluster_from_rig(tmp_path: Path, episode: Episode,
                                     capsys: pytest.CaptureFixture[str]) -> None:
    lab = episode.write_labels(tmp_path, with_hands=False)
    ref = tmp_path / "reference"
    ref.mkdir()
    write_tum(ref / "head_cluster.tum", episode.mocap_from_cluster)
    out = tmp_path / "cluster_from_rig.json"
    assert main(["handeye", str(lab), str(ref), "-o", str(out)]) == 0
    X = Rigid3.from_dict(json.loads(out.read_text()))
    dr, dt = _errors(X, episode.cluster_from_rig)
    assert dr < 0.01 and dt < 0.1
    assert "residual" in capsys.readouterr().out
    assert handeye_from_folders(lab, ref).num_pairs > 0
    # A missing file is a bad input: exit code 2.
    assert main(["handeye", str(tmp_path / "nope"), str(ref), "-o", str(out)]) == 2
