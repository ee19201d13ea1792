"""The whole ``megovista eval``: folders in, report out."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from megovista_core.cli import main
from megovista_core.errors import InputError
from megovista_core.eval.protocol import (evaluate_episode, evaluate_labels, format_report,
                                          read_cluster_from_rig)
from megovista_core.geometry.se3 import Rigid3
from megovista_core.labels.trajectory import PoseTrajectory, write_tum

from eval_synth import Episode, make_episode


def _eval(lab: Path, ref: Path, ep: Episode, frames: bool = True) -> dict:
    return evaluate_labels(lab, ref, ep.cluster_from_rig, ep.calibration,
                           ep.frames if frames else None)


def test_labels_built_from_truth_score_zero(episode_dirs: tuple[Path, Path],
                                            episode: Episode) -> None:
    rep = _eval(*episode_dirs, episode)
    json.dumps(rep, allow_nan=False)
    for sec in ("full", "steady"):
        h = rep["head"][sec]
        assert h["ate_rmse_mm"] < 0.01 and h["rotation_deg"] < 1e-4
        assert h["rpe1s_trans_mm"] < 0.01 and h["rpe1s_rot_deg"] < 1e-4
        assert h["fitted_scale"] == pytest.approx(1.0, abs=1e-6)
        assert h["ill_conditioned"] is False
    assert rep["head"]["full"]["n_frames"] == len(episode.frames)
    hands = rep["hands"]
    assert hands["pa_mpjpe_p_mm"] < 0.01 and hands["ct_p_mm"] < 0.01
    assert hands["epe_p_px"] < 0.01
    assert hands["precision"] == hands["recall"] == hands["f1"] == 1.0
    assert set(hands["per_hand"]) == {"left", "right"}
    assert hands["audit"]["excluded_by_reason"]["excluded"] == 0
    # Without the recording's frame list the labels' timestamps are the frames.
    assert _eval(*episode_dirs, episode, frames=False)["hands"]["n_scored"] == hands["n_scored"]
    text = format_report(rep)
    assert "ATE RMSE (mm)" in text and "PA-MPJPE-p (mm)" in text and "steady" in text


def test_wrong_cluster_from_rig_shows_in_the_head_errors(episode_dirs: tuple[Path, Path],
                                                         episode: Episode) -> None:
    lab, ref = episode_dirs
    X = episode.cluster_from_rig
    off = Rigid3(X.R, X.t + np.array([0.0, 0.005, 0.0]))
    rep = evaluate_labels(lab, ref, off, episode.calibration, episode.frames)
    assert rep["head"]["full"]["ate_rmse_mm"] > 0.5
    assert rep["hands"]["ct_p_mm"] > 1.0  # the reference hands move with X too


def test_head_only_labels(tmp_path: Path, episode: Episode) -> None:
    lab = episode.write_labels(tmp_path, with_hands=False)
    ref = episode.write_reference(tmp_path)
    rep = _eval(lab, ref, episode)
    assert rep["hands"] is None and rep["head"]["full"]["ate_rmse_mm"] < 0.01
    assert any("hands_mid.csv" in n for n in rep["notes"])
    assert "not scored" in format_report(rep)


def test_estimate_outside_the_reference_is_dropped(tmp_path: Path, episode: Episode) -> None:
    est = episode.world_from_rig
    later = PoseTrajectory(est.timestamps_ns + 2_000_000_000, est.R, est.t)  # 2 s past the end
    lab = episode.write_labels(tmp_path, head=later, with_hands=False)
    ref = episode.write_reference(tmp_path)
    head = _eval(lab, ref, episode)["head"]
    fps = (len(est) - 1) / ((est.timestamps_ns[-1] - est.timestamps_ns[0]) * 1e-9)
    assert head["n_dropped_outside_reference"] == pytest.approx(2.0 * fps, abs=2)
    assert head["full"]["n_frames"] == len(est) - head["n_dropped_outside_reference"]


def test_missing_reference_trajectory_is_a_bad_input(tmp_path: Path,
                                                      episode: Episode) -> None:
    lab = episode.write_labels(tmp_path)
    with pytest.raises(InputError):
        _eval(lab, tmp_path / "nowhere", episode)


def test_cluster_from_rig_files(tmp_path: Path) -> None:
    ident = tmp_path / "identity.json"
    ident.write_text(json.dumps({"qvec_wxyz": [1, 0, 0, 0], "tvec": [0, 0, 0]}))
    X = read_cluster_from_rig(ident)
    np.testing.assert_array_equal(X.R, np.eye(3))
    np.testing.assert_array_equal(X.t, np.zeros(3))
    for bad in ("[1, 2]", "{\"qvec_wxyz\": [1, 0, 0], \"tvec\": [0, 0, 0]}",
                "{\"qvec_wxyz\": [2, 0, 0, 0], \"tvec\": [0, 0, 0]}", "not json"):
        p = tmp_path / "bad.json"
        p.write_text(bad)
        with pytest.raises(InputError):
            read_cluster_from_rig(p)


class _FakeRecording:
    """Stands in for ``megovista_core.recording.reader.Recording`` (no MCAP needed)."""

    episode: Episode

    def __init__(self, path: Path) -> None:
        self.calibration = self.episode.calibration
        self.frame_timestamps_ns = self.episode.frames

    def __enter__(self) -> "_FakeRecording":
        return self

    def __exit__(self, *a: object) -> None:
        pass


def test_evaluate_episode_and_cli(tmp_path: Path, episode_dirs: tuple[Path, Path],
                                  episode: Episode, monkeypatch: pytest.MonkeyPatch,
                                  capsys: pytest.CaptureFixture[str]) -> None:
    import megovista_core.recording.reader as reader

    _FakeRecording.episode = episode
    monkeypatch.setattr(reader, "Recording", _FakeRecording)
    lab, ref = episode_dirs
    xfile = tmp_path / "cluster_from_rig.json"
    xfile.write_text(json.dumps(episode.cluster_from_rig.to_dict()))
    rep = evaluate_episode(lab, ref, xfile, tmp_path / "recording.mcap")
    assert rep["head"]["full"]["ate_rmse_mm"] < 0.01 and rep["hands"]["f1"] == 1.0
    assert main(["eval", str(lab), str(ref), "--cluster-from-rig", str(xfile),
                 "--recording", str(tmp_path / "recording.mcap"), "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["hands"]["n_scored"] == rep["hands"]["n_scored"]
    assert main(["eval", str(lab), str(ref), "--cluster-from-rig", str(xfile),
                 "--recording", str(tmp_path / "recording.mcap")]) == 0
    assert "HEAD" in capsys.readouterr().out


def test_identity_cluster_from_rig_for_imported_references(tmp_path: Path,
                                                           episode: Episode) -> None:
    """Importers give the reference as rig poses already: X is the identity."""
    lab = episode.write_labels(tmp_path, with_hands=False)
    ref = tmp_path / "reference"
    ref.mkdir()
    write_tum(ref / "head_cluster.tum", episode.mocap_from_rig_ref)
    rep = evaluate_labels(lab, ref, Rigid3.identity(), episode.calibration, episode.frames)
    assert rep["head"]["full"]["ate_rmse_mm"] < 0.01
    assert rep["hands"] is None


def test_rig_frames_between_reference_samples(tmp_path: Path) -> None:
    """Frames half-way between 120 Hz reference samples: only interpolation error remains."""
    ep = make_episode(1, seconds=8.0, frame_phase=1)
    rep = _eval(ep.write_labels(tmp_path), ep.write_reference(tmp_path), ep)
    assert 1e-4 < rep["head"]["full"]["ate_rmse_mm"] < 0.05
    assert rep["head"]["full"]["rotation_deg"] < 0.01
    hands = rep["hands"]
    assert hands["ct_p_mm"] < 0.05 and hands["pa_mpjpe_p_mm"] < 0.05 and hands["epe_p_px"] < 0.05
    assert hands["precision"] == hands["recall"] == 1.0
