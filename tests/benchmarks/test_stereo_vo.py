"""The head bench's plain stereo-VO peer, on an imported KITTI-like sequence with exact truth
(a rectified pinhole pair resampled to equidistant by the importer), and the short-head table."""

from __future__ import annotations

from pathlib import Path

import pytest

from benchmarks.head_short import format_short, protocol_scores, short_plan, summarise
from benchmarks.stereo_vo import stereo_vo
from megovista_core.eval.protocol import read_cluster_from_rig
from megovista_core.importers.kitti import import_kitti
from tests.importers.synth import make_kitti


def test_stereo_vo_is_metric_on_a_kitti_like_lap(tmp_path: Path) -> None:
    ds = make_kitti(tmp_path / "seq", n=24, width=320, height=120, fx=150.0, baseline=0.12, look="inward")
    rec, ref = tmp_path / "rec.mcap", tmp_path / "reference"
    import_kitti(ds.root, rec, reference_dir=ref)
    traj, summary = stereo_vo(rec)
    assert traj is not None and len(traj) == 24
    assert summary["pair"] == ["mid", "right"] and summary["lost_frames"] <= 1
    s = protocol_scores(traj, ref, read_cluster_from_rig(ref / "cluster_from_rig.json"))
    assert s["path_m"] == pytest.approx(ds.path_length_m, rel=0.05)
    assert s["ate_pct_path"] <= 3.0
    assert abs(s["scale"] - 1.0) <= 0.03


def test_short_plan_and_table() -> None:
    plan = short_plan(episodes=6)
    assert [p.name for p in plan[:2]] == ["calib-d0", "calib-d1"] and all(p.calibration for p in plan[:2])
    scored = plan[2:]
    assert len(scored) == 6 and {p.day for p in scored} == {0, 1}
    assert all(p.cfg.seconds == 12.0 and p.cfg.width == 800 and p.cfg.bystanders == 1 for p in scored)
    rows = [{"episode": f"ep{i}", "method": "m", "ate_mm": 1.0, "ate_pct_path": 0.1, "rotation_deg": 0.1,
             "scale": 1.0 + d, "truth_scale": 1.0 - d / 2, "wall_s": 1.0} for i, d in enumerate((0.002, -0.001, 0.0015))]
    summ = summarise(rows + [{**rows[0], "episode": "kitti/x", "scale": 1.5}])
    assert summ["m"]["n"] == 3 and summ["m"]["above_1"] == 2  # the KITTI row is not a simulated episode
    assert summ["m"]["mean_s_minus_1"] == pytest.approx(0.0025 / 3)
    assert summ["m"]["truth_mean_abs_s_minus_1"] == pytest.approx(0.0045 / 6)
    text = format_short({"rows": rows, "handeye": {}, "summary": summ})
    assert "ep2" in text and "1.0015" in text
