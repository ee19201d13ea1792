"""The real-data report's plumbing without real data: absent folders are reported, not fatal;
figures by dotted name; the targets table."""

from __future__ import annotations

from pathlib import Path

from benchmarks.realdata import TARGETS, check_targets, figure, format_table, run_all


def test_absent_folders_are_reported_not_fatal(tmp_path: Path) -> None:
    rep = run_all(tmp_path / "no-realdata", tmp_path / "out")
    for name in ("freihand", "panoptic", "onehand10k", "interhand", "coco_wholebody", "hot3d_clips"):
        assert "absent" in rep[name], name
    assert "absent" in rep["aria_gen2"]
    assert set(rep["targets"]) == set(TARGETS)
    assert all(t["passed"] is None and t["value"] is None for t in rep["targets"].values())
    table = format_table(rep)
    assert "| aria_gen2.matched | absent | >= 32 | – |" in table


def test_figures_by_name_and_targets() -> None:
    rep = {"aria_gen2": {"matched": 33, "pck_0_1": 0.55}, "hot3d_clips": {"tracks_per_hand_max": 2},
           "freihand": {"absent": "x"}}
    assert figure(rep, "aria_gen2.matched") == 33 and figure(rep, "freihand.pck_0_2") is None
    t = check_targets(rep)
    assert t["aria_gen2.matched"]["passed"] is True and t["aria_gen2.pck_0_1"]["passed"] is False
    assert t["hot3d_clips.tracks_per_hand_max"]["passed"] is True and t["freihand.pck_0_2"]["passed"] is None
    assert "| aria_gen2.pck_0_1 | 0.550 | >= 0.6 | **no** |" in format_table(rep)
